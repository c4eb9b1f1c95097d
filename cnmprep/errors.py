"""Typed errors. Every message names the offending file (when there is one) and the problem."""

from __future__ import annotations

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
