"""Plane segmentation at 640 x 480: ``ransac`` and ``grow`` vs a loop of Open3D ``segment_plane`` calls.

Input: the first frame of synthetic rooms (``cnmprep.synth``, seeds 0..3, Kinect-like noise and holes),
640 x 480, with local normals from ``estimate_normals(window=9, adaptive=True)`` computed before timing
(the time excludes the normals). Quality against the renderer's ground truth: mean best-match IoU over
the GT planes that PlaneRCNN's cleaning keeps (pooled over frames), curved-surface pixels labelled
planar, and the PlaneRCNN segmentation metrics (RI, VOI in nats, SC) on the GT plane pixels.

Baseline: Open3D's single-plane RANSAC looped on the valid points, removing the inliers each time, up to
10 planes or until fewer than 500 inliers (distance 3 cm, 3-point samples, 1000 iterations). It runs in
child processes, after ours (its worker threads keep spinning for a while after each call and would
steal the CPU from the timing of ours): once pinned to one core (``os.sched_setaffinity``; Open3D's
threads ignore OMP_NUM_THREADS) for the like-for-like comparison, once on all cores.
Ours run single-threaded (numpy/BLAS, OpenCV, torch limited to one thread), median of 5 runs per frame,
with the allocator setting of the command-line tools (:func:`cnmprep.runtime.tune_allocator`, applied by
``benchmarks.run_all``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from cnmprep.geometry.planes import (
    clean_labels,
    curved_as_planar,
    plane_iou_scores,
    segment_planes,
    segmentation_scores,
)

SEEDS = (0, 1, 2, 3)
WIDTH, HEIGHT = 640, 480
OPEN3D_MAX_PLANES = 10
OPEN3D_DISTANCE = 0.03
OPEN3D_MIN_INLIERS = 500


def load_frames() -> list[dict]:
    """Synthetic frames with depth, K, normals, valid, GT plane ids (cleaned) and the curved mask."""
    from cnmprep.geometry.normals import estimate_normals
    from cnmprep.synth import SynthConfig, generate_sequence

    frames = []
    for seed in SEEDS:
        seq = generate_sequence(SynthConfig(seed=seed, num_frames=1, width=WIDTH, height=HEIGHT, noise=True))
        frame = seq.frames[0]
        normals, valid = estimate_normals(frame.depth, seq.K, window=9, adaptive=True)
        depth_valid = frame.depth > 0
        frames.append({"depth": frame.depth, "K": seq.K, "normals": normals, "valid": valid,
                       "gt": clean_labels(frame.plane_id, depth_valid), "curved": frame.curved_mask,
                       "depth_valid": depth_valid})
    return frames


def open3d_planes(depth: np.ndarray, K: np.ndarray, seed: int) -> np.ndarray:
    """(H, W) int32 labels from a loop of Open3D ``segment_plane`` on the valid points."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    labels = np.zeros(h * w, dtype=np.int32)
    remaining = np.arange(len(points))
    for plane in range(1, OPEN3D_MAX_PLANES + 1):
        if len(remaining) < OPEN3D_MIN_INLIERS:
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[remaining]))
        _, inliers = cloud.segment_plane(distance_threshold=OPEN3D_DISTANCE, ransac_n=3, num_iterations=1000)
        inliers = np.asarray(inliers)
        if len(inliers) < OPEN3D_MIN_INLIERS:
            break
        labels[v[remaining[inliers]] * w + u[remaining[inliers]]] = plane
        remaining = np.delete(remaining, inliers)
    return labels.reshape(h, w)


def evaluate(frames: list[dict], segment, repeats: int) -> dict:
    """Run ``segment(frame, seed) -> labels`` on every frame (one warm-up run first); quality and the mean
    over the frames of the median time per frame."""
    times, cpu_times, labels = [], [], []
    for index, frame in enumerate(frames):
        labels.append(segment(frame, index))
        runs, cpu_runs = [], []
        for _ in range(repeats):
            start, cpu_start = time.perf_counter(), time.process_time()
            segment(frame, index)
            runs.append(time.perf_counter() - start)
            cpu_runs.append(time.process_time() - cpu_start)
        times.append(float(np.median(runs)))
        cpu_times.append(float(np.median(cpu_runs)))
    result = quality(frames, labels)
    result.update(ms=1e3 * float(np.mean(times)), cpu_ms=1e3 * float(np.mean(cpu_times)))
    return result


