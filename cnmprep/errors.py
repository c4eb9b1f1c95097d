"""Typed errors. Every message names the offending file (when there is one) and the problem."""

from __future__ import annotations

import errno
import math
import numbers
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["check_array", "check_number", "check_shape", "CnmprepError", "DatasetError", "describe_os_error",
           "InputError", "LockError", "ShardError"]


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


def _dtype_kind(value: Any) -> str | None:
    """numpy's dtype kind letter of an array or tensor ("f", "i", "u", "b", "c"), None without a dtype."""
    dtype = getattr(value, "dtype", None)
    kind = getattr(dtype, "kind", None)
    if kind is not None or dtype is None:
        return kind
    if getattr(dtype, "is_floating_point", False):  # torch dtypes
        return "f"
    if getattr(dtype, "is_complex", False):
        return "c"
    text = str(dtype)
    return "b" if text == "torch.bool" else "u" if text.startswith("torch.uint") else "i"


def _bind(tokens: list[str], actual: tuple[int, ...], bound: dict[str, int]) -> dict[str, int] | None:
    """``bound`` with the named axes of ``tokens`` added if ``actual`` matches them, else None."""
    if len(tokens) != len(actual):
        return None
    for token, size in zip(tokens, actual):
        if token == "*":
            continue
        if token.isdigit():
            if int(token) != size:
                return None
        elif bound.setdefault(token, size) != size:
            return None
    return bound


def check_shape(name: str, value: Any, dims: str, *, kind: str | None = None, tensor: bool | None = None,
                sizes: dict[str, int] | None = None) -> dict[str, int]:
    """The one shape and dtype check of the project (like kornia's ``KORNIA_CHECK_SHAPE``): raise
    :class:`InputError` naming ``name`` with the expected and the actual, or return the sizes bound.

    Args:
        name: the argument's name, for the message.
        value: a numpy array or torch tensor.
        dims: the expected axes separated by spaces: an integer (that size), a name (any size, the same
            wherever the name recurs, also across calls through ``sizes``) or ``*`` (any size); e.g.
            ``"B 3 H W"``; alternatives separated by ``|`` (``"H W | B H W"``), the first that fits binds.
        kind: accepted dtype kinds (numpy's letters; torch dtypes are mapped): e.g. ``"f"``, ``"fiu"``.
        tensor: True: must be a ``torch.Tensor``; False: must not be; None: either.
        sizes: sizes already bound by earlier checks (``{"B": 2, ...}``); not modified.
    Returns:
        ``sizes`` with this value's named axes added.

    >>> import numpy as np
    >>> check_shape("depth", np.zeros((2, 4, 5), np.float32), "B H W", kind="f")
    {'B': 2, 'H': 4, 'W': 5}
    >>> check_shape("K", np.eye(3), "B 3 3", sizes={"B": 2})
    Traceback (most recent call last):
    ...
    cnmprep.errors.InputError: K: expected shape (B=2, 3, 3), got (3, 3)
    """
    bound = dict(sizes or {})
    shape = getattr(value, "shape", None)
    is_tensor = type(value).__module__.startswith("torch") and shape is not None
    if shape is None or (tensor is True and not is_tensor) or (tensor is False and is_tensor):
        want = "a torch.Tensor" if tensor else "a numpy array" if tensor is False else "an array"
        raise InputError(f"{name}: expected {want}, got {type(value).__name__}")
    actual = tuple(int(n) for n in shape)
    alternatives = [part.split() for part in dims.split("|")]
    for tokens in alternatives:
        matched = _bind(tokens, actual, dict(sizes or {}))
        if matched is not None:
            bound = matched
            break
    else:
        known = sizes or {}
        want = " or ".join("(" + ", ".join(f"{t}={known[t]}" if t in known else t for t in tokens) + ")"
                           for tokens in alternatives)
        raise InputError(f"{name}: expected shape {want}, got {actual}")
    if kind is not None:
        got = _dtype_kind(value)
        if got is None or got not in kind:
            raise InputError(f"{name}: expected dtype kind in {kind!r}, got {getattr(value, 'dtype', None)}")
    return bound


def check_array(name: str, value: Any, *, ndim: int | None = None, shape: tuple | None = None,
                dtype_kind: str | None = None) -> None:
    """:func:`check_shape` in the tuple form: ``shape`` with ``None`` for "any size" along that axis, or just
    ``ndim``; ``dtype_kind`` a string of accepted dtype kinds, e.g. ``"f"`` or ``"fiu"``."""
    if shape is not None:
        dims = " ".join("*" if e is None else str(int(e)) for e in shape)
    elif ndim is not None:
        dims = " ".join(["*"] * ndim)
    else:
        dims = " ".join(["*"] * len(getattr(value, "shape", ()) or ()))
    check_shape(name, value, dims, kind=dtype_kind)


def check_number(name: str, value: Any, expected: str, valid: Callable[[float], bool]) -> None:
    """Raise :class:`InputError` ("``name``: expected a finite number ``expected``, got ``value``") unless
    ``value`` is a real number (not a bool), finite and ``valid(value)``; e.g.
    ``check_number("lr", lr, "> 0", lambda v: v > 0)``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)) \
            or not valid(float(value)):
        raise InputError(f"{name}: expected a finite number {expected}, got {value!r}")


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
