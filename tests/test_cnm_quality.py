"""Quality of the CNM ground truth against exact synthetic ground truth, and a sanity check on real frames.

Synthetic 640x480 rooms with Kinect-level noise (sigma = 1.425e-3 z^2) and holes: local normals on every
valid pixel must reach mean <= 6 deg and median <= 3 deg and beat open3d's KNN-30 normal estimation on
the same frames; CNM normals on ground-truth planar pixels must reach mean <= 1 deg.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cnmprep.cnm import CnmConfig, compute_frame_cnm
from cnmprep.geometry.camera import backproject
from cnmprep.geometry.normals import estimate_normals
from cnmprep.synth import SynthConfig, generate_sequence


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a.astype(np.float64) * b, axis=-1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def frames():
    """Three noisy 640x480 frames of three rooms (two with curved objects), with their intrinsics."""
    out = []
    for seed in (0, 1, 3):
        seq = generate_sequence(SynthConfig(seed=seed, num_frames=1))
        out.append((seq.frames[0], seq.K))
    return out


def open3d_knn_normals(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    valid = depth > 0
    points = backproject(depth, K)[valid]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    normals = np.asarray(cloud.normals)
    normals[np.sum(normals * points, axis=1) > 0] *= -1  # face the camera, as ours
    return normals, valid


def test_local_normals_meet_targets_and_beat_open3d(frames):
    for frame, K in frames:
        assert frame.curved_mask.any() or frame.plane_id.any()
        normals, valid = estimate_normals(frame.depth, K, adaptive=True)
        has_depth = frame.depth > 0
        assert valid[has_depth].mean() > 0.995
        assert not valid[~has_depth].any()
        ours = angle_deg(normals[has_depth & valid], frame.normal_gt[has_depth & valid])
        assert ours.mean() <= 6.0 and np.median(ours) <= 3.0, (ours.mean(), np.median(ours))
        o3d_normals, o3d_valid = open3d_knn_normals(frame.depth, K)
        theirs = angle_deg(o3d_normals, frame.normal_gt[o3d_valid])
        assert ours.mean() < theirs.mean() and np.median(ours) < np.median(theirs)
        if frame.curved_mask.any():
            curved = angle_deg(normals[has_depth & frame.curved_mask], frame.normal_gt[has_depth & frame.curved_mask])
            assert curved.mean() < 6.0


@pytest.mark.parametrize("planes", ["ransac", "grow"])
def test_cnm_on_planar_pixels_within_one_degree(frames, planes):
    for i, (frame, K) in enumerate(frames):
        out = compute_frame_cnm(frame.depth, K, CnmConfig(planes=planes), frame_seed=i)
        planar = (frame.depth > 0) & (frame.plane_id > 0)
        error = angle_deg(out["cnm"][planar], frame.normal_gt[planar])
        assert error.mean() <= 1.0, (planes, i, error.mean())
        assert out["stats"]["planar_coverage"] > 0.6
        # Curved objects are hardly ever labelled planar.
        curved = (frame.depth > 0) & frame.curved_mask
        if curved.sum() > 1000:
            assert (out["plane"][curved] > 0).mean() < 0.10


@pytest.mark.real_data
def test_real_7scenes_planes_are_mostly_perpendicular(sevenscenes_seq):
    from cnmprep.datasets import find_scans

    reader = find_scans(sevenscenes_seq)[0]
    wanted = {150, 190}
    for frame in reader.frames():
        if frame.frame_id not in wanted:
            continue
        out = compute_frame_cnm(frame.depth, frame.K_depth, CnmConfig(), frame.frame_id)
        assert out["stats"]["planar_coverage"] > 0.5
        params, labels = out["plane_params"], out["plane"]
        areas = np.bincount(labels.ravel(), minlength=len(params) + 1)[1:]
        top = np.argsort(-areas)[:4]
        between = {(int(a), int(b)): float(np.degrees(np.arccos(min(1.0, abs(params[a, :3] @ params[b, :3])))))
                   for a, b in itertools.combinations(top, 2)}
        # The largest plane against the largest one not parallel to it (walls, cabinet fronts, floor).
        crossing = [angle for (a, _), angle in between.items() if a == top[0] and angle > 30]
        assert crossing and abs(crossing[0] - 90) < 6, between