def _open3d_child(frames_file: str, out_file: str, one_core: bool) -> None:
    """Child process body: the Open3D loop on every saved frame; labels and per-frame times to ``out_file``."""
    if one_core:
        if not hasattr(os, "sched_setaffinity"):
            raise SystemExit("pinning to one core needs os.sched_setaffinity (Linux)")
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    data = np.load(frames_file)
    labels, wall, cpu = [], [], []
    for index in range(int(data["count"])):
        start, cpu_start = time.perf_counter(), time.process_time()
        labels.append(open3d_planes(data[f"depth{index}"], data[f"K{index}"], index))
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cpu_start)
    np.savez(out_file, labels=np.stack(labels), wall=np.array(wall), cpu=np.array(cpu))


def open3d_results(frames: list[dict], one_core: bool) -> dict:
    """Quality and mean ms per frame of the Open3D loop, run in a child process."""
    with tempfile.TemporaryDirectory() as tmp:
        frames_file, out_file = str(Path(tmp) / "frames.npz"), str(Path(tmp) / "out.npz")
        arrays = {"count": len(frames)}
        for index, frame in enumerate(frames):
            arrays[f"depth{index}"], arrays[f"K{index}"] = frame["depth"], frame["K"]
        np.savez(frames_file, **arrays)
        subprocess.run([sys.executable, "-m", "benchmarks.bench_planes", "--open3d-child", frames_file, out_file,
                        json.dumps(one_core)], check=True)
        out = np.load(out_file)
        labels, wall, cpu = out["labels"], out["wall"], out["cpu"]
    result = quality(frames, list(labels))
    result.update(ms=1e3 * float(np.mean(wall)), cpu_ms=1e3 * float(np.mean(cpu)))
    return result


def quality(frames: list[dict], labels: list[np.ndarray]) -> dict:
    """Mean best IoU (pooled over GT planes), curved-as-planar and the segmentation scores (frame means)."""
    ious, curved, scores = [], [], []
    for frame, lab in zip(frames, labels):
        ious.extend(plane_iou_scores(lab, frame["gt"]).best_iou.tolist())
        curved.append(curved_as_planar(lab, frame["curved"], frame["depth_valid"]))
        scores.append(segmentation_scores(lab, frame["gt"]))
    return {"iou": float(np.mean(ious)), "curved": float(np.mean(curved)),
            "ri": float(np.mean([s["ri"] for s in scores])), "voi": float(np.mean([s["voi"] for s in scores])),
            "sc": float(np.mean([s["sc"] for s in scores]))}


def run(quick: bool = False) -> str:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - scikit-learn brings it
        threadpool_limits = None
    frames = load_frames()
    repeats = 3 if quick else 5

    def ours(method: str):
        return lambda frame, seed: segment_planes(frame["depth"], frame["K"], frame["normals"], frame["valid"],
                                                  method=method, seed=seed).labels

    results = {}
    limit = threadpool_limits(1) if threadpool_limits else None
    try:
        for method in ("ransac", "grow"):
            results[method] = evaluate(frames, ours(method), repeats)
    finally:
        if limit is not None:
            limit.unregister()
    results["open3d_1"] = open3d_results(frames, one_core=True)
    results["open3d_all"] = open3d_results(frames, one_core=False)
    gt_planes = sum(len(plane_iou_scores(f["gt"], f["gt"]).gt_ids) for f in frames)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    lines = [f"### Plane segmentation, 640x480, {len(frames)} noisy synthetic frames, {gt_planes} GT planes "
             f"(ours on 1 thread; this machine has {cores} cores)", "",
             "| method | mean IoU | curved as planar | RI | VOI | SC | ms / frame (wall) | CPU ms / frame "
             "| speed vs Open3D on 1 core | vs Open3D on all cores |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    one_core_ms, all_cores_ms = results["open3d_1"]["ms"], results["open3d_all"]["ms"]
    names = {"open3d_1": "Open3D segment_plane loop, 1 core (baseline)",
             "open3d_all": f"Open3D segment_plane loop, {cores} cores", "ransac": "ransac (default)", "grow": "grow"}
    for key in ("open3d_1", "open3d_all", "ransac", "grow"):
        r = results[key]
        lines.append(f"| {names[key]} | {r['iou']:.3f} | {100 * r['curved']:.1f} % | {r['ri']:.3f} | "
                     f"{r['voi']:.3f} | {r['sc']:.3f} | {r['ms']:.1f} | {r['cpu_ms']:.1f} | "
                     f"{one_core_ms / r['ms']:.1f}x | {all_cores_ms / r['ms']:.1f}x |")
    lines += ["", "ms: mean over the frames of the median of the runs per frame (Open3D: one run); CPU ms: process "
              "CPU time (Open3D's sums its threads)."]
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--open3d-child":
        _open3d_child(sys.argv[2], sys.argv[3], json.loads(sys.argv[4]))
    else:
        print(run(quick="--quick" in sys.argv))
