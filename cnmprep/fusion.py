"""TSDF fusion of depth maps into a triangle mesh, with optional per-pixel weights.

Two integrators share one sparse voxel store (Open3D's ``VoxelBlockGrid``: a hash map of 8^3 voxel
blocks, allocated only where depth lands) and one mesh extraction (its marching cubes):

* ``"torch"`` (default): our vectorised projective TSDF update written in torch, zero-copy on the
  grid's buffers (DLPack). It takes a per-pixel weight in [0, 1], so an occlusion map P gives weights
  ``1 - P`` (the paper's reconstruction) or a mask ``P <= threshold``. Runs on CUDA when both torch and
  Open3D see a GPU.
* ``"open3d"``: Open3D's own ``VoxelBlockGrid.integrate``; accepts only binary masks (masked pixels are
  given depth 0). Kept as the measured baseline (``benchmarks/bench_fusion.py``).

Both compute the same projective signed distance ``sdf = depth(u, v) - z`` of each voxel centre in the
camera frame, truncated at ``trunc`` metres and normalised to ``[-1, 1]``; voxels farther than ``trunc``
behind the surface are not updated. The running update is ``tsdf <- (W tsdf + w t) / (W + w)``,
``W <- W + w``.

Frames: poses are ``cam_to_world`` (camera x right, y down, z forward); meshes are in the world frame,
metres. Frames with an invalid (NaN) pose are skipped and counted, never fused.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch
import torch.utils.dlpack as torch_dlpack

from cnmprep.errors import DatasetError, InputError, check_array
from cnmprep.geometry.camera import pose_is_valid
from cnmprep.names import check_scan_name, path_under
from cnmprep.predictions import read_predictions
from cnmprep.shards import atomic_replace, atomic_write_text, open_shard, remove_stale_temporaries, temporary_path

__all__ = ["BACKENDS", "WEIGHT_MODES", "chamfer_distance", "fuse_predictions", "fuse_shard", "FusionConfig",
           "FusionResult", "mesh_is_done", "occlusion_weights", "point_to_mesh_distance", "sample_mesh_points",
           "TsdfVolume", "write_mesh"]

BACKENDS = ("torch", "open3d")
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


def _devices(requested: str) -> tuple[o3c.Device, torch.device]:
    cuda_ok = torch.cuda.is_available() and o3c.cuda.is_available()
    if requested == "cuda" and not cuda_ok:
        raise InputError("device 'cuda' requested but torch and Open3D do not both see a CUDA GPU")
    if requested == "cuda" or (requested == "auto" and cuda_ok):
        return o3c.Device("CUDA:0"), torch.device("cuda:0")
    return o3c.Device("CPU:0"), torch.device("cpu")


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


class TsdfVolume:
    """A sparse TSDF volume; integrate frames, then :meth:`extract_mesh`.

    Args:
        config: :class:`FusionConfig`.
    """

    def __init__(self, config: FusionConfig | None = None) -> None:
        self.config = config or FusionConfig()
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

    def _attr(self, name: str) -> torch.Tensor:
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
        cfg = self.config
        if cfg.backend == "open3d" and weight is not None and np.any((weight > 0) & (weight < 1)):
            raise InputError("the open3d backend takes only 0/1 masks as weights; use backend 'torch'")
        d = np.asarray(depth, dtype=np.float32).copy()
        d[~((d >= cfg.depth_min) & (d <= cfg.depth_max))] = 0.0
        if weight is not None:
            d[weight <= 0] = 0.0
        world_to_cam = np.linalg.inv(np.asarray(cam_to_world, dtype=np.float64))
        K64 = np.asarray(K, dtype=np.float64)
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d), device=self.o3d_device))
        K_t, E_t = o3c.Tensor(K64), o3c.Tensor(world_to_cam)
        trunc_multiplier = cfg.trunc_m / cfg.voxel_size
        blocks = self.grid.compute_unique_block_coordinates(depth_img, K_t, E_t, 1.0, cfg.depth_max,
                                                            trunc_multiplier)
        self.frames_integrated += 1
        if blocks.shape[0] == 0:
            return 0
        if cfg.backend == "open3d":
            # Open3D's integration kernel truncates projected coordinates to pixel indices (pixel centres at
            # +0.5); shifting the principal point by half a pixel gives it this project's convention. Without
            # it the fused surface is biased by ~4 mm on the test room (measured).
            K_t = o3c.Tensor(K64 + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))
            color_img = None
            if cfg.with_color:
                rgb = np.ascontiguousarray(color if color is not None else np.zeros((h, w, 3), np.uint8))
                color_img = o3d.t.geometry.Image(o3c.Tensor(rgb.astype(np.float32) / 255.0, device=self.o3d_device))
                self.grid.integrate(blocks, depth_img, color_img, K_t, K_t, E_t, 1.0, cfg.depth_max,
                                    trunc_multiplier)
            else:
                self.grid.integrate(blocks, depth_img, K_t, E_t, 1.0, cfg.depth_max, trunc_multiplier)
            return int(blocks.shape[0]) * cfg.block_resolution ** 3
        threads = torch.get_num_threads()
        if cfg.torch_threads is not None and self.torch_device.type == "cpu":
            torch.set_num_threads(cfg.torch_threads)
        try:
            return self._integrate_torch(d, K64, world_to_cam, blocks, color, weight)
        finally:
            torch.set_num_threads(threads)

    def _integrate_torch(self, depth: np.ndarray, K: np.ndarray, world_to_cam: np.ndarray, blocks: o3c.Tensor,
                         color: np.ndarray | None, weight: np.ndarray | None) -> int:
        cfg, dev = self.config, self.torch_device
        hashmap = self.grid.hashmap()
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
        tsdf = self._attr("tsdf").view(-1)
        wsum = self._attr("weight").view(-1)
        old_w = wsum.index_select(0, idx)
        new_w = old_w + obs_w
        tsdf.index_copy_(0, idx, (tsdf.index_select(0, idx) * old_w + obs_tsdf * obs_w) / new_w)
        wsum.index_copy_(0, idx, new_w)
        if cfg.with_color:
            col = self._attr("color").view(-1, 3)
            rgb = (torch.zeros(len(idx), 3, device=dev) if color is None  # 0..255, as Open3D stores it
                   else torch.as_tensor(np.ascontiguousarray(color), device=dev).view(-1, 3)
                   .index_select(0, pix).float())
            mixed = (col.index_select(0, idx) * old_w[:, None] + rgb * obs_w[:, None]) / new_w[:, None]
            col.index_copy_(0, idx, mixed)
        return int(idx.numel())

    def extract_mesh(self) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh of the zero level set (world frame, metres; vertex colours if fused)."""
        if self.num_blocks == 0 or float(self._attr("weight").max()) <= self.config.weight_threshold:
            return o3d.geometry.TriangleMesh()
        mesh = self.grid.extract_triangle_mesh(weight_threshold=self.config.weight_threshold).to_legacy()
        if mesh.has_vertex_colors():  # float rounding of the running average can exceed 1 by an ulp
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
        mesh.compute_vertex_normals()
        return mesh


