"""Plane measures and ``build-cnm`` time per frame, frame scope (the baseline) against scan scope, side by side.

Inputs: cluttered synthetic rooms (``SynthConfig(clutter=True)``) at 640x480 with Kinect-like noise and holes,
seeds 200-209 (held out: never used while tuning the scan planes, which used seeds 1-3; seeds 4-30 checked their
changes), 24 frames each with the camera moving 4x the default speed. Each scan is built in both scopes, one after
the other, by the real job (:func:`cnmprep.cnm.build_cnm_shard` on a converted shard) and measured against the
renderer's ground truth (:func:`cnmprep.qa.plane_measures.measure_build_cnm`; the measures of issue 11, and the
best IoU by the GT planes' width class, :func:`cnmprep.geometry.planes.metrics.plane_widths`, to show where the IoU
is lost). A third build takes the scan planes from the scene's exact mesh (``build-cnm --mesh``, its segmentation
timed with the job): what the frames' depth allows when the geometry is perfect. The two columns after it build
the same rooms in both scopes with the depth noise of real Kinect frames
(:data:`cnmprep.synth.sequence.CORRELATED_KINECT_NOISE`: spatially correlated and 1.8x stronger than the model the
planes assume; the holes are the same). The last column builds the same rooms in scan scope with the small tilted
pieces added (``SynthConfig(tilted=True)``: boards leaning 3-10 deg from upright, slabs propped 3-10 deg from level;
the rest of each room unchanged), against which the snaps to the scan's vertical are measured. ``--quick``: one
seed, 12 frames.
"""

from __future__ import annotations

import tempfile

import numpy as np

from cnmprep.cnm import CnmConfig
from cnmprep.geometry.planes.mesh import MeshPlaneConfig
from cnmprep.qa.plane_measures import measure_build_cnm
from cnmprep.synth import SynthConfig
from cnmprep.synth.sequence import CORRELATED_KINECT_NOISE

HELD_OUT_SEEDS = tuple(range(200, 210))
ROWS = [  # (key, label, how seeds combine, target)
    ("mean_iou", "per-frame mean best IoU", "mean", ">= 0.92"),
    ("recall", "recall at IoU 0.5", "mean", ">= 0.95"),
    ("iou_thin", "best IoU of thin GT planes (width 10-20 px: legs, rims, board edges), pooled", "mean", ""),
    ("iou_medium", "... of medium ones (width 20-40 px)", "mean", ""),
    ("iou_wide", "... of wide ones (width >= 40 px)", "mean", ""),
    ("deficit_thin_share", "thin planes' share of the IoU deficit", "mean", ""),
    ("curved_planar_max", "curved labelled planar, worst frame", "max", "<= 0.05"),
    ("crossing_merges", "merges across 60 deg", "sum", "0"),
    ("id_consistency", "id consistency", "mean", ">= 0.97 (scan)"),
    ("normal_err_mean_deg", "scan plane normal error, mean (deg)", "mean", "<= 0.3"),
    ("normal_err_median_deg", "scan plane normal error, median (deg)", "mean", ""),
    ("normal_err_mean_deg_5views", "... planes matched in >= 5 frames (deg)", "mean", ""),
    ("normal_err_tilted_mean_deg", "... planes 1-45 deg off upright and level (deg)", "mean", ""),
    ("normal_err_tilted_max_deg", "... the worst of them (deg)", "max", ""),
    ("cnm_deg", "CNM on planar pixels (deg)", "mean", "<= 0.5"),
    ("seconds_per_frame", "build-cnm seconds per frame", "mean", "scan <= frame"),
]


def _combine(values: list[float], how: str) -> float:
    values = [v for v in values if np.isfinite(v)]
    if not values:
        return float("nan")
    return float({"mean": np.mean, "max": np.max, "sum": np.sum}[how](values))


