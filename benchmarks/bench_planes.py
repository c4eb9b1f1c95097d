"""Plane segmentation at 640 x 480: ``ransac`` and ``grow`` vs a loop of Open3D ``segment_plane`` calls.

Input: the first frame of synthetic rooms (``cnmprep.synth``, seeds 0..3, Kinect-like noise and holes),
640 x 480, with local normals from ``estimate_normals(window=9, adaptive=True)`` computed before timing
(the time excludes the normals). Quality against the renderer's ground truth: mean best-match IoU over
the GT planes that PlaneRCNN's cleaning keeps (pooled over frames), curved-surface pixels labelled
planar, and the PlaneRCNN segmentation metrics (RI, VOI in nats, SC) on the GT plane pixels.

Baseline: Open3D's single-plane RANSAC looped on the valid points, removing the inliers each time, up to
10 planes or until fewer than 500 inliers (distance 3 cm, 3-point samples, 1000 iterations).
Ours run single-threaded (numpy/BLAS, OpenCV, torch limited to one thread); Open3D uses its own
OpenMP threads (set OMP_NUM_THREADS=1 before starting Python to pin it to one core).
"""

from __future__ import annotations

import time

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
    """Run ``segment(frame, seed) -> labels`` on every frame; quality and the median time per frame."""
    times, cpu_times, ious, curved, scores = [], [], [], [], []
    for index, frame in enumerate(frames):
        runs, cpu_runs = [], []
        for _ in range(repeats):
            start, cpu_start = time.perf_counter(), time.process_time()
            labels = segment(frame, index)
            runs.append(time.perf_counter() - start)
            cpu_runs.append(time.process_time() - cpu_start)
        times.append(float(np.median(runs)))
        cpu_times.append(float(np.median(cpu_runs)))
        ious.extend(plane_iou_scores(labels, frame["gt"]).best_iou.tolist())
        curved.append(curved_as_planar(labels, frame["curved"], frame["depth_valid"]))
        scores.append(segmentation_scores(labels, frame["gt"]))
    return {"iou": float(np.mean(ious)), "curved": float(np.mean(curved)), "ms": 1e3 * float(np.mean(times)),
            "cpu_ms": 1e3 * float(np.mean(cpu_times)),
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
    repeats = 1 if quick else 5

    def ours(method: str):
        return lambda frame, seed: segment_planes(frame["depth"], frame["K"], frame["normals"], frame["valid"],
                                                  method=method, seed=seed).labels

    results = {}
    results["open3d"] = evaluate(frames, lambda frame, seed: open3d_planes(frame["depth"], frame["K"], seed), 1)
    limit = threadpool_limits(1) if threadpool_limits else None
    try:
        for method in ("ransac", "grow"):
            results[method] = evaluate(frames, ours(method), repeats)
    finally:
        if limit is not None:
            limit.unregister()
    gt_planes = sum(len(plane_iou_scores(f["gt"], f["gt"]).gt_ids) for f in frames)
    lines = [f"### Plane segmentation, 640x480, {len(frames)} noisy synthetic frames, {gt_planes} GT planes "
             f"(CPU, 1 thread for ours, shared 2-core machine)", "",
             "| method | mean IoU | curved as planar | RI | VOI | SC | ms / frame (wall) | CPU ms / frame "
             "| speed vs Open3D (wall) |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    base_ms = results["open3d"]["ms"]
    names = {"open3d": "Open3D segment_plane loop (baseline)", "ransac": "ransac (default)", "grow": "grow"}
    for key in ("open3d", "ransac", "grow"):
        r = results[key]
        lines.append(f"| {names[key]} | {r['iou']:.3f} | {100 * r['curved']:.1f} % | {r['ri']:.3f} | "
                     f"{r['voi']:.3f} | {r['sc']:.3f} | {r['ms']:.1f} | {r['cpu_ms']:.1f} | {base_ms / r['ms']:.1f}x |")
    lines += ["", "CPU ms: process CPU time (all threads of the process), less sensitive than wall time to the other "
              "jobs sharing the machine; Open3D's is the sum over its OpenMP threads."]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