@dataclass
class FusionResult:
    """Outcome of fusing a sequence: the mesh and what went into it."""

    mesh: o3d.geometry.TriangleMesh
    frames_fused: int
    frames_invalid_pose: int
    seconds: float
    config: FusionConfig
    source: str = ""
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-serialisable record of the run (config, counts, mesh size, timing)."""
        return {"source": self.source, "frames_fused": self.frames_fused,
                "frames_invalid_pose": self.frames_invalid_pose, "seconds": round(self.seconds, 3),
                "vertices": len(self.mesh.vertices), "triangles": len(self.mesh.triangles),
                "config": asdict(self.config), **self.extra}


def fuse_shard(shard_path: str | Path, config: FusionConfig | None = None, every: int = 1,
               max_frames: int | None = None) -> FusionResult:
    """Fuse the ground-truth depth of a shard (every ``every``-th frame) into a mesh.

    Frames with invalid poses are skipped and counted in ``frames_invalid_pose``.
    """
    if every < 1:
        raise InputError(f"every must be >= 1, got {every}")
    config = config or FusionConfig()
    start = time.perf_counter()
    volume = TsdfVolume(config)
    skipped = fused = 0
    with open_shard(shard_path) as shard:
        positions = list(range(0, len(shard), every))[:max_frames]
        for i in positions:
            if not shard.pose_valid[i]:
                skipped += 1
                continue
            frame = shard.read(i, fields=("color", "depth"))
            volume.integrate(frame["depth"], frame["K"], frame["pose"],
                             color=frame["color"] if config.with_color else None)
            fused += 1
    return FusionResult(volume.extract_mesh(), fused, skipped, time.perf_counter() - start, config,
                        source=str(shard_path))


def fuse_predictions(pred_path: str | Path, shard_dir: str | Path, config: FusionConfig | None = None,
                     weights: str = "prob", prob_threshold: float = 0.5, scan: str | None = None) -> FusionResult:
    """Fuse predicted depth maps of one scan into a mesh, weighted by the occlusion map.

    The depth, intrinsics and occlusion come from the predictions file
    (:func:`cnmprep.predictions.read_predictions`); the poses and colour from ``<shard_dir>/<scan>.h5``.
    ``weights``: ``"prob"`` (1 - P), ``"mask"`` (P <= ``prob_threshold``) or ``"none"``.
    ``scan`` may be omitted when the file holds a single scan.
    """
    preds = read_predictions(pred_path)
    scans = sorted(set(preds.scan))
    if scan is None:
        if len(scans) != 1:
            raise InputError(f"{pred_path} holds {len(scans)} scans {scans[:5]}...; choose one with scan=")
        scan = scans[0]
    elif scan not in scans:
        raise InputError(f"scan {scan!r} not in {pred_path} (it holds {scans[:5]})")
    if weights != "none" and preds.occlusion is None:
        raise DatasetError(pred_path, f"weights {weights!r} need an occlusion map, which the file lacks "
                                      "(model not refined?): use weights 'none'")
    config = config or FusionConfig()
    start = time.perf_counter()
    volume = TsdfVolume(config)
    fused = skipped = 0
    rows = [i for i, s in enumerate(preds.scan) if s == scan]
    with open_shard(path_under(shard_dir, f"{check_scan_name(scan, pred_path)}.h5")) as shard:
        for i in rows:
            depth = preds.depth[i]
            h, w = depth.shape
            try:
                pos = shard.index_of(int(preds.ref[i]))
            except KeyError:
                raise DatasetError(pred_path, f"frame {preds.ref[i]} of {scan} is not in {shard.path}") from None
            if not shard.pose_valid[pos]:
                skipped += 1
                continue
            frame = shard.read(pos, fields=("color",))
            K = preds.K[i]
            color = cv2.resize(frame["color"], (w, h), interpolation=cv2.INTER_AREA)
            weight = None
            if preds.occlusion is not None and weights != "none":
                prob = preds.occlusion[i]
                weight = occlusion_weights(np.clip(np.nan_to_num(prob, nan=1.0), 0.0, 1.0), weights, prob_threshold)
            volume.integrate(depth, K, frame["pose"], color=color, weight=weight)
            fused += 1
    return FusionResult(volume.extract_mesh(), fused, skipped, time.perf_counter() - start, config,
                        source=f"{pred_path}:{scan}",
                        extra={"weights": weights, "prob_threshold": prob_threshold, "scan": scan})


def _settings_json(settings: dict) -> str:
    def plain(v):
        if isinstance(v, FusionConfig):  # thread count changes the speed, not the mesh
            return {k: x for k, x in asdict(v).items() if k != "torch_threads"}
        return v
    return json.dumps({k: plain(v) for k, v in settings.items()}, sort_keys=True, default=str)


def write_mesh(result: FusionResult, path: str | Path, settings: dict | None = None) -> Path:
    """Write the mesh as binary PLY atomically, and ``<path>.json`` with :meth:`FusionResult.summary`.

    ``settings`` (what produced the mesh; FusionConfig values allowed) is stored in the side-car too, so
    :func:`mesh_is_done` can tell a finished mesh of the same settings from one of other settings.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise InputError(f"mesh output must end in .ply, got {path}")
    if len(result.mesh.triangles) == 0:
        raise DatasetError(path, f"fusion of {result.source} produced an empty mesh "
                                 f"({result.frames_fused} frames fused): check depth range and poses")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)  # left by a killed run
    tmp = temporary_path(path, suffix=".ply")
    if not o3d.io.write_triangle_mesh(tmp, result.mesh, write_ascii=False):
        tmp.unlink(missing_ok=True)
        raise DatasetError(path, "Open3D could not write the mesh")
    summary = result.summary()
    summary["settings"] = json.loads(_settings_json(settings or {"config": result.config}))
    # Side-car first, mesh last: a mesh under its final name always has its summary beside it.
    atomic_write_text(path.with_name(path.name + ".json"), json.dumps(summary, indent=2, sort_keys=True))
    atomic_replace(tmp, path)
    return path


