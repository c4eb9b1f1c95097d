"""Octahedral quantisation of unit normals: two unsigned integers per normal (the storage of local normals).

The unit sphere is mapped onto the octahedron ``|x| + |y| + |z| = 1``, whose lower half is folded onto
the square over the upper half (Meyer et al. 2010, "On floating-point normal vectors"); the two square
coordinates in [-1, 1] are quantised to ``bits`` bits each, code 0 reserved for "no normal" (the zero
vector of the conventions). The angular error of 12 bits is below 0.03 deg, of 16 bits below 0.002 deg
(``tests/test_octahedral.py`` pins both on random and axis-aligned normals).
"""

from __future__ import annotations

import numpy as np

from cnmprep.errors import InputError, check_array

MAX_BITS = 16


def _levels(bits: int) -> int:
    if isinstance(bits, bool) or not isinstance(bits, int | np.integer) or not 2 <= bits <= MAX_BITS:
        raise InputError(f"bits: expected an integer in [2, {MAX_BITS}], got {bits!r}")
    return (1 << int(bits)) - 2  # codes 1 .. 2^bits - 1; 0 = undefined


def encode_normals(normals: np.ndarray, bits: int = 12) -> np.ndarray:
    """(..., 3) float normals -> (..., 2) uint16 octahedral codes; zero (or non-finite) vectors -> (0, 0).

    Args:
        normals: (..., 3) float unit vectors, or zero where undefined (need not be exactly unit: each is
            projected onto the octahedron by its L1 norm).
        bits: bits per code, 2 to 16.
    """
    levels = _levels(bits)
    check_array("normals", normals, dtype_kind="f")
    if normals.ndim < 1 or normals.shape[-1] != 3:
        raise InputError(f"normals: expected shape (..., 3), got {normals.shape}")
    n = np.ascontiguousarray(normals, dtype=np.float32)
    x, y, z = (np.ascontiguousarray(n[..., k]) for k in range(3))  # planar copies: fast element-wise ops
    ax, ay = np.abs(x), np.abs(y)
    l1 = ax + ay + np.abs(z)
    defined = np.isfinite(l1) & (l1 > 1e-6)
    inv = np.divide(np.float32(1), l1, out=np.zeros_like(l1), where=defined)
    x *= inv
    y *= inv
    ax *= inv
    ay *= inv
    fold = z < 0
    # folded lower half: ((1 - |y|) sign(x), (1 - |x|) sign(y)), sign(0) = +1
    px = np.where(fold, np.copysign(1 - ay, np.where(x == 0, np.float32(1), x)), x)
    py = np.where(fold, np.copysign(1 - ax, np.where(y == 0, np.float32(1), y)), y)
    out = np.empty(n.shape[:-1] + (2,), dtype=np.uint16)
    scale = np.float32(levels / 2)
    for k, p in enumerate((px, py)):
        code = np.rint((np.clip(p, -1, 1) + 1) * scale) + 1
        code[~defined] = 0
        out[..., k] = code
    return out


def decode_normals(codes: np.ndarray, bits: int = 12) -> np.ndarray:
    """(..., 2) uint16 octahedral codes -> (..., 3) float32 unit normals, (0, 0, 0) where the code is (0, 0)."""
    levels = _levels(bits)
    check_array("codes", codes, dtype_kind="u")
    if codes.ndim < 1 or codes.shape[-1] != 2:
        raise InputError(f"codes: expected shape (..., 2), got {codes.shape}")
    c = np.asarray(codes)
    defined = c[..., 0] > 0
    step = np.float32(2 / levels)
    px = (c[..., 0].astype(np.float32) - 1) * step - 1
    py = (c[..., 1].astype(np.float32) - 1) * step - 1
    z = 1 - np.abs(px) - np.abs(py)
    fold = z < 0
    x = np.where(fold, (1 - np.abs(py)) * np.where(px >= 0, np.float32(1), np.float32(-1)), px)
    y = np.where(fold, (1 - np.abs(px)) * np.where(py >= 0, np.float32(1), np.float32(-1)), py)
    inv = np.float32(1) / np.sqrt(x * x + y * y + z * z)
    inv = np.where(defined, inv, np.float32(0))
    out = np.empty(c.shape[:-1] + (3,), dtype=np.float32)
    out[..., 0], out[..., 1], out[..., 2] = x * inv, y * inv, z * inv
    return out
