"""TSDF fusion of depth maps into a triangle mesh, with optional per-pixel weights.

The package, by concept: ``config`` (:class:`FusionConfig`, :func:`occlusion_weights`), ``integrators``
(the frame update behind one protocol, :func:`make_integrator`), ``volume`` (:class:`TsdfVolume`), ``jobs``
(:func:`fuse_shard`, :func:`fuse_predictions`, :func:`write_mesh`), ``metrics`` (mesh distances).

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

from cnmprep.fusion.config import BACKENDS, WEIGHT_MODES, FusionConfig, occlusion_weights
from cnmprep.fusion.integrators import INTEGRATORS, Integrator, Open3DIntegrator, TorchIntegrator, make_integrator
from cnmprep.fusion.jobs import FusionResult, fuse_predictions, fuse_shard, mesh_is_done, write_mesh
from cnmprep.fusion.metrics import chamfer_distance, point_to_mesh_distance, sample_mesh_points
from cnmprep.fusion.volume import TsdfVolume

__all__ = ["BACKENDS", "INTEGRATORS", "WEIGHT_MODES", "chamfer_distance", "fuse_predictions", "fuse_shard",
           "FusionConfig", "FusionResult", "Integrator", "make_integrator", "mesh_is_done", "occlusion_weights",
           "Open3DIntegrator", "point_to_mesh_distance", "sample_mesh_points", "TorchIntegrator", "TsdfVolume",
           "write_mesh"]
