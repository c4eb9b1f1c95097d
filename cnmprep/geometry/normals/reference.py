"""The release's unfold formulation of the local normals (benchmark baseline, equality tests)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.geometry.normals.primitives import _check_inputs, _rays


def normals_unfold_reference(depth: Tensor, K: Tensor, window: int = 9) -> Tensor:
    """The release's unfold formulation, kept as the benchmark baseline and for equality tests.

    For every pixel the k x k neighbours are unfolded into A (k*k, 3) of back-projected points (rows of
    neighbours with depth outside (0, 10) m zeroed), ``n = (A^T A)^-1 A^T 1`` with the identity substituted
    for ``(A^T A)^-1`` where ``det(A^T A) < 1e-5``, then normalised. The release's ``n`` points away from
    the camera (``n . X = 1 > 0``); it is negated here to follow this project's convention (facing the
    camera), and is computed at every pixel, valid or not, as the release does.

    Args:
        depth: (B, H, W) float metres; K: (B, 3, 3) or (3, 3).
    Returns:
        (B, 3, H, W) float32 unit normals facing the camera (zero where every neighbour is invalid).
    """
    depth, K, _ = _check_inputs(depth, K, window)
    b, h, w = depth.shape
    z = depth.to(torch.float32)
    ru, rv = _rays(K, h, w, torch.float32, z.device)
    valid = ((z > 0) & (z < 10)).to(torch.float32)
    points = torch.stack([ru * z, rv * z, z], dim=1) * valid[:, None]
    pad = window // 2
    cols = F.unfold(points, window, padding=pad)  # (B, 3*k*k, H*W)
    a = cols.view(b, 3, window * window, h * w).permute(0, 3, 2, 1)  # (B, HW, kk, 3)
    ata = a.transpose(-1, -2) @ a
    atb = a.sum(dim=-2, keepdim=True).transpose(-1, -2)  # A^T 1 over the (zeroed) rows
    det = torch.linalg.det(ata)
    eye = torch.eye(3, dtype=ata.dtype, device=ata.device).expand_as(ata)
    ata_safe = torch.where((det < 1e-5)[..., None, None], eye, ata)
    n = torch.linalg.solve(ata_safe, atb)[..., 0]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return -n.permute(0, 2, 1).reshape(b, 3, h, w)
