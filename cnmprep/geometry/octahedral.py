"""Octahedral quantisation of unit normals: two unsigned integers per normal (the storage of local normals).

The unit sphere is mapped onto the octahedron ``|x| + |y| + |z| = 1``, whose lower half is folded onto
the square over the upper half (Meyer et al. 2010, "On floating-point normal vectors"); the two square
coordinates in [-1, 1] are quantised to ``bits`` bits each, code 0 reserved for "no normal" (the zero
vector of the conventions). The angular error of 12 bits is below 0.03 deg, of 16 bits below 0.002 deg
(``tests/test_octahedral.py`` pins both on random and axis-aligned normals).
"""

from __future__ import annotations

import functools

import numpy as np

from cnmprep.errors import InputError, check_array

__all__ = ["MAX_BITS", "decode_normals", "encode_normals"]

MAX_BITS = 16


def _levels(bits: int) -> int:
    if isinstance(bits, bool) or not isinstance(bits, int | np.integer) or not 2 <= bits <= MAX_BITS:
        raise InputError(f"bits: expected an integer in [2, {MAX_BITS}], got {bits!r}")
    return (1 << int(bits)) - 2  # codes 1 .. 2^bits - 1; 0 = undefined


@functools.lru_cache(maxsize=4)
def _code_values(levels: int) -> np.ndarray:
    """Code -> square coordinate in [-1, 1] for every uint16 code (a lookup table)."""
    values = (np.arange(1 << MAX_BITS, dtype=np.float32) - 1) * np.float32(2 / levels) - 1
    values.setflags(write=False)
    return values


def encode_normals(normals: np.ndarray, bits: int = 12) -> np.ndarray:
    """(..., 3) float normals -> (..., 2) uint16 octahedral codes; zero (or non-finite) vectors -> (0, 0).

    Args:
        normals: (..., 3) float unit vectors, or zero where undefined (need not be exactly unit: each is
            projected onto the octahedron by its L1 norm).
        bits: bits per code, 2 to 16.

    >>> codes = encode_normals(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]), bits=10)
    >>> codes.tolist()  # facing the camera (-z): the folded corner (+1, +1); undefined: code (0, 0)
    [[1023, 1023], [0, 0]]
    >>> (decode_normals(codes, bits=10) + 0.0).tolist()
    [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]
    """
    levels = _levels(bits)
    check_array("normals", normals, dtype_kind="f")
    if normals.ndim < 1 or normals.shape[-1] != 3:
        raise InputError(f"normals: expected shape (..., 3), got {normals.shape}")
    n = np.ascontiguousarray(normals, dtype=np.float32)
    x, y, z = (np.ascontiguousarray(n[..., k]) for k in range(3))  # planar copies: fast element-wise ops
    ax, ay = np.abs(x), np.abs(y)
    l1 = ax + ay
    l1 += np.abs(z)
    defined = np.isfinite(l1)
    defined &= l1 > 1e-6
    inv = np.divide(np.float32(1), l1, out=np.zeros_like(l1), where=defined)
    x *= inv
    y *= inv
    ax *= inv
    ay *= inv
    fold = z < 0
    # folded lower half: ((1 - |y|) sign(x), (1 - |x|) sign(y)), sign(0) = +1 (adding +0 turns -0 into +0 and
    # leaves every other value as it is); in place, one temporary per component
    for p, other, sign in ((x, ay, x), (y, ax, y)):
        folded = np.subtract(np.float32(1), other)
        np.copysign(folded, sign + np.float32(0), out=folded)
        np.copyto(p, folded, where=fold)
    out = np.empty(n.shape[:-1] + (2,), dtype=np.uint16)
    scale = np.float32(levels / 2)
    undefined = ~defined
    for k, p in enumerate((x, y)):
        np.clip(p, -1, 1, out=p)
        p += 1
        p *= scale
        np.rint(p, out=p)
        p += 1
        np.copyto(p, 0, where=undefined)  # code 0 (also where a non-finite input made p NaN)
        out[..., k] = p
    return out


def decode_normals(codes: np.ndarray, bits: int = 12) -> np.ndarray:
    """(..., 2) uint16 octahedral codes -> (..., 3) float32 unit normals, (0, 0, 0) where the code is (0, 0)."""
    levels = _levels(bits)
    check_array("codes", codes, dtype_kind="u")
    if codes.ndim < 1 or codes.shape[-1] != 2:
        raise InputError(f"codes: expected shape (..., 2), got {codes.shape}")
    import cv2

    c = np.asarray(codes)
    shape = c.shape[:-1]
    c = c.reshape(-1, 2)
    lut = _code_values(levels)
    px, py = np.take(lut, c[:, 0]), np.take(lut, c[:, 1])
    ax, ay = np.abs(px), np.abs(py)
    z = 1 - ax - ay
    fold = z < 0
    x = np.where(fold, np.copysign(1 - ay, px), px)  # px is never -0: codes map to +0 at most
    y = np.where(fold, np.copysign(1 - ax, py), py)
    norm_sq = x * x
    norm_sq += y * y
    norm_sq += z * z
    inv = np.float32(1) / np.sqrt(norm_sq)
    inv[c[:, 0] == 0] = 0
    x *= inv
    y *= inv
    z *= inv
    return cv2.merge([x, y, z]).reshape(shape + (3,)) if len(x) else np.zeros(shape + (3,), np.float32)
