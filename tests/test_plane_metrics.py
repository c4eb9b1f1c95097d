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
