"""The layers of docs/architecture.md, checked on the source: no module imports a layer above its own (or a
sibling group of the same rank), and the modules' imports have no cycle.

Every ``import`` counts, also those inside functions (a lazy import is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cnmprep", "cnmnet", "pipelines", "tools")

# (group, rank, module prefixes): a module belongs to the group of its longest matching prefix; "=name" matches
# that module only (a package's __init__, not its submodules)
LAYERS = (
    ("core", 0, ("=cnmprep", "cnmprep.errors", "cnmprep.names", "cnmprep.limits", "cnmprep.locking",
                 "cnmprep.progress", "cnmprep.runtime", "cnmprep.files")),
    ("geometry", 1, ("cnmprep.geometry", "cnmprep.resize")),
    ("datasets", 2, ("cnmprep.datasets",)),
    ("synth", 3, ("cnmprep.synth",)),
    ("formats", 4, ("cnmprep.formats",)),
    ("jobs", 5, ("cnmprep.convert", "cnmprep.cnm", "cnmprep.cnm_input", "cnmprep.cnm_scan", "cnmprep.windows",
                 "cnmprep.export", "cnmprep.qa", "cnmprep.fusion")),
    ("pipelines", 6, ("pipelines",)),
    ("cnmnet", 6, ("cnmnet",)),
    ("cli", 7, ("cnmprep.cli", "cnmnet.cli")),
    ("tools", 8, ("tools",)),
)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def group_of(module: str) -> tuple[str, int] | None:
    best = None
    for group, rank, prefixes in LAYERS:
        for prefix in prefixes:
            exact = prefix.startswith("=")
            prefix = prefix.lstrip("=")
            matches = module == prefix or (not exact and module.startswith(prefix + "."))
            if matches and (best is None or len(prefix) > best[0]):
                best = (len(prefix), group, rank)
    return None if best is None else (best[1], best[2])


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES if (ROOT / package).is_dir()
            for p in sorted((ROOT / package).rglob("*.py"))}


def imports_of(path: Path, module: str, known: set[str]) -> set[str]:
    """The project modules ``path`` imports (``from a.b import c`` counts a.b.c when that is a module)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [base] + [f"{base}.{alias.name}" for alias in node.names]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    known = set(modules)
    return {m: imports_of(p, m, known) for m, p in modules.items()}


def upward_edges(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for module, deps in graph.items():
        own = group_of(module)
        for dep in deps:
            other = group_of(dep)
            if own is None or other is None:
                bad.append(f"{module} -> {dep}: not in any layer of LAYERS")
            elif other[1] > own[1] or (other[1] == own[1] and other[0] != own[0]):
                bad.append(f"{module} ({own[0]}) -> {dep} ({other[0]})")
    return sorted(bad)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def is_package_init(module: str) -> bool:
    return (ROOT / module.replace(".", "/") / "__init__.py").is_file()


def test_no_module_imports_a_layer_above_it():
    assert upward_edges(import_graph()) == []


def test_module_imports_have_no_cycle():
    graph = import_graph()
    # a package's __init__ re-exporting its submodules is not a cycle of concerns: leave out the edges from a
    # submodule to its own package's __init__ (``from cnmprep.geometry.normals import x`` inside it)
    pruned = {m: {d for d in deps if not (is_package_init(d) and m.startswith(d + "."))} for m, deps in graph.items()}
    assert cycles(pruned) == []


def test_the_checks_catch_an_upward_edge_and_a_cycle():
    graph = {"cnmprep.geometry.cnm": {"cnmprep.formats.reader"}, "cnmprep.formats.reader": {"cnmprep.errors"},
             "cnmprep.errors": set(), "pipelines.a": {"pipelines.b"}, "pipelines.b": {"pipelines.a"},
             "cnmnet.train": {"pipelines.a"}}
    assert upward_edges(graph) == ["cnmnet.train (cnmnet) -> pipelines.a (pipelines)",
                                   "cnmprep.geometry.cnm (geometry) -> cnmprep.formats.reader (formats)"]
    assert cycles(graph) == [["pipelines.a", "pipelines.b"]]
