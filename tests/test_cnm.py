"""The Combined Normal Map and its statistics, on hand-made frames with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.cnm import cnm_statistics, combine_normals, plane_mean_normals


def frame():
    """A 2x3 frame: plane 1 = (0,0),(0,1) with normals tilted +-36.87 deg about y; plane 2 = (0,2) whose
    only pixel has no valid normal; (1,0) non-planar valid; (1,1) invalid; (1,2) plane 1 without depth."""
    normals = np.zeros((2, 3, 3), dtype=np.float32)
    normals[0, 0] = (0.6, 0.0, -0.8)
    normals[0, 1] = (-0.6, 0.0, -0.8)
    normals[1, 0] = (0.0, 0.6, -0.8)
    valid = np.array([[True, True, False], [True, False, False]])
    labels = np.array([[1, 1, 2], [0, 0, 1]], dtype=np.int32)
    return normals, valid, labels


def test_mean_mode_gives_renormalised_plane_mean():
    normals, valid, labels = frame()
    cnm = combine_normals(normals, valid, labels)
    assert cnm.dtype == np.float32 and cnm.shape == (2, 3, 3)
    np.testing.assert_allclose(cnm[0, 0], [0, 0, -1], atol=1e-7)  # mean (0, 0, -0.8) renormalised
    np.testing.assert_allclose(cnm[0, 1], [0, 0, -1], atol=1e-7)
    np.testing.assert_allclose(cnm[1, 2], [0, 0, -1], atol=1e-7)  # labelled hole: the plane defines it
    np.testing.assert_array_equal(cnm[1, 0], np.float32([0, 0.6, -0.8]))        # non-planar keeps its local normal
    np.testing.assert_array_equal(cnm[1, 1], [0, 0, 0])             # invalid, not planar
    np.testing.assert_array_equal(cnm[0, 2], [0, 0, 0])             # plane without any normal, no params


def test_mean_mode_falls_back_to_params_for_a_plane_without_normals():
    normals, valid, labels = frame()
    params = np.array([[0.0, 0.0, -1.0, -2.0], [0.0, -0.6, -0.8, -1.5]])
    cnm = combine_normals(normals, valid, labels, params)
    np.testing.assert_allclose(cnm[0, 2], [0, -0.6, -0.8], atol=1e-7)


def test_fit_mode_orients_plane_normal_to_face_the_camera():
    normals, valid, labels = frame()
    # Plane 1 given with d > 0 (facing away): flipped to (0, -0.6, -0.8); plane 2 unnormalised.
    params = np.array([[0.0, 0.6, 0.8, 2.0], [0.0, 0.0, -2.0, -3.0]])
    cnm = combine_normals(normals, valid, labels, params, mode="fit")
    np.testing.assert_allclose(cnm[0, 0], [0, -0.6, -0.8], atol=1e-7)
    np.testing.assert_allclose(cnm[1, 2], [0, -0.6, -0.8], atol=1e-7)
    np.testing.assert_allclose(cnm[0, 2], [0, 0, -1], atol=1e-7)
    np.testing.assert_array_equal(cnm[1, 0], np.float32([0, 0.6, -0.8]))


def test_plane_mean_normals():
    normals, valid, labels = frame()
    means, defined = plane_mean_normals(normals, valid, labels)
    np.testing.assert_allclose(means, [[0, 0, -1], [0, 0, 0]], atol=1e-12)
    np.testing.assert_array_equal(defined, [True, False])


def test_no_planes_keeps_local_normals():
    normals, valid, _ = frame()
    cnm = combine_normals(normals, valid, np.zeros((2, 3), dtype=np.int32))
    np.testing.assert_array_equal(cnm, np.where(valid[..., None], normals, 0))


def test_statistics_hand_computed():
    normals, valid, labels = frame()
    depth = np.array([[2.0, 2.0, 2.0], [2.0, 0.0, 2.1]])
    K = np.array([[100.0, 0, 1.0], [0, 100.0, 0.5], [0, 0, 1]])
    params = np.array([[0.0, 0.0, -1.0, -2.0], [0.0, 0.0, -1.0, -1.9]])
    cnm = combine_normals(normals, valid, labels, params)
    stats = cnm_statistics(normals, valid, labels, cnm, depth=depth, K=K, params=params)
    assert stats["planar_coverage"] == pytest.approx(2 / 3)
    assert stats["num_planes"] == 2
    # plane 1: distances 0, 0, 0.1 (pixel (1,2) at z = 2.1) -> 0.1/3; plane 2: 0.1 -> mean 0.0667.
    assert stats["plane_residual_m"] == pytest.approx((0.1 / 3 + 0.1) / 2)
    assert stats["cnm_local_angle_deg"] == pytest.approx(math.degrees(math.acos(0.8)), abs=1e-4)


def test_statistics_without_planes_or_valid_pixels():
    h, w = 4, 5
    zeros = np.zeros((h, w, 3), dtype=np.float32)
    stats = cnm_statistics(zeros, np.zeros((h, w), bool), np.zeros((h, w), np.int32), zeros)
    assert stats["planar_coverage"] == 0.0 and stats["num_planes"] == 0
    assert math.isnan(stats["plane_residual_m"]) and math.isnan(stats["cnm_local_angle_deg"])


@pytest.mark.parametrize("args, kwargs, message", [
    ((np.zeros((2, 3, 2), np.float32), np.ones((2, 3), bool), np.zeros((2, 3), np.int32)), {},
     "normals: expected shape (H, W, 3), got (2, 3, 2)"),
    ((np.zeros((2, 3, 3), np.float32), np.ones((3, 2), bool), np.zeros((2, 3), np.int32)), {},
     "valid: expected shape (2, 3), got (3, 2)"),
    ((np.zeros((2, 3, 3), np.float32), np.ones((2, 3), bool), -np.ones((2, 3), np.int32)), {},
     "labels: expected plane ids >= 0, got minimum -1"),
    ((np.zeros((2, 3, 3), np.float32), np.ones((2, 3), bool), np.ones((2, 3), np.int32)), {"mode": "median"},
     "mode: expected one of ('mean', 'fit'), got 'median'"),
    ((np.zeros((2, 3, 3), np.float32), np.ones((2, 3), bool), np.ones((2, 3), np.int32)), {"mode": "fit"},
     "params: mode 'fit' needs the plane parameters"),
    ((np.zeros((2, 3, 3), np.float32), np.ones((2, 3), bool), 2 * np.ones((2, 3), np.int32)),
     {"params": np.zeros((1, 4))}, "params: expected shape (P, 4) with P >= 2 (the largest label), got (1, 4)"),
    ((np.zeros((2, 3, 3), np.float32), np.ones((2, 3), bool), np.ones((2, 3), np.int32)),
     {"params": np.full((1, 4), np.nan)}, "params: expected finite plane parameters"),
])
def test_bad_inputs(args, kwargs, message):
    with pytest.raises(InputError) as info:
        combine_normals(*args, **kwargs)
    assert message in str(info.value)
