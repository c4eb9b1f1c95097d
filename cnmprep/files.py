"""Files written so that nothing half-done ever sits under a final name: temporary names, atomic renames,
free-space checks, checksums (used by every writer: shards, manifests, windows, meshes, checkpoints).

A file is written as ``.<name>.<host>.<pid>.tmp`` in its final folder, then renamed over the final name
(atomic on POSIX); temporaries of writers that are no longer running are found and removed on the next run.
"""

from __future__ import annotations

import errno
import glob
import hashlib
import os
import socket
from pathlib import Path

from cnmprep.locking import process_alive

__all__ = ["FREE_SPACE_MARGIN", "atomic_replace", "atomic_write_text", "ensure_free_space", "file_sha256",
           "remove_stale_temporaries", "stale_temporaries", "temporary_path"]


FREE_SPACE_MARGIN = 1 << 20
"""Bytes a shard writer keeps free on its disk beyond what the next frame could need (see
:func:`ensure_free_space`)."""


def ensure_free_space(folder: str | Path, needed: int, what: str) -> None:
    """Raise ``OSError(ENOSPC)`` naming ``folder`` unless it has ``needed`` + :data:`FREE_SPACE_MARGIN` bytes
    free. Checked before HDF5 writes: HDF5 that hits a full disk cannot close its file cleanly, and its
    library crashes (a segmentation fault) when the file object is released later."""
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):  # no statvfs (Windows) or a folder that vanished: let the write report it
        return
    if st.f_blocks == 0:  # a file system that reports no sizes (some FUSE mounts): nothing to go by
        return
    free = st.f_bavail * st.f_frsize
    if free < needed + FREE_SPACE_MARGIN:
        raise OSError(errno.ENOSPC, f"No space left on device ({free} bytes free, {what} may need {needed} "
                                    f"+ {FREE_SPACE_MARGIN})", str(folder))


def temporary_path(final: Path, suffix: str = "") -> Path:
    """The temporary name a file is written under before it is renamed to ``final``:
    ``.<name>.<host>.<pid>.tmp`` in the same folder (hidden, and never matched by ``*.h5``), plus ``suffix``
    for writers that choose the format by the extension (``".ply"`` for Open3D)."""
    final = Path(final)
    return final.with_name(f".{final.name}.{socket.gethostname()}.{os.getpid()}.tmp{suffix}")


def stale_temporaries(final: str | Path, marker: str = ".tmp") -> list[Path]:
    """Temporary files (or folders) of ``final`` left by writers on this host that are no longer running (killed
    runs): ``.<name>.<host>.<pid><marker>[suffix]``, :func:`temporary_path`'s names for the default ``marker``."""
    final = Path(final)
    host = socket.gethostname()
    stale = []
    for tmp in final.parent.glob(f".{glob.escape(final.name)}.*{glob.escape(marker)}*"):
        middle, tag, _suffix = tmp.name[len(final.name) + 2:].rpartition(marker)
        if not tag:
            continue
        parts = middle.rsplit(".", 1)
        if len(parts) == 2 and parts[0] == host and parts[1].isdigit():
            pid = int(parts[1])
            if pid != os.getpid() and not process_alive(pid):
                stale.append(tmp)
    return sorted(stale)


def remove_stale_temporaries(final: str | Path) -> list[Path]:
    """Delete :func:`stale_temporaries` of ``final``; returns what was deleted."""
    removed = stale_temporaries(final)
    for tmp in removed:
        tmp.unlink(missing_ok=True)
    return removed


def atomic_replace(tmp: Path, final: Path) -> None:
    """fsync ``tmp``, rename it to ``final`` and fsync the folder, so ``final`` is whole or absent."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    dir_fd = os.open(final.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temporary file, fsync, rename). Stale temporaries of ``path``
    left by killed writers are removed first; the temporary file is removed when the write fails (a full
    disk), so only the previous version (or nothing) is left under ``path``."""
    path = Path(path)
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        tmp.write_text(text)
        atomic_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def file_sha256(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
