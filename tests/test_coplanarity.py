"""The test of whether two point sets lie on one plane (:func:`cnmprep.geometry.planes.fitting.coplanarity_f`), behind
the scan planes' consistent merge: two parts of one noisy face pass (their F about 1, as F(3, N) says), also when the
noise is stronger than the weights assume and when one part is a small strip whose own fit tilts by its noise; a
crease of 8 deg, a step of 1 cm and a slope fail by far; the inputs are checked."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.planes.fitting import coplanarity_f, median_normal_angle_deg
from cnmprep.geometry.planes.scan import ScanPlaneConfig

SIGMA = 0.002


def patch(rng: np.random.Generator, x: tuple[float, float], y: tuple[float, float], n: int, sigma: float = SIGMA,
          tilt_deg: float = 0.0, z: float = 0.0) -> np.ndarray:
    """(n, 3) points of the plane ``z = z + tan(tilt) (x - x[0])`` over ``x`` by ``y`` (metres), noise ``sigma``."""
    px, py = rng.uniform(*x, n), rng.uniform(*y, n)
    pz = z + np.tan(np.radians(tilt_deg)) * (px - x[0]) + rng.normal(0, sigma, n)
    return np.c_[px, py, pz]


def f_of(a: np.ndarray, b: np.ndarray, sigma: float = SIGMA) -> float:
    return coplanarity_f(a, np.full(len(a), sigma ** -2), b, np.full(len(b), sigma ** -2))


def test_two_parts_of_one_face_pass_as_f_3_n_says():
    values = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        values.append(f_of(patch(rng, (0, 0.2), (0, 0.2), 300), patch(rng, (0.2, 0.4), (0, 0.2), 300)))
    values = np.array(values)
    assert 0.6 < np.median(values) < 1.4  # F(3, 594): median 0.79, mean 1
    assert np.mean(values > 3.8) <= 0.05  # its 99th percentile


def test_stronger_noise_than_the_weights_and_a_small_strip_still_pass():
    rng = np.random.default_rng(7)
    # noise 1.8x the weights' (a real sensor against the model): the test is free of the noise's scale
    strong = [f_of(patch(rng, (0, 0.2), (0, 0.2), 300, 1.8 * SIGMA), patch(rng, (0.2, 0.4), (0, 0.2), 300, 1.8 * SIGMA))
              for _ in range(10)]
    assert max(strong) < 4.0
    # a strip 3 cm wide beside a face: its own fit tilts by degrees, yet it lies on the face within its noise
    tilts, values = [], []
    for _ in range(10):
        face, strip = patch(rng, (0, 0.3), (0, 0.3), 600), patch(rng, (0.3, 0.33), (0, 0.3), 40)
        n = np.linalg.svd(strip - strip.mean(axis=0))[2][2]
        tilts.append(np.degrees(np.arccos(abs(n[2]))))
        values.append(f_of(face, strip))
    assert max(tilts) > 2.0
    assert np.median(values) < 2.0 and max(values) < 6.0


def test_a_crease_a_step_and_a_slope_fail_by_far():
    rng = np.random.default_rng(3)
    face = patch(rng, (0, 0.2), (0, 0.2), 300)
    assert f_of(face, patch(rng, (0.2, 0.4), (0, 0.2), 300, tilt_deg=8.0)) > 100  # a crease of 8 deg
    assert f_of(face, patch(rng, (0.2, 0.4), (0, 0.2), 300, z=0.01)) > 100  # a step of 1 cm
    assert f_of(face, patch(rng, (0.2, 0.26), (0, 0.2), 60, tilt_deg=15.0)) > 20  # a small sloped strip
    exact_a, exact_b = patch(rng, (0, 0.2), (0, 0.2), 50, 0.0), patch(rng, (0.2, 0.4), (0, 0.2), 50, 0.0, z=0.01)
    assert f_of(exact_a, exact_b) == np.inf
    assert f_of(exact_a, patch(rng, (0.2, 0.4), (0, 0.2), 50, 0.0)) < 1e-3


def test_inputs_are_checked():
    rng = np.random.default_rng(0)
    a, b = patch(rng, (0, 0.2), (0, 0.2), 20), patch(rng, (0.2, 0.4), (0, 0.2), 20)
    w = np.ones(20)
    with pytest.raises(InputError, match="at least 3 points"):
        coplanarity_f(a[:2], w[:2], b, w)
    with pytest.raises(InputError, match="weights_b"):
        coplanarity_f(a, w, b, -w)
    with pytest.raises(InputError, match="weights_a"):
        coplanarity_f(a, np.r_[w[:-1], np.nan], b, w)
    with pytest.raises(InputError, match="points_a"):
        coplanarity_f(a[:, :2], w, b, w)
    with pytest.raises(InputError, match="merge_consistent"):
        ScanPlaneConfig(merge_consistent_f=0.0)
    with pytest.raises(InputError, match="merge_consistent"):
        ScanPlaneConfig(merge_consistent_deg=-1.0)


def test_median_normal_angle_ignores_undefined_rows_and_the_sign():
    s10, c10 = np.sin(np.radians(10.0)), np.cos(np.radians(10.0))
    s20, c20 = np.sin(np.radians(20.0)), np.cos(np.radians(20.0))
    normals = np.array([[0.0, 0.0, -1.0], [s10, 0.0, c10], [0.0, -s20, -c20], [0.0, 0.0, 0.0]])
    assert median_normal_angle_deg(normals, np.array([0.0, 0.0, 1.0])) == pytest.approx(10.0)
    assert median_normal_angle_deg(np.zeros((3, 3)), np.array([0.0, 0.0, 1.0])) is None
