"""Plane segmentation quality on synthetic rooms with Kinect-like noise and holes (ground truth from the
renderer): best-match IoU, curved surfaces, no wall merged with floor, segmentation metrics."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.geometry.planes import (
    clean_labels,
    curved_as_planar,
    plane_iou_scores,
    segment_planes,
    segmentation_scores,
)
from cnmprep.geometry.planes.metrics import crossing_merges

synth = pytest.importorskip("cnmprep.synth")
normals_module = pytest.importorskip("cnmprep.geometry.normals")

# (width, height, seeds): five small rooms, and two at the 640x480 the thresholds are stated for
SCENES = [(320, 240, (0, 1, 2, 3, 4)), (640, 480, (5, 6))]


@pytest.fixture(scope="module", params=SCENES, ids=lambda scene: f"{scene[0]}x{scene[1]}")
def frames(request):
    width, height, seeds = request.param
    out = []
    for seed in seeds:
        seq = synth.generate_sequence(synth.SynthConfig(seed=seed, num_frames=1, width=width, height=height,
                                                        noise=True))
        frame = seq.frames[0]
        normals, valid = normals_module.estimate_normals(frame.depth, seq.K, window=9, adaptive=True)
        out.append((seq.K, frame, normals, valid))
    return out


@pytest.mark.parametrize("method", ["ransac", "grow"])
def test_quality_on_noisy_synthetic_rooms(frames, method):
    best_ious, curved, crossings, scores = [], [], 0, []
    for k, frame, normals, valid in frames:
        seg = segment_planes(frame.depth, k, normals, valid, method=method, seed=0)
        depth_valid = frame.depth > 0
        # evaluated GT planes: those PlaneRCNN's per-frame cleaning keeps (>= 500 px at 640x480, scaled)
        gt = clean_labels(frame.plane_id, depth_valid, seg.config)
        result = plane_iou_scores(seg.labels, gt)
        assert len(result.gt_ids) >= 2
        best_ious.extend(result.best_iou.tolist())
        curved.append(curved_as_planar(seg.labels, frame.curved_mask, depth_valid))
        crossings += crossing_merges(seg.labels, gt, frame.normal_gt)
        scores.append(segmentation_scores(seg.labels, gt))
        assert np.all(seg.params[:, 3] < 0)
    assert np.mean(best_ious) >= 0.90
    assert max(curved) <= 0.10
    assert crossings == 0
    assert np.mean([s["ri"] for s in scores]) >= 0.95
    assert np.mean([s["sc"] for s in scores]) >= 0.90
    assert np.mean([s["voi"] for s in scores]) <= 0.5
