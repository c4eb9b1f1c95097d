"""Module hygiene, checked on the source: no module of the packages is over MAX_LINES lines unless LONG_MODULES
lists it with its reason (a listed module that is no longer long must leave the list), and the public modules
declare ``__all__`` naming only what they define or import."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cnmprep", "cnmnet", "pipelines", "tools")
MAX_LINES = 400
LONG_MODULES = {
    "cnmprep/geometry/planes/scan.py": "one concern: the association of frame planes across a scan (observe, "
                                       "finish, label_frame share its voxel and moment state)",
    "cnmprep/synth/scene.py": "one concern: the procedural room and its exact ray casting (every primitive's "
                              "intersection beside its placement)",
}
"""Modules allowed over MAX_LINES, each with a one-line reason."""
PUBLIC = ("cnmnet", "cnmprep/cli", "cnmprep/formats", "cnmprep/datasets")
"""Folders whose modules all declare ``__all__``."""


def modules(*folders: str) -> list[Path]:
    return sorted(p for folder in folders if (ROOT / folder).is_dir() for p in (ROOT / folder).rglob("*.py"))


def test_no_module_is_over_the_line_limit_unless_listed():
    lengths = {p.relative_to(ROOT).as_posix(): len(p.read_text().splitlines()) for p in modules(*PACKAGES)}
    too_long = sorted(f"{name}: {n} lines" for name, n in lengths.items()
                      if n > MAX_LINES and name not in LONG_MODULES)
    assert too_long == [], f"over {MAX_LINES} lines: split them, or list them in LONG_MODULES with a reason"
    stale = sorted(f"{name}: {lengths.get(name, 'missing')}" for name in LONG_MODULES
                   if lengths.get(name, 0) <= MAX_LINES)
    assert stale == [], "no longer over the limit (or gone): remove them from LONG_MODULES"
    assert all(reason.strip() and "\n" not in reason for reason in LONG_MODULES.values())


def _defined_names(tree: ast.Module) -> set[str]:
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                if isinstance(target, ast.Name):
                    names.add(target.id)
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names.update((alias.asname or alias.name).split(".")[0] for alias in node.names)
    return names


def _all_of(tree: ast.Module) -> list[str] | None:
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            value = node.value
            if not isinstance(value, ast.List | ast.Tuple):
                raise AssertionError("__all__ must be a literal list")
            return [elt.value for elt in value.elts if isinstance(elt, ast.Constant)]
    return None


def test_public_modules_declare_all_and_it_names_what_they_have():
    missing, unknown = [], []
    for path in modules(*PUBLIC):
        if path.name == "__main__.py":
            continue
        tree = ast.parse(path.read_text())
        only_docstring = all(isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant) for n in tree.body)
        if path.name == "__init__.py" and only_docstring:
            continue
        names = _all_of(tree)
        name = path.relative_to(ROOT).as_posix()
        if names is None:
            missing.append(name)
        else:
            unknown += [f"{name}: {n}" for n in sorted(set(names) - _defined_names(tree))]
    assert missing == [], "modules without __all__"
    assert unknown == [], "names in __all__ that the module neither defines nor imports"