def run(quick: bool = False) -> str:
    seeds = HELD_OUT_SEEDS[:1] if quick else HELD_OUT_SEEDS
    frames = 12 if quick else 24
    results: dict[str, list[dict]] = {"frame": [], "scan": [], "mesh": [], "frame real noise": [],
                                      "scan real noise": [], "scan tilted": []}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            config = SynthConfig(seed=seed, num_frames=frames, clutter=True, step_scale=4.0)
            for scope in ("frame", "scan"):  # interleaved: both scopes see the same machine load
                results[scope].append(measure_build_cnm(config, CnmConfig(plane_scope=scope), f"{tmp}/{seed}"))
            results["mesh"].append(measure_build_cnm(config, CnmConfig(plane_scope="scan",
                                                                       mesh_planes=MeshPlaneConfig()),
                                                     f"{tmp}/{seed}", mesh=True))
            correlated = SynthConfig(seed=seed, num_frames=frames, clutter=True, step_scale=4.0,
                                     **CORRELATED_KINECT_NOISE)
            for scope in ("frame", "scan"):
                results[f"{scope} real noise"].append(measure_build_cnm(correlated, CnmConfig(plane_scope=scope),
                                                                        f"{tmp}/{seed}"))
            tilted = SynthConfig(seed=seed, num_frames=frames, clutter=True, step_scale=4.0, tilted=True)
            results["scan tilted"].append(measure_build_cnm(tilted, CnmConfig(plane_scope="scan"), f"{tmp}/{seed}"))
    lines = [f"## Scan planes: plane measures on cluttered rooms, held-out seeds {list(seeds)}, {frames} frames "
             "each at 640x480", "",
             "| measure | target | frame scope (baseline) | scan scope | scan / frame | scan scope, exact mesh | "
             "mesh / frame | frame scope, real noise | scan scope, real noise | scan scope, tilted pieces |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, label, how, target in ROWS:
        f = _combine([r[key] for r in results["frame"]], how)
        s = _combine([r[key] for r in results["scan"]], how)
        m = _combine([r[key] for r in results["mesh"]], how)
        ratio = s / f if np.isfinite(f) and f != 0 and np.isfinite(s) else float("nan")
        mesh_ratio = m / f if np.isfinite(f) and f != 0 and np.isfinite(m) else float("nan")
        fn = _combine([r[key] for r in results["frame real noise"]], how)
        sn = _combine([r[key] for r in results["scan real noise"]], how)
        st = _combine([r[key] for r in results["scan tilted"]], how)
        lines.append(f"| {label} | {target} | {f:.4g} | {s:.4g} | {ratio:.3g} | {m:.4g} | {mesh_ratio:.3g} | "
                     f"{fn:.4g} | {sn:.4g} | {st:.4g} |")
    lines.append("")
    lines.append("per seed (scan scope): " + "; ".join(
        f"seed {seed}: IoU {r['mean_iou']:.3f}, recall {r['recall']:.3f}, curved max {r['curved_planar_max']:.3f}, "
        f"ids {r['id_consistency']:.3f}, {r['scan_planes']} planes" for seed, r in zip(seeds, results["scan"],
                                                                                      strict=True)))
    lines.append("per seed (exact mesh): " + "; ".join(
        f"seed {seed}: IoU {r['mean_iou']:.3f}, recall {r['recall']:.3f}, {r['scan_planes']} planes"
        for seed, r in zip(seeds, results["mesh"], strict=True)))
    lines.append("per seed (scan scope, real noise): " + "; ".join(
        f"seed {seed}: IoU {r['mean_iou']:.3f}, recall {r['recall']:.3f}, curved max {r['curved_planar_max']:.3f}"
        for seed, r in zip(seeds, results["scan real noise"], strict=True)))
    lines.append("per seed (scan scope, tilted pieces): " + "; ".join(
        f"seed {seed}: IoU {r['mean_iou']:.3f}, {r['tilted_planes']} tilted planes matched, their normal error mean "
        f"{r['normal_err_tilted_mean_deg']:.2f} / max {r['normal_err_tilted_max_deg']:.2f} deg"
        for seed, r in zip(seeds, results["scan tilted"], strict=True)))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(run())
