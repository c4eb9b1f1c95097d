"""The TSDF update of one frame, behind one protocol: ``"torch"`` (per-pixel weights) and ``"open3d"`` (masks).

Both compute the projective signed distance ``sdf = depth(u, v) - z`` of each voxel centre of the frame's
blocks, truncated at ``trunc`` metres and normalised to ``[-1, 1]``, and the running update
``tsdf <- (W tsdf + w t) / (W + w)``, ``W <- W + w``. :func:`make_integrator` picks one by name.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import open3d.core as o3c
import torch
import torch.utils.dlpack as torch_dlpack

from cnmprep.errors import InputError

__all__ = ["INTEGRATORS", "Integrator", "Open3DIntegrator", "TorchIntegrator", "VoxelStore", "make_integrator"]


class VoxelStore(Protocol):
    """What an integrator needs of a volume (:class:`cnmprep.fusion.volume.TsdfVolume` is one)."""

    config: Any  # a FusionConfig
    grid: Any  # open3d.t.geometry.VoxelBlockGrid
    torch_device: torch.device
    o3d_device: o3c.Device

    def attribute(self, name: str) -> torch.Tensor: ...


class Integrator(Protocol):
    """Fuses one frame into a volume's grid.

    ``integrate`` gets the frame's blocks (already computed by the volume), its depth in metres with 0 where
    it is out of range or weighted 0 (as an array and as the Open3D image the blocks came from), its (3, 3)
    intrinsics, the (4, 4) world-to-camera transform and the
    optional (H, W, 3) uint8 colour and (H, W) weights in [0, 1]; it returns the voxels updated.
    """

    name: str
    fractional_weights: bool  # False: only 0/1 masks

    def integrate(self, volume: VoxelStore, blocks: o3c.Tensor, depth: np.ndarray, depth_image: Any,
                  K: np.ndarray, world_to_cam: np.ndarray, color: np.ndarray | None,
                  weight: np.ndarray | None) -> int: ...


class TorchIntegrator:
    """Our vectorised projective TSDF update in torch, zero-copy on the grid's buffers (DLPack); per-pixel
    weights; CUDA when both torch and Open3D see a GPU."""

    name = "torch"
    fractional_weights = True

    def integrate(self, volume: VoxelStore, blocks: o3c.Tensor, depth: np.ndarray, depth_image: Any,
                  K: np.ndarray, world_to_cam: np.ndarray, color: np.ndarray | None,
                  weight: np.ndarray | None) -> int:
        cfg = volume.config
        threads = torch.get_num_threads()
        if cfg.torch_threads is not None and volume.torch_device.type == "cpu":
            torch.set_num_threads(cfg.torch_threads)
        try:
            return self._update(volume, blocks, depth, K, world_to_cam, color, weight)
        finally:
            torch.set_num_threads(threads)

    def _update(self, volume: VoxelStore, blocks: o3c.Tensor, depth: np.ndarray, K: np.ndarray,
                world_to_cam: np.ndarray, color: np.ndarray | None, weight: np.ndarray | None) -> int:
        cfg, dev = volume.config, volume.torch_device
        hashmap = volume.grid.hashmap()
        hashmap.activate(blocks)
        buf_indices, _ = hashmap.find(blocks)
        res = cfg.block_resolution
        # Voxel (x, y, z) of the block with key k sits at (k res + (x, y, z)) voxel_size in the world, and its
        # values at buffer row buf res^3 + x + res (y + res z) (Open3D's layout, checked by the tests). The
        # projection K [R | t] is affine, so its per-voxel value is a per-block term plus a per-offset term:
        # two small products and broadcast additions instead of a (M, 3) x (3, 3) product.
        proj = torch.as_tensor(K @ world_to_cam[:3], dtype=torch.float64, device=dev)  # (3, 4)
        keys = torch_dlpack.from_dlpack(blocks.to_dlpack()).to(torch.float64) * (res * cfg.voxel_size)
        block_term = (keys @ proj[:, :3].T + proj[:, 3]).to(torch.float32)  # (B, 3)
        grid = torch.arange(res, device=dev, dtype=torch.float64) * cfg.voxel_size
        gz, gy, gx = torch.meshgrid(grid, grid, grid, indexing="ij")
        offsets = torch.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], dim=1)  # (res^3, 3)
        offset_term = (offsets @ proj[:, :3].T).to(torch.float32)
        px = (block_term[:, 0:1] + offset_term[:, 0]).view(-1)
        py = (block_term[:, 1:2] + offset_term[:, 1]).view(-1)
        z = (block_term[:, 2:3] + offset_term[:, 2]).view(-1)
        buf = torch_dlpack.from_dlpack(buf_indices.to_dlpack()).to(torch.int64)
        flat = (buf[:, None] * res**3 + torch.arange(res**3, device=dev)).view(-1)
        h, w = depth.shape
        # One pass over every voxel of the frustum blocks with masks, then a single compaction: boolean
        # indexing per step costs more than the arithmetic on a CPU.
        inv_z = z.clamp(min=1e-6).reciprocal_()
        u = px.mul_(inv_z).add_(0.5).floor_()
        v = py.mul_(inv_z).add_(0.5).floor_()
        valid = (z > 1e-6) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        pix = v.clamp_(0, h - 1).mul_(w).add_(u.clamp_(0, w - 1)).long()
        depth_flat = torch.as_tensor(depth, device=dev).view(-1)  # 0 where invalid or weight 0
        obs_depth = depth_flat.index_select(0, pix)
        valid &= obs_depth > 0
        sdf = obs_depth.sub_(z)
        valid &= sdf >= -cfg.trunc_m
        sel = valid.nonzero().squeeze(1)
        # index_select / index_copy_: several times faster than advanced indexing on CPU tensors.
        idx, pix = flat.index_select(0, sel), pix.index_select(0, sel)
        obs_tsdf = sdf.index_select(0, sel).div_(cfg.trunc_m).clamp_(max=1.0)
        if weight is not None:
            obs_w = torch.as_tensor(np.asarray(weight, dtype=np.float32), device=dev).view(-1).index_select(0, pix)
        else:
            obs_w = torch.ones_like(obs_tsdf)
        tsdf = volume.attribute("tsdf").view(-1)
        wsum = volume.attribute("weight").view(-1)
        old_w = wsum.index_select(0, idx)
        new_w = old_w + obs_w
        tsdf.index_copy_(0, idx, (tsdf.index_select(0, idx) * old_w + obs_tsdf * obs_w) / new_w)
        wsum.index_copy_(0, idx, new_w)
        if cfg.with_color:
            col = volume.attribute("color").view(-1, 3)
            rgb = (torch.zeros(len(idx), 3, device=dev) if color is None  # 0..255, as Open3D stores it
                   else torch.as_tensor(np.ascontiguousarray(color), device=dev).view(-1, 3)
                   .index_select(0, pix).float())
            mixed = (col.index_select(0, idx) * old_w[:, None] + rgb * obs_w[:, None]) / new_w[:, None]
            col.index_copy_(0, idx, mixed)
        return int(idx.numel())


class Open3DIntegrator:
    """Open3D's own ``VoxelBlockGrid.integrate`` (the measured baseline of ``benchmarks/bench_fusion.py``):
    masks only (masked pixels reach it as depth 0)."""

    name = "open3d"
    fractional_weights = False

    def integrate(self, volume: VoxelStore, blocks: o3c.Tensor, depth: np.ndarray, depth_image: Any,
                  K: np.ndarray, world_to_cam: np.ndarray, color: np.ndarray | None,
                  weight: np.ndarray | None) -> int:
        import open3d as o3d

        cfg = volume.config
        h, w = depth.shape
        # Open3D's integration kernel truncates projected coordinates to pixel indices (pixel centres at
        # +0.5); shifting the principal point by half a pixel gives it this project's convention. Without
        # it the fused surface is biased by ~4 mm on the test room (measured).
        K_t = o3c.Tensor(K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))
        E_t = o3c.Tensor(world_to_cam)
        trunc_multiplier = cfg.trunc_m / cfg.voxel_size
        if cfg.with_color:
            rgb = np.ascontiguousarray(color if color is not None else np.zeros((h, w, 3), np.uint8))
            color_img = o3d.t.geometry.Image(o3c.Tensor(rgb.astype(np.float32) / 255.0, device=volume.o3d_device))
            volume.grid.integrate(blocks, depth_image, color_img, K_t, K_t, E_t, 1.0, cfg.depth_max, trunc_multiplier)
        else:
            volume.grid.integrate(blocks, depth_image, K_t, E_t, 1.0, cfg.depth_max, trunc_multiplier)
        return int(blocks.shape[0]) * cfg.block_resolution ** 3


INTEGRATORS: dict[str, type[TorchIntegrator] | type[Open3DIntegrator]] = {
    "torch": TorchIntegrator, "open3d": Open3DIntegrator}
"""The integrators by name (``FusionConfig.backend``)."""


def make_integrator(backend: str) -> Integrator:
    """The integrator called ``backend`` (one of :data:`INTEGRATORS`)."""
    if backend not in INTEGRATORS:
        raise InputError(f"backend must be one of {tuple(INTEGRATORS)}, got {backend!r}")
    return INTEGRATORS[backend]()
