"""Typed errors. Every message names the offending file (when there is one) and the problem."""

from __future__ import annotations

import errno
import os
from pathlib import Path


class CnmprepError(Exception):
    """Base class of every error raised on purpose by cnmprep and cnmnet."""


class InputError(CnmprepError, ValueError):
    """An argument of a public function has the wrong shape, dtype, range or type."""


class DatasetError(CnmprepError):
    """A dataset file or layout cannot be read: corrupt, truncated, missing or inconsistent."""

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


class ShardError(DatasetError):
    """A shard file is missing, incomplete, of an unknown format version or fails verification."""


def check_array(name: str, value, *, ndim: int | None = None, shape: tuple | None = None,
                dtype_kind: str | None = None) -> None:
    """Raise :class:`InputError` unless ``value`` is an array with the expected properties.

    ``shape`` may contain ``None`` for "any size" along that axis; ``dtype_kind`` is a string of
    accepted numpy dtype kinds, e.g. ``"f"`` or ``"fiu"``.
    """
    arr_shape = getattr(value, "shape", None)
    if arr_shape is None:
        raise InputError(f"{name}: expected an array, got {type(value).__name__}")
    if ndim is not None and len(arr_shape) != ndim:
        raise InputError(f"{name}: expected {ndim} dimensions, got shape {tuple(arr_shape)}")
    if shape is not None:
        if len(arr_shape) != len(shape) or any(e is not None and e != a for e, a in zip(shape, arr_shape)):
            want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
            raise InputError(f"{name}: expected shape {want}, got {tuple(arr_shape)}")
    if dtype_kind is not None:
        dtype = getattr(value, "dtype", None)
        kind = getattr(dtype, "kind", None)
        if kind is None:  # torch tensors
            kind = "f" if getattr(dtype, "is_floating_point", False) else "i"
        if kind not in dtype_kind:
            raise InputError(f"{name}: expected dtype kind in {dtype_kind!r}, got {dtype}")


class LockError(CnmprepError):
    """An output folder or file is being written by another process (see :mod:`cnmprep.locking`)."""


_CAUSES = {errno.ENOSPC: "no space left on device", errno.EROFS: "read-only file system",
           errno.EACCES: "permission denied", errno.EPERM: "operation not permitted",
           errno.ENOENT: "no such file or folder", errno.EDQUOT: "disk quota exceeded",
           errno.EISDIR: "is a folder", errno.ENOTDIR: "not a folder", errno.EIO: "input/output error"}


def describe_os_error(exc: OSError) -> str:
    """One line naming the path and the cause of an ``OSError`` (h5py's included)."""
    standard = os.strerror(exc.errno) if isinstance(exc.errno, int) else None
    # a message of our own (e.g. the free-space check's figures) is kept; the system's is put in words above
    ours = exc.strerror if exc.strerror and exc.strerror != standard else None
    cause = ours or (_CAUSES.get(exc.errno) if isinstance(exc.errno, int) else None) or exc.strerror
    path = exc.filename
    if path is not None and cause:
        return f"{path}: {cause}"
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    for code, name in _CAUSES.items():  # h5py puts the errno in its message text
        if f"errno = {code}," in text:
            return f"{text} ({name})"
    return text
