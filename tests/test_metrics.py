"""Depth and normal metrics against hand-computed values on small arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cnmnet.metrics import DEPTH_KEYS, NORMAL_KEYS, angular_errors, depth_metrics, mean_over_frames, normal_metrics
from cnmprep.errors import InputError


def test_depth_metrics_hand_computed():
    # valid ground truth 1, 2, 4, 1.5 (0 is invalid, 9 is outside (0.3, 8)); the prediction is 2 everywhere
    gt = np.array([[1.0, 2.0, 4.0], [0.0, 1.5, 9.0]], dtype=np.float32)
    pred = np.full((2, 3), 2.0, dtype=np.float32)
    m = depth_metrics(pred, gt)
    assert set(m) == set(DEPTH_KEYS)
    assert m["abs_rel"] == pytest.approx((1 + 0 + 0.5 + 0.5 / 1.5) / 4)
    assert m["sq_rel"] == pytest.approx((1 + 0 + 1 + 0.25 / 1.5) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt((1 + 0 + 4 + 0.25) / 4))
    assert m["l1"] == pytest.approx(3.5 / 4)
    d = np.array([-math.log(2), 0.0, math.log(2), math.log(0.75)])
    assert m["rmse_log"] == pytest.approx(math.sqrt(np.mean(d ** 2)))
    assert m["scale_inv"] == pytest.approx(math.sqrt(np.mean(d ** 2) - np.mean(d) ** 2))
    assert m["delta1"] == pytest.approx(0.25)  # only the exact pixel
    assert m["delta2"] == pytest.approx(0.5)   # |ln 0.75| = 0.288 < ln 1.5625
    assert m["delta3"] == pytest.approx(0.5)   # ln 2 = 0.693 > ln 1.953


def test_depth_metrics_clips_prediction_and_accepts_torch():
    gt = torch.tensor([[5.0, 1.0]])
    pred = torch.tensor([[100.0, 0.01]])  # clipped to 8 and 0.3
    m = depth_metrics(pred, gt)
    assert m["abs_rel"] == pytest.approx((3 / 5 + 0.7 / 1) / 2)
    assert m["l1"] == pytest.approx((3 + 0.7) / 2)
    inf_pred = np.array([[np.inf, 1.0]])
    assert depth_metrics(inf_pred, gt.numpy())["l1"] == pytest.approx(1.5)


def test_depth_metrics_range_is_strict_and_custom():
    gt = np.array([[0.3, 8.0, 2.0]])
    pred = np.array([[1.0, 1.0, 1.0]])
    assert depth_metrics(pred, gt)["l1"] == pytest.approx(1.0)  # 0.3 and 8 are excluded
    assert depth_metrics(pred, gt, min_depth=0.1, max_depth=10.0)["l1"] == pytest.approx((0.7 + 7 + 1) / 3)


def test_depth_metrics_no_valid_pixel_is_nan():
    m = depth_metrics(np.ones((2, 2)), np.zeros((2, 2)))
    assert all(math.isnan(v) for v in m.values())


def test_depth_metrics_rejects_bad_input():
    with pytest.raises(InputError, match="differs"):
        depth_metrics(np.ones((2, 2)), np.ones((3, 2)))
    with pytest.raises(InputError, match=r"\(H, W\)"):
        depth_metrics(np.ones((2, 2, 1)), np.ones((2, 2, 1)))
    with pytest.raises(InputError, match="NaN"):
        depth_metrics(np.full((1, 1), np.nan), np.ones((1, 1)))
    with pytest.raises(InputError, match="min_depth"):
        depth_metrics(np.ones((1, 1)), np.ones((1, 1)), min_depth=2.0, max_depth=1.0)
    with pytest.raises(InputError, match="numpy array"):
        depth_metrics([[1.0]], np.ones((1, 1)))


def _tilted(deg: float) -> list[float]:
    r = math.radians(deg)
    return [math.sin(r), 0.0, -math.cos(r)]


def test_normal_metrics_hand_computed():
    angles = [0.0, 10.0, 20.0, 40.0, 90.0]
    gt = np.array([[_tilted(a) for a in angles] + [_tilted(5.0), [0.0, 0.0, 0.0]]])  # (1, 7, 3)
    pred = np.tile(np.array([0.0, 0.0, -2.0]), (1, 7, 1))  # length does not matter
    mask = np.array([[True] * 5 + [False, True]])  # 6th masked out, 7th has an undefined gt normal
    m = normal_metrics(pred, gt, mask)
    assert set(m) == set(NORMAL_KEYS)
    assert m["mean"] == pytest.approx(32.0)
    assert m["median"] == pytest.approx(20.0)
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 100 + 400 + 1600 + 8100) / 5))
    assert m["pct_11_25"] == pytest.approx(40.0)
    assert m["pct_22_5"] == pytest.approx(60.0)
    assert m["pct_30"] == pytest.approx(60.0)
    np.testing.assert_allclose(angular_errors(pred, gt, mask), angles, atol=1e-9)


def test_normal_metrics_opposite_and_empty():
    n = np.array([[[0.0, 0.0, -1.0]]])
    assert normal_metrics(n, -n)["mean"] == pytest.approx(180.0)
    assert all(math.isnan(v) for v in normal_metrics(n, n, np.zeros((1, 1), dtype=bool)).values())
    with pytest.raises(InputError, match="bool"):
        normal_metrics(n, n, np.ones((1, 1)))
    with pytest.raises(InputError, match="matching"):
        normal_metrics(n, np.zeros((1, 2, 3)))


def test_mean_over_frames_skips_empty_frames():
    frames = [{"abs_rel": 0.2}, {"abs_rel": float("nan")}, {"abs_rel": 0.4}]
    out = mean_over_frames(frames, ("abs_rel",))
    assert out["abs_rel"] == pytest.approx(0.3)
    assert out["frames"] == 2
