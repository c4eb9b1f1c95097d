"""Settings of a fusion run and the per-pixel weights from an occlusion map."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.fusion.integrators import INTEGRATORS

__all__ = ["BACKENDS", "WEIGHT_MODES", "FusionConfig", "occlusion_weights"]

BACKENDS = tuple(INTEGRATORS)  # the integrators by name (cnmprep.fusion.integrators)
WEIGHT_MODES = ("none", "prob", "mask")


@dataclass
class FusionConfig:
    """Settings of one TSDF fusion run (saved in the mesh's side-car JSON).

    Attributes:
        voxel_size: voxel edge in metres.
        trunc: truncation distance in metres, at most ``block_resolution`` voxels; ``None`` = 4 voxels.
        depth_min, depth_max: depth outside [depth_min, depth_max] metres is ignored.
        weight_threshold: marching cubes uses voxels whose accumulated weight is strictly above this.
        backend: ``"torch"`` (own integrator, per-pixel weights) or ``"open3d"`` (masks only).
        device: ``"auto"`` (CUDA when torch and Open3D both have it, else CPU), ``"cpu"`` or ``"cuda"``.
        with_color: also fuse colour into the mesh's vertex colours.
        block_resolution: voxels per block edge of the sparse grid.
        torch_threads: CPU threads of the torch integrator while it runs (torch's setting is restored
            afterwards); None keeps torch's setting. Default 1: Open3D's OpenMP threads spin-wait after each
            of its calls and starve torch's own; measured at 1 cm on 640 x 480 frames on a 2-core machine,
            1 thread fused 12.3 frames/s, 2 threads 1.8 (9.4 with OMP_WAIT_POLICY=PASSIVE).
    """

    voxel_size: float = 0.01
    trunc: float | None = None
    depth_min: float = 0.1
    depth_max: float = 5.0
    weight_threshold: float = 0.5
    backend: str = "torch"
    device: str = "auto"
    with_color: bool = True
    block_resolution: int = 8
    torch_threads: int | None = 1

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise InputError(f"voxel_size must be > 0 metres, got {self.voxel_size}")
        if self.trunc is not None and not self.trunc >= self.voxel_size:
            raise InputError(f"trunc must be at least one voxel ({self.voxel_size} m), got {self.trunc}")
        if not 0 <= self.depth_min < self.depth_max:
            raise InputError(f"need 0 <= depth_min < depth_max, got {self.depth_min}, {self.depth_max}")
        if self.backend not in BACKENDS:
            raise InputError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        if self.trunc is not None and self.trunc > self.block_resolution * self.voxel_size + 1e-9:
            # Open3D's block-grid marching cubes loses the surface when the band spans more than about one
            # block (measured: 8^3 blocks, 1 cm voxels: complete up to 10 cm, empty from 15 cm).
            raise InputError(f"trunc must be at most block_resolution voxels "
                             f"({self.block_resolution * self.voxel_size:g} m), got {self.trunc}; "
                             f"raise block_resolution for a wider band")
        if self.block_resolution not in (4, 8, 16, 32):
            raise InputError(f"block_resolution must be 4, 8, 16 or 32, got {self.block_resolution}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise InputError(f"torch_threads must be >= 1 or None, got {self.torch_threads}")
        if self.weight_threshold < 0:
            raise InputError(f"weight_threshold must be >= 0, got {self.weight_threshold}")

    @property
    def trunc_m(self) -> float:
        """Truncation distance in metres."""
        return float(self.trunc) if self.trunc is not None else 4.0 * self.voxel_size


def occlusion_weights(prob: np.ndarray, mode: str, threshold: float = 0.5) -> np.ndarray | None:
    """Per-pixel fusion weights from an occlusion probability map.

    Args:
        prob: (H, W) float occlusion probability P in [0, 1] (high = occluded).
        mode: ``"prob"`` -> ``1 - P``; ``"mask"`` -> 1 where ``P <= threshold``, else 0; ``"none"`` -> None.
        threshold: used by ``"mask"``.
    Returns:
        (H, W) float32 weights in [0, 1], or None for ``"none"``.
    """
    if mode not in WEIGHT_MODES:
        raise InputError(f"weight mode must be one of {WEIGHT_MODES}, got {mode!r}")
    check_array("prob", prob, ndim=2, dtype_kind="f")
    if mode == "none":
        return None
    p = np.asarray(prob, dtype=np.float32)
    if not np.all(np.isfinite(p)) or p.min() < -1e-6 or p.max() > 1 + 1e-6:
        raise InputError(f"prob must be finite and in [0, 1], got range [{np.nanmin(p)}, {np.nanmax(p)}]")
    if mode == "prob":
        return np.clip(1.0 - p, 0.0, 1.0).astype(np.float32)
    if not 0 <= threshold <= 1:
        raise InputError(f"prob threshold must be in [0, 1], got {threshold}")
    return (p <= threshold).astype(np.float32)
