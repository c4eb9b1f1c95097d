"""The plane measures of ``build-cnm`` on a synthetic sequence against its exact ground truth (used by the
scan-plane tests and ``benchmarks/bench_scan_planes.py``).

A sequence is written as a converted shard (noisy depth, poses as recorded), ``build-cnm`` runs on it in the
scope asked for, and its plane ids and CNM are compared with the renderer's plane ids, curved mask and
normals (:class:`~cnmprep.geometry.planes.metrics.PlaneMeasureAccumulator`); in scan scope also the scan
planes' normals against the GT planes' (:func:`~cnmprep.geometry.planes.metrics.plane_normal_errors`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.errors import InputError, check_array
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.planes.metrics import PlaneMeasureAccumulator, plane_normal_errors
from cnmprep.synth.sequence import SynthConfig, SynthSequence, generate_sequence


def write_sequence_shard(seq: SynthSequence, path: str | Path) -> Path:
    """Write ``seq`` as a converted shard (no CNM) at ``path``; returns the path."""
    path = Path(path)
    cfg = seq.config
    with ShardWriter(path, scan=path.stem, dataset="synthetic", width=cfg.width, height=cfg.height,
                     config={"synthetic": cfg.to_dict()}) as writer:
        for f in seq.frames:
            writer.add_frame(frame_id=f.frame_id, depth=f.depth, K=seq.K, cam_to_world=f.cam_to_world,
                             color_jpeg=encode_jpeg(f.color), timestamp=f.timestamp)
    return path


def upright_tilt_deg(normal: np.ndarray) -> float:
    """Degrees (0-45) of a world unit ``normal`` (3,) from the nearest of upright (horizontal normal) and level
    (vertical normal), the synthetic world's z being up."""
    check_array("normal", normal, shape=(3,), dtype_kind="f")
    tilt = float(np.degrees(np.arccos(min(1.0, abs(float(normal[2]))))))
    return min(tilt, 90.0 - tilt)


def measure_build_cnm(config: SynthConfig, cnm_config, workdir: str | Path, mesh: bool = False) -> dict[str, Any]:
    """Run ``build_cnm_shard`` with ``cnm_config`` (a :class:`~cnmprep.cnm.CnmConfig`) on the sequence of
    ``config`` and measure its planes. With ``mesh`` the scan planes come from the scene's exact mesh
    (``build-cnm --mesh``; ``cnm_config`` must then be in scan scope with ``mesh_planes`` set); its
    segmentation is part of the time.

    Returns:
        ``asdict`` of :class:`~cnmprep.geometry.planes.metrics.PlaneMeasures` plus ``seconds_per_frame`` of the
        build, ``scan_planes`` (P, scan scope), ``normal_err_mean_deg`` / ``_median_deg`` / ``_max_deg`` (scan
        plane normals against the GT planes they are matched with most often; NaN in frame scope),
        ``normal_err_mean_deg_5views`` (the same over GT planes matched in at least 5 frames),
        ``normal_err_tilted_mean_deg`` / ``_max_deg`` and ``tilted_planes`` (the same over the matched GT planes
        more than 1 deg from both upright and level: what the snap to the vertical must leave alone) and
        ``record``.
    """
    from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard

    if not isinstance(config, SynthConfig) or not isinstance(cnm_config, CnmConfig):
        raise InputError("measure_build_cnm: expected a SynthConfig and a CnmConfig")
    workdir = Path(workdir)
    seq = generate_sequence(config, lazy=True)
    src = write_sequence_shard(seq, workdir / "in" / f"synth{config.seed}.h5")
    out_dir = workdir / f"out_{cnm_config.plane_scope}{'_mesh' if mesh else ''}"
    mesh_file = None
    if mesh:
        from cnmprep.geometry.planes.mesh_io import MESH_SUFFIX, write_mesh

        vertices, faces, _ = seq.room.mesh()
        mesh_file = str(write_mesh(workdir / "in" / f"{src.stem}{MESH_SUFFIX}", vertices, faces))
    start = time.perf_counter()
    record = build_cnm_shard(CnmTask(source=str(src), scan=src.stem, out_dir=str(out_dir), config=cnm_config,
                                     mesh=mesh_file))
    seconds = time.perf_counter() - start
    acc = PlaneMeasureAccumulator(cnm_config.plane_config)
    matched_frames: dict[int, int] = {}
    with open_shard(record["file"]) as shard:
        for i in range(len(shard)):
            fr = shard.read(i, fields=["depth", "plane", "cnm"])
            gt = seq.frames[i]
            scores = acc.add(fr["plane"], gt.plane_id, fr["depth"] > 0, gt.curved_mask, gt.normal_gt, fr["cnm"])
            for g in scores.gt_ids[scores.best_iou >= 0.5]:
                matched_frames[int(g)] = matched_frames.get(int(g), 0) + 1
        planes = shard.planes
    result = acc.result()
    out = dataclasses.asdict(result)
    out.pop("dominant_id")
    out.update(seconds_per_frame=seconds / record["frames"], record=record, scan_planes=record.get("scan_planes", 0))
    errors = {}
    gt_tilt = {p.id: upright_tilt_deg(p.normal) for p in seq.planes}
    if planes is not None:
        gt_normals = {p.id: p.normal for p in seq.planes}
        errors = plane_normal_errors(planes, gt_normals, result.dominant_id)
    vals = list(errors.values())
    nan = float("nan")
    out["normal_err_mean_deg"] = float(np.mean(vals)) if vals else nan
    out["normal_err_median_deg"] = float(np.median(vals)) if vals else nan
    out["normal_err_max_deg"] = float(np.max(vals)) if vals else nan
    # GT planes matched in at least 5 frames: fitted on many views
    many = [e for g, e in errors.items() if matched_frames.get(g, 0) >= 5]
    out["normal_err_mean_deg_5views"] = float(np.mean(many)) if many else nan
    tilted = [e for g, e in errors.items() if g in gt_tilt and gt_tilt[g] > 1.0]
    out["tilted_planes"] = len(tilted)
    out["normal_err_tilted_mean_deg"] = float(np.mean(tilted)) if tilted else nan
    out["normal_err_tilted_max_deg"] = float(np.max(tilted)) if tilted else nan
    return out
