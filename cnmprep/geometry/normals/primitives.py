"""Shared pieces of the normal estimators: input checks, pixel rays, small 3x3 algebra on tensors of
matrix entries, orientation towards the camera, valid-depth masks, fast 1-D gathers."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from cnmprep.errors import InputError, check_shape


def _check_inputs(depth: Tensor, K: Tensor, window: int) -> tuple[Tensor, Tensor, bool]:
    """Validate and bring ``depth`` to (B, H, W), ``K`` to (B, 3, 3); returns (depth, K, was_batched)."""
    check_shape("depth", depth, "H W | B H W", kind="f", tensor=True)
    batched = depth.ndim == 3
    if not batched:
        depth = depth[None]
    b, h, w = depth.shape
    if h == 0 or w == 0 or b == 0:
        raise InputError(f"depth: expected a non-empty frame, got shape {tuple(depth.shape)}")
    check_shape("K", K, "3 3 | B 3 3", tensor=True, sizes={"B": b})
    if K.ndim == 2:
        K = K[None].expand(b, 3, 3)
    K = K.to(device=depth.device, dtype=K.dtype if K.dtype.is_floating_point else torch.float64)
    if not bool(torch.isfinite(K).all()):
        raise InputError("K: expected finite intrinsics, got NaN or infinite values")
    if bool((K[:, 0, 0] <= 0).any()) or bool((K[:, 1, 1] <= 0).any()):
        raise InputError(f"K: expected positive focal lengths, got fx={K[:, 0, 0].tolist()}, fy={K[:, 1, 1].tolist()}")
    if not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise InputError(f"window: expected an odd integer >= 3, got {window!r}")
    return depth, K, batched




def _rays(K: Tensor, h: int, w: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Per-pixel ray components ``((u - cx) / fx, (v - cy) / fy)``, each (B, H, W) (z component is 1)."""
    K = K.to(device=device, dtype=dtype)
    u = torch.arange(w, device=device, dtype=dtype)
    v = torch.arange(h, device=device, dtype=dtype)
    ru = (u[None, None, :] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    rv = (v[None, :, None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return ru.expand(-1, h, w), rv.expand(-1, h, w)




def _adjugate(c: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """Adjugate (a00, a01, a02, a11, a12, a22) of symmetric 3x3 matrices given by their 6 entries."""
    c00, c01, c02, c11, c12, c22 = c
    return (c11 * c22 - c12 * c12, c02 * c12 - c01 * c22, c01 * c12 - c02 * c11,
            c00 * c22 - c02 * c02, c01 * c02 - c00 * c12, c00 * c11 - c01 * c01)


def _matvec(a: Sequence[Tensor], v: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    a00, a01, a02, a11, a12, a22 = a
    return (a00 * v[0] + a01 * v[1] + a02 * v[2],
            a01 * v[0] + a11 * v[1] + a12 * v[2],
            a02 * v[0] + a12 * v[1] + a22 * v[2])


def _normalise(v: Sequence[Tensor], eps: float) -> tuple[tuple[Tensor, Tensor, Tensor], Tensor]:
    norm_sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    ok = norm_sq > eps
    inv = torch.rsqrt(torch.where(ok, norm_sq, torch.ones_like(norm_sq)))
    return (v[0] * inv, v[1] * inv, v[2] * inv), ok




def _face_camera(normal: Tensor, ru: Tensor, rv: Tensor) -> Tensor:
    """Flip normals (B, 3, H, W) so that ``n . ray < 0`` (facing the camera along the pixel's own ray)."""
    facing = normal[:, 0] * ru + normal[:, 1] * rv + normal[:, 2]
    return torch.where((facing > 0)[:, None], -normal, normal)


def _valid_depth(depth: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """(depth > min_depth) & (depth < max_depth): false for NaN and infinite values too."""
    return (depth > min_depth) & (depth < max_depth)


def _take(flat: Tensor, index: Tensor) -> Tensor:
    """``flat[index]`` for a 1-D tensor (index_select is several times faster than advanced indexing)."""
    return flat.index_select(0, index.reshape(-1)).view(index.shape)


