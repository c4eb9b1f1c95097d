"""Fusing a shard's ground-truth depth or a predictions file into a mesh, and writing the mesh with its summary."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from cnmprep.errors import DatasetError, InputError
from cnmprep.files import atomic_replace, atomic_write_text, remove_stale_temporaries, temporary_path
from cnmprep.formats.predictions import read_predictions
from cnmprep.formats.reader import open_shard
from cnmprep.fusion.config import FusionConfig, occlusion_weights
from cnmprep.fusion.volume import TsdfVolume
from cnmprep.names import check_scan_name, path_under

__all__ = ["FusionResult", "fuse_predictions", "fuse_shard", "mesh_is_done", "write_mesh"]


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
    (:func:`cnmprep.formats.predictions.read_predictions`); the poses and colour from ``<shard_dir>/<scan>.h5``.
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
