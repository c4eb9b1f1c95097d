"""Plane segmentation metrics against values computed by hand on tiny label arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.planes import (
    curved_as_planar,
    plane_iou_scores,
    rand_index,
    segmentation_covering,
    segmentation_scores,
    variation_of_information,
)

GT = np.array([[1, 1, 2, 2]])
PRED = np.array([[1, 1, 1, 2]])


def test_plane_iou_scores_by_hand():
    scores = plane_iou_scores(PRED, GT)
    # gt 1 = {0, 1}: with pred 1 = {0, 1, 2}: 2 / 3; gt 2 = {2, 3}: with pred 1: 1 / 4, with pred 2 = {3}: 1 / 2
    np.testing.assert_array_equal(scores.gt_ids, [1, 2])
    np.testing.assert_allclose(scores.best_iou, [2 / 3, 1 / 2])
    np.testing.assert_array_equal(scores.best_match, [1, 2])
    assert scores.mean_iou == pytest.approx((2 / 3 + 1 / 2) / 2)


def test_plane_iou_scores_ignores_non_planar_and_small_planes():
    gt = np.array([[0, 0, 5, 5, 5, 9]])
    pred = np.array([[3, 3, 3, 3, 0, 0]])
    scores = plane_iou_scores(pred, gt, min_area=2)
    np.testing.assert_array_equal(scores.gt_ids, [5])
    # gt 5 = {2, 3, 4}, pred 3 = {0, 1, 2, 3}: 2 / 5
    assert scores.mean_iou == pytest.approx(2 / 5)
    none = plane_iou_scores(np.zeros_like(gt), gt)
    np.testing.assert_array_equal(none.best_iou, [0.0, 0.0])
    np.testing.assert_array_equal(none.best_match, [0, 0])
    assert math.isnan(plane_iou_scores(pred, np.zeros_like(gt)).mean_iou)


def test_plane_iou_scores_mask_restricts_pixels():
    mask = np.array([[True, True, True, False]])
    scores = plane_iou_scores(PRED, GT, mask=mask)
    # inside the mask: gt 1 = {0, 1}, gt 2 = {2}, pred 1 = {0, 1, 2}: 2 / 3 and 1 / 3
    np.testing.assert_allclose(scores.best_iou, [2 / 3, 1 / 3])


def test_rand_index_by_hand():
    # 6 pairs; agreeing: (0,1) same-same, (0,3) and (1,3) different-different -> 3 / 6
    assert rand_index(PRED, GT) == pytest.approx(0.5)
    assert rand_index(GT, GT) == 1.0
    assert rand_index(np.array([[4]]), np.array([[1]])) == 1.0


def test_variation_of_information_by_hand():
    # joint (2, 1, 1) / 4: H = 1.5 ln 2, H(gt) = ln 2, H(pred) = 2 ln 2 - 0.75 ln 3 -> VOI = 0.75 ln 3
    assert variation_of_information(PRED, GT) == pytest.approx(0.75 * math.log(3))
    assert variation_of_information(GT, GT) == pytest.approx(0.0, abs=1e-12)
    # a relabelling is the same partition
    assert variation_of_information(GT * 10 + 3, GT) == pytest.approx(0.0, abs=1e-12)


def test_segmentation_covering_by_hand():
    # gt 1 (2 px) best IoU 2/3, gt 2 (2 px) best IoU 1/2 -> (2 * 2/3 + 2 * 1/2) / 4
    assert segmentation_covering(PRED, GT) == pytest.approx((4 / 3 + 1) / 4)
    # pred 1 (3 px) best IoU 2/3, pred 2 (1 px) best IoU 1/2 -> (3 * 2/3 + 1/2) / 4 = 0.625
    assert segmentation_covering(PRED, GT, symmetric=True) == pytest.approx(((4 / 3 + 1) / 4 + 0.625) / 2)
    assert segmentation_covering(GT, GT) == 1.0


def test_segmentation_scores_default_to_gt_plane_pixels():
    gt = np.array([[0, 0, 1, 1, 2, 2]])
    pred = np.array([[7, 8, 1, 1, 1, 2]])
    scores = segmentation_scores(pred, gt)
    # the first two pixels are outside the GT planes: same as the 4-pixel example above
    assert scores["ri"] == pytest.approx(0.5)
    assert scores["voi"] == pytest.approx(0.75 * math.log(3))
    assert scores["sc"] == pytest.approx((4 / 3 + 1) / 4)


def test_curved_as_planar_by_hand():
    curved = np.array([[False, True, True, False]])
    assert curved_as_planar(np.array([[0, 1, 0, 2]]), curved) == pytest.approx(0.5)
    assert curved_as_planar(np.array([[0, 1, 0, 2]]), curved, mask=np.array([[True, True, False, True]])) == 1.0
    assert curved_as_planar(np.array([[1, 1, 1, 1]]), np.zeros((1, 4), bool)) == 0.0


def test_metrics_reject_bad_input():
    with pytest.raises(InputError, match="gt"):
        plane_iou_scores(PRED, GT[:, :3])
    with pytest.raises(InputError, match="pred"):
        rand_index(PRED.astype(np.float32), GT)
    with pytest.raises(InputError, match="mask"):
        variation_of_information(PRED, GT, mask=np.ones((2, 4), bool))
    with pytest.raises(InputError, match="curved_mask"):
        curved_as_planar(PRED, np.ones((1, 4), np.uint8))
    with pytest.raises(InputError, match="min_area"):
        plane_iou_scores(PRED, GT, min_area=-1)


def test_plane_widths_of_strips_and_squares_at_640x480():
    from cnmprep.geometry.planes.metrics import plane_widths

    labels = np.zeros((480, 640), dtype=np.int32)
    labels[10:110, 10:22] = 3  # a 12 x 100 strip: 1200 px over a diagonal of hypot(100, 12)
    labels[200:300, 200:300] = 7  # a 100 px square: 10000 / (100 sqrt 2)
    widths = plane_widths(labels, np.array([3, 7, 5]))
    np.testing.assert_allclose(widths, [1200 / math.hypot(100, 12), 100 / math.sqrt(2), 0.0])
    # the same planes at half the resolution: widths are given at 640x480
    half = labels[::2, ::2]
    np.testing.assert_allclose(plane_widths(half, np.array([3, 7])), [300 / math.hypot(50, 6) * 2, 100 / math.sqrt(2)])
    # ids far apart (global ids of a scene) cost nothing more
    sparse = np.where(labels == 7, 10**9, labels).astype(np.int64)
    np.testing.assert_allclose(plane_widths(sparse, np.array([10**9, 3])), [100 / math.sqrt(2), widths[0]])
    with pytest.raises(InputError, match="non-negative"):
        plane_widths(labels - 1, np.array([3]))


def test_accumulator_reports_iou_by_width_class():
    from cnmprep.geometry.planes.metrics import PlaneMeasureAccumulator

    gt = np.zeros((480, 640), dtype=np.int32)
    gt[10:110, 10:22] = 1  # thin: width 11.9 px (1200 px: the cleaning keeps it)
    gt[200:300, 200:300] = 2  # wide: 70.7 px
    gt[350:450, 400:430] = 3  # medium: 3000 / hypot(100, 30) = 28.7 px
    pred = np.zeros_like(gt)
    pred[10:60, 10:22] = 5  # half the strip: IoU 0.5
    pred[200:300, 200:300] = 6  # IoU 1
    pred[350:450, 400:415] = 7  # half: IoU 0.5
    valid = np.ones(gt.shape, dtype=bool)
    acc = PlaneMeasureAccumulator()
    acc.add(pred, gt, valid, np.zeros(gt.shape, dtype=bool), np.dstack([np.zeros_like(gt), np.zeros_like(gt),
                                                                          -np.ones_like(gt)]).astype(np.float32))
    result = acc.result()
    assert result.iou_thin == pytest.approx(0.5)
    assert result.iou_medium == pytest.approx(0.5)
    assert result.iou_wide == pytest.approx(1.0)
    assert result.deficit_thin_share == pytest.approx(0.5)  # 0.5 of the deficit 0.5 + 0.5 + 0
    assert result.mean_iou == pytest.approx(2 / 3)
    empty = PlaneMeasureAccumulator().result()
    assert math.isnan(empty.iou_thin) and math.isnan(empty.deficit_thin_share)
