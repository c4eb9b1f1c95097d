"""Names that come from files are data, never paths or markup.

A scan name enters from a file or folder name (a ``.sens`` stem, a sequence folder), a shard's ``scan``
attribute, a windows file's ``scan`` field or a manifest entry. Every one of them goes through
:func:`check_scan_name` before it is used, and every output path is built by :func:`path_under`, which
refuses a result outside its root. The character set is conservative on purpose: the names of every
supported dataset (``scene0707_00``, ``redkitchen_seq-01``, ``hotel_umd-maryland_hotel3``,
``rgbd_dataset_freiburg1_desk``) fit in it, and nothing in it has a meaning in a path, a URL or HTML.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from cnmprep.errors import DatasetError, InputError

__all__ = ["MAX_NAME_LENGTH", "SCAN_NAME_PATTERN", "check_scan_name", "is_scan_name", "path_under", "relative_link",
           "scan_name_problem"]

MAX_NAME_LENGTH = 128
"""Longest accepted scan name (characters)."""

SCAN_NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._+-]*"
"""A scan name: letters, digits, ``_``, ``-``, ``+`` and ``.``, starting with a letter or digit (so no ``.``,
``..``, hidden names, ``/``, ``\\``, ``:`` (URL schemes, drive letters), spaces, quotes or angle brackets)."""

_SCAN_NAME_RE = re.compile(SCAN_NAME_PATTERN)


def scan_name_problem(name: object) -> str | None:
    """Why ``name`` is not an acceptable scan name, or None when it is."""
    if not isinstance(name, str):
        return f"scan name must be a string, got {type(name).__name__}"
    if not name:
        return "scan name is empty"
    if len(name) > MAX_NAME_LENGTH:
        return f"scan name is {len(name)} characters long (at most {MAX_NAME_LENGTH})"
    if not _SCAN_NAME_RE.fullmatch(name):
        return (f"scan name {name!r} is not allowed: use letters, digits and _ - + . only, starting with a "
                "letter or digit")
    return None


def check_scan_name(name: object, source: str | Path | None) -> str:
    """``name`` if it is an acceptable scan name; otherwise :class:`~cnmprep.errors.DatasetError` naming
    ``source`` (the file, attribute or line the name came from) and the rule it breaks."""
    problem = scan_name_problem(name)
    if problem is not None:
        raise DatasetError(source, problem)
    return name  # type: ignore[return-value]


def is_scan_name(name: object) -> bool:
    """True if ``name`` passes :func:`check_scan_name`."""
    return scan_name_problem(name) is None


def path_under(root: str | Path, *parts: str) -> Path:
    """``root / parts...``, refusing a result that is not inside ``root`` (after resolving ``..`` and links).

    Args:
        root: the output folder (need not exist yet).
        parts: path components below it; each must be a plain relative name.
    Returns:
        The joined path (not resolved: as the caller would have built it).
    Raises:
        InputError naming the offending component when the path would leave ``root``.
    """
    root = Path(root)
    for part in parts:
        p = str(part)
        if not p or os.path.isabs(p) or "\\" in p or any(c in ("", ".", "..") for c in p.split("/")):
            raise InputError(f"{root}: output name {p!r} is not a plain name below the output folder")
    out = root.joinpath(*parts)
    base = root.resolve()
    resolved = out.resolve()
    if resolved != base and base not in resolved.parents:
        raise InputError(f"{root}: output path {out} leaves the output folder (resolves to {resolved})")
    return out


def relative_link(target: str) -> str:
    """``target`` if it is a link the QA report may write: ``../index.html``, or a relative path of names of
    the scan-name character set (``scan/index.html``, ``frame_000150.png``); InputError otherwise. Never a URL
    with a scheme (``javascript:``), an absolute path, ``..`` or a fragment of markup."""
    parts = str(target).split("/")
    if target != "../index.html" and not all(_SCAN_NAME_RE.fullmatch(p) for p in parts):
        raise InputError(f"refusing to write the link {target!r}: not a relative path the report built")
    return target