def mesh_is_done(path: str | Path, settings: dict) -> bool:
    """True if ``path`` exists and its side-car records exactly ``settings`` (see :func:`write_mesh`)."""
    path = Path(path)
    side = path.with_name(path.name + ".json")
    if not (path.is_file() and side.is_file()):
        return False
    try:
        recorded = json.loads(side.read_text()).get("settings")
    except json.JSONDecodeError:
        return False
    return recorded == json.loads(_settings_json(settings))


def sample_mesh_points(mesh: o3d.geometry.TriangleMesh, num_points: int, seed: int = 0) -> np.ndarray:
    """(num_points, 3) float64 points sampled uniformly by area on a mesh's triangles."""
    if num_points <= 0:
        raise InputError(f"num_points must be positive, got {num_points}")
    verts, tris = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(tris) == 0:
        raise InputError("cannot sample points on a mesh without triangles")
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tris), size=num_points, p=area / area.sum())
    r1, r2 = rng.random(num_points), rng.random(num_points)
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * a[pick] + (s * (1 - r2))[:, None] * b[pick] + (s * r2)[:, None] * c[pick])


def point_to_mesh_distance(points: np.ndarray, mesh: o3d.geometry.TriangleMesh) -> np.ndarray:
    """(N,) float64 exact distances in metres from (N, 3) points to the nearest triangle of ``mesh``."""
    check_array("points", points, shape=(None, 3), dtype_kind="f")
    if len(mesh.triangles) == 0:
        raise InputError("cannot measure distances to a mesh without triangles")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    dist = scene.compute_distance(o3c.Tensor(np.asarray(points, dtype=np.float32)))
    return dist.numpy().astype(np.float64)


def chamfer_distance(mesh: o3d.geometry.TriangleMesh, reference_mesh: o3d.geometry.TriangleMesh,
                     reference_points: np.ndarray, num_samples: int = 200_000, seed: int = 0) -> dict[str, float]:
    """Two-sided surface distance of a fused mesh to the truth, in metres.

    ``accuracy``: mean distance of points sampled on ``mesh`` to ``reference_mesh`` (the true surfaces);
    ``completeness``: mean distance of ``reference_points`` (N, 3) (e.g. back-projected ground-truth
    depth, so only observed surfaces count) to ``mesh``; ``chamfer``: their mean.
    """
    check_array("reference_points", reference_points, shape=(None, 3), dtype_kind="f")
    acc = point_to_mesh_distance(sample_mesh_points(mesh, num_samples, seed), reference_mesh)
    comp = point_to_mesh_distance(np.asarray(reference_points, dtype=np.float64), mesh)
    return {"accuracy": float(acc.mean()), "completeness": float(comp.mean()),
            "chamfer": float(0.5 * (acc.mean() + comp.mean())),
            "accuracy_p95": float(np.percentile(acc, 95)), "completeness_p95": float(np.percentile(comp, 95))}
