"""A sparse TSDF volume (Open3D's ``VoxelBlockGrid``: a hash map of voxel blocks allocated only where depth
lands) with one mesh extraction (its marching cubes); the frame update is an :mod:`~cnmprep.fusion.integrators`
integrator."""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch
import torch.utils.dlpack as torch_dlpack

from cnmprep.errors import InputError, check_array
from cnmprep.fusion.config import FusionConfig
from cnmprep.fusion.integrators import make_integrator
from cnmprep.geometry.camera import pose_is_valid

__all__ = ["TsdfVolume"]


def _devices(requested: str) -> tuple[o3c.Device, torch.device]:
    cuda_ok = torch.cuda.is_available() and o3c.cuda.is_available()
    if requested == "cuda" and not cuda_ok:
        raise InputError("device 'cuda' requested but torch and Open3D do not both see a CUDA GPU")
    if requested == "cuda" or (requested == "auto" and cuda_ok):
        return o3c.Device("CUDA:0"), torch.device("cuda:0")
    return o3c.Device("CPU:0"), torch.device("cpu")


class TsdfVolume:
    """A sparse TSDF volume; integrate frames, then :meth:`extract_mesh`.

    Args:
        config: :class:`FusionConfig` (its ``backend`` names the integrator).
    """

    def __init__(self, config: FusionConfig | None = None) -> None:
        self.config = config or FusionConfig()
        self.integrator = make_integrator(self.config.backend)
        self.o3d_device, self.torch_device = _devices(self.config.device)
        names, dtypes = ["tsdf", "weight"], [o3c.float32, o3c.float32]
        channels: list[Any] = [1, 1]  # open3d's stubs type attr_channels as SizeVectors; it takes ints
        if self.config.with_color:
            names.append("color")
            dtypes.append(o3c.float32)
            channels.append(3)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=tuple(names), attr_dtypes=tuple(dtypes), attr_channels=tuple(channels),
            voxel_size=self.config.voxel_size, block_resolution=self.config.block_resolution,
            block_count=1000, device=self.o3d_device)
        self.frames_integrated = 0

    @property
    def num_blocks(self) -> int:
        """Allocated voxel blocks."""
        return int(self.grid.hashmap().size())

    def attribute(self, name: str) -> torch.Tensor:
        """The grid's ``tsdf``, ``weight`` or ``color`` buffer as a torch tensor (zero-copy)."""
        # Re-fetched after every activation: the grid's buffers move when its hash map grows.
        return torch_dlpack.from_dlpack(self.grid.attribute(name).to_dlpack())

    def integrate(self, depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                  color: np.ndarray | None = None, weight: np.ndarray | None = None) -> int:
        """Fuse one depth map.

        Args:
            depth: (H, W) float depth in metres, 0 = invalid.
            K: (3, 3) intrinsics of ``depth``.
            cam_to_world: (4, 4) finite camera-to-world pose.
            color: (H, W, 3) uint8 RGB, used when the config has ``with_color``.
            weight: (H, W) float per-pixel weight in [0, 1] (None = 1 everywhere). The ``"open3d"``
                backend accepts only 0/1 weights.
        Returns:
            Number of voxels updated (``"open3d"`` backend: voxels of the blocks it visited).
        """
        check_array("depth", depth, ndim=2, dtype_kind="fiu")
        h, w = depth.shape
        check_array("K", K, shape=(3, 3), dtype_kind="fiu")
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        if not np.all(np.isfinite(cam_to_world)):
            raise InputError("cam_to_world is not finite (invalid pose): skip the frame instead of fusing it")
        if not pose_is_valid(cam_to_world):
            raise InputError("cam_to_world is not a rigid transform (rotation not orthonormal with det +1, "
                             f"or last row not (0, 0, 0, 1)): {np.round(cam_to_world, 4).tolist()}")
        if color is not None:
            check_array("color", color, shape=(h, w, 3), dtype_kind="u")
        if weight is not None:
            check_array("weight", weight, shape=(h, w), dtype_kind="fiu")
            if not np.all(np.isfinite(weight)) or weight.min() < 0 or weight.max() > 1:
                raise InputError(f"weight must be finite and in [0, 1], got [{weight.min()}, {weight.max()}]")
            if not self.integrator.fractional_weights and np.any((weight > 0) & (weight < 1)):
                raise InputError(f"the {self.integrator.name} backend takes only 0/1 masks as weights; "
                                 "use backend 'torch'")
        cfg = self.config
        d = np.asarray(depth, dtype=np.float32).copy()
        d[~((d >= cfg.depth_min) & (d <= cfg.depth_max))] = 0.0
        if weight is not None:
            d[weight <= 0] = 0.0
        world_to_cam = np.linalg.inv(np.asarray(cam_to_world, dtype=np.float64))
        K64 = np.asarray(K, dtype=np.float64)
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d), device=self.o3d_device))
        blocks = self.grid.compute_unique_block_coordinates(depth_img, o3c.Tensor(K64), o3c.Tensor(world_to_cam),
                                                            1.0, cfg.depth_max, cfg.trunc_m / cfg.voxel_size)
        self.frames_integrated += 1
        if blocks.shape[0] == 0:
            return 0
        return self.integrator.integrate(self, blocks, d, depth_img, K64, world_to_cam, color, weight)

    def extract_mesh(self) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh of the zero level set (world frame, metres; vertex colours if fused)."""
        if self.num_blocks == 0 or float(self.attribute("weight").max()) <= self.config.weight_threshold:
            return o3d.geometry.TriangleMesh()
        mesh = self.grid.extract_triangle_mesh(weight_threshold=self.config.weight_threshold).to_legacy()
        if mesh.has_vertex_colors():  # float rounding of the running average can exceed 1 by an ulp
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
        mesh.compute_vertex_normals()
        return mesh
