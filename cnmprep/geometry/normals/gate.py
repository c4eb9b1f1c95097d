"""The depth-edge gate: a neighbour counts in a pixel's window only if its depth is close enough to the
pixel's own (relative change per pixel of offset plus three sigma of the depth noise model)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.geometry.noise import depth_sigma


def _gate_threshold(z_centre: Tensor, offset_px: Tensor | float, edge_threshold: float, noise_sigma0: float) -> Tensor:
    """Largest |z_nb - z_centre| (metres) that still counts a neighbour ``offset_px`` pixels away (Chebyshev)."""
    return edge_threshold * offset_px * z_centre + 3.0 * math.sqrt(2.0) * depth_sigma(z_centre, noise_sigma0)


def _needs_gate(z: Tensor, valid: Tensor, size: int, edge_threshold: float, noise_sigma0: float) -> Tensor:
    """(B, H, W) bool: valid pixels whose window holds a valid neighbour that could fail the gate."""
    r = size // 2
    big = torch.finfo(z.dtype).max
    zmax = torch.where(valid, z, torch.full_like(z, -big))[:, None]
    zmin = torch.where(valid, -z, torch.full_like(z, -big))[:, None]
    zmax = F.max_pool2d(F.max_pool2d(zmax, (size, 1), 1, (r, 0)), (1, size), 1, (0, r))[:, 0]
    zmin = -F.max_pool2d(F.max_pool2d(zmin, (size, 1), 1, (r, 0)), (1, size), 1, (0, r))[:, 0]
    tau = _gate_threshold(z, 1.0, edge_threshold, noise_sigma0)
    return valid & ((zmax - z > tau) | (z - zmin > tau))


