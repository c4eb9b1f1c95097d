"""The manifest of a shard folder (``manifest.json``: one entry per finished shard, with its sha256 and the
settings that made it), resume checks against it, and the listing of a folder's shards."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from cnmprep.errors import ShardError
from cnmprep.files import atomic_write_text, file_sha256
from cnmprep.formats.reader import open_shard
from cnmprep.formats.schema import FORMAT_NAME, FORMAT_VERSION
from cnmprep.formats.verify import verify_shard
from cnmprep.names import check_scan_name, path_under, scan_name_problem

__all__ = [
    "MANIFEST_NAME", "has_manifest", "list_shards", "load_manifest", "manifest_entry", "manifest_sha256_problem",
    "shard_is_done", "write_manifest",
]

MANIFEST_NAME = "manifest.json"


def has_manifest(shard_path: str | Path) -> bool:
    """True if the folder of ``shard_path`` holds a ``manifest.json``."""
    return (Path(shard_path).parent / MANIFEST_NAME).is_file()


def manifest_sha256_problem(shard_path: str | Path) -> str | None:
    """Compare a shard's sha256 with the entry of ``manifest.json`` in its folder; the problem, or None.

    A folder without a manifest gives None (nothing to compare with: see :func:`has_manifest`); a manifest
    that does not list the shard, or cannot be read, is a problem."""
    shard_path = Path(shard_path)
    if not has_manifest(shard_path):
        return None
    try:
        manifest = load_manifest(shard_path.parent)
    except ShardError as exc:
        return str(exc)
    entry = manifest["shards"].get(shard_path.stem)  # load_manifest checked that entries name <scan>.h5
    entries = [entry] if isinstance(entry, dict) else []
    if not entries:
        return f"{shard_path}: not listed in the manifest.json beside it, so its checksum cannot be verified"
    actual = file_sha256(shard_path)
    if actual != entries[0].get("sha256"):
        return (f"{shard_path}: sha256 {actual[:12]}... does not match the manifest's "
                f"{str(entries[0].get('sha256'))[:12]}... (the file changed after it was written)")
    return None

def load_manifest(out_dir: str | Path) -> dict[str, Any]:
    """The manifest of a shard folder: ``{"format": ..., "shards": {scan: entry}}``; empty if absent."""
    path = Path(out_dir) / MANIFEST_NAME
    if not path.exists():
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "shards": {}}
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ShardError(path, f"manifest is not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(data, dict) or not isinstance(data.get("shards"), dict):
        raise ShardError(path, "manifest has no 'shards' table")
    for scan, entry in data["shards"].items():
        problem = scan_name_problem(scan)
        if problem is not None:
            raise ShardError(path, f"entry {scan!r}: {problem}")
        if not isinstance(entry, dict) or entry.get("file", f"{scan}.h5") != f"{scan}.h5":
            file = entry.get("file") if isinstance(entry, dict) else entry
            raise ShardError(path, f"entry {scan!r}: file {file!r} is not the shard {scan}.h5 of this folder")
    if not isinstance(data.get("failures", {}), dict):
        raise ShardError(path, "manifest 'failures' is not a table")
    return data


def manifest_entry(shard_path: str | Path, source: str, settings: dict) -> dict[str, Any]:
    """The manifest entry of a finished shard: file name, frames, bytes, sha256, source, settings."""
    shard_path = Path(shard_path)
    shard = open_shard(shard_path)
    entry = {
        "file": shard_path.name,
        "scan": shard.scan,
        "dataset": shard.dataset,
        "frames": len(shard),
        "invalid_poses": int((~shard.pose_valid).sum()),
        "bytes": shard_path.stat().st_size,
        "mtime_ns": shard_path.stat().st_mtime_ns,
        "sha256": file_sha256(shard_path),
        "source": source,
        "settings": settings,
        "has_cnm": shard.has_cnm,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    shard.close()
    return entry


def write_manifest(out_dir: str | Path, entries: dict[str, dict], failures: dict[str, str] | None = None) -> Path:
    """Merge ``entries`` (scan -> entry) into the folder's manifest and write it atomically.

    Only the driver of a run calls this (never a worker task), so no two processes write it at once.
    ``failures`` (scan -> error line) of the latest run are recorded too; a later success clears them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = load_manifest(out_dir)
    data["shards"].update(entries)
    fails = data.get("failures", {})
    for scan in entries:
        fails.pop(scan, None)
    fails.update(failures or {})
    data["failures"] = fails
    data["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    path = out_dir / MANIFEST_NAME
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True))
    return path


def shard_is_done(out_dir: str | Path, scan: str, manifest: dict | None = None, *,
                  checksum: bool | None = None) -> bool:
    """True if ``<out_dir>/<scan>.h5`` is a complete shard that matches the manifest's entry.

    Always checked: the entry exists, the file has its size, and the file opens as a complete shard of
    consistent shape (``verify_shard(deep=False)``). The sha256 is recomputed when ``checksum`` is True,
    or (``checksum=None``, the default) only when the file's modification time differs from the one the
    manifest recorded, so re-running over thousands of unchanged shards does not re-read them all
    (``cnmprep verify`` always recomputes it).
    """
    out_dir = Path(out_dir)
    manifest = manifest if manifest is not None else load_manifest(out_dir)
    entry = manifest["shards"].get(scan)
    path = path_under(out_dir, f"{check_scan_name(scan, out_dir / MANIFEST_NAME)}.h5")
    if entry is None or not path.is_file():
        return False
    stat = path.stat()
    if stat.st_size != entry.get("bytes"):
        return False
    if checksum is None:
        checksum = stat.st_mtime_ns != entry.get("mtime_ns")
    return not verify_shard(path, expected_sha256=entry.get("sha256") if checksum else None, deep=False)


def list_shards(paths: Iterable[str | Path]) -> list[Path]:
    """Shard files named by ``paths``: ``.h5`` files as given, folders expanded to their ``*.h5`` (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(q for q in p.glob("*.h5") if not q.name.startswith(".")))
        elif p.suffix == ".h5":
            out.append(p)
        else:
            raise ShardError(p, "not a shard (.h5) file or a folder of shards")
    return out
