"""The curvature test on analytic surfaces: the normals' gradient of a cylinder, a flat strip whose edge normals bend
(as windows reaching across its edges bend them), and the inner points the normal test takes."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.planes import PlaneConfig
from cnmprep.geometry.planes.curvature import (
    consistent_curved_patches,
    is_curved,
    label_interior,
    normal_gradient,
    quadric_fit,
)
from cnmprep.synth.sequence import smooth_unit_noise


def test_label_interior_by_hand():
    labels = np.array([[1, 1, 1, 2, 2],
                       [1, 1, 1, 2, 2],
                       [1, 1, 1, 2, 2],
                       [0, 0, 0, 0, 0]])
    expected = np.array([[1, 1, 0, 0, 1],
                         [1, 1, 0, 0, 1],
                         [0, 0, 0, 0, 0],
                         [0, 0, 0, 0, 0]], dtype=bool)  # beyond the image edge counts as the same label
    np.testing.assert_array_equal(label_interior(labels, 1), expected)
    assert label_interior(labels, 0).all()
    only_corner = np.zeros_like(expected)
    only_corner[0, 0] = True  # within 2 pixels of (0, 0): rows 0-2 and columns 0-2 (the edge replicated)
    np.testing.assert_array_equal(label_interior(labels, 2), only_corner)


def strip(half_width: float, length: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) in-plane coordinates u (across) and v (along) of a grid over a strip centred on 0."""
    u, v = np.meshgrid(np.arange(-half_width, half_width + 1e-9, step), np.arange(0, length + 1e-9, step))
    return u.ravel(), v.ravel()


def test_normal_gradient_of_a_cylinder_and_its_turn_over_the_whole_region():
    radius = 0.25
    u, v = strip(0.06, 0.3, 0.005)
    nu = np.sin(u / radius)  # a cylinder's normals turn by u / radius across it
    curvature, turn = normal_gradient(u, v, nu, np.zeros_like(u))
    assert abs(curvature - 1 / radius) < 0.05 * (1 / radius)
    inner = np.abs(u) < 0.03
    inner_curvature, inner_turn = normal_gradient(u[inner], v[inner], nu[inner], np.zeros(inner.sum()))
    _, extended_turn = normal_gradient(u[inner], v[inner], nu[inner], np.zeros(inner.sum()), (u, v))
    assert abs(inner_curvature - 1 / radius) < 0.05 * (1 / radius)
    assert inner_turn < 0.6 * turn  # the inner half spans half the turn...
    assert abs(extended_turn - turn) < 0.05 * turn  # ...which the whole region's extent restores


def test_a_flat_strip_with_bent_edge_normals_is_curved_only_when_its_edges_count():
    config = PlaneConfig()
    u, v = strip(0.03, 0.2, 0.005)  # a board 6 cm wide, 20 cm long, at 1.5 m
    sigma = 0.0012 * 1.5 ** 2
    noise = np.random.default_rng(0).normal(0.0, sigma, len(u))
    points = np.stack([u, v, 1.5 + noise], axis=1)
    weights = np.full(len(u), 1.0 / sigma ** 2)
    normal = np.array([0.0, 0.0, 1.0])
    edge = np.abs(u) > 0.025  # the outer sample on each side: its normals lean 30 deg outwards
    lean = np.where(edge, np.sign(u) * np.sin(np.radians(30.0)), 0.0)
    local = np.stack([lean, np.zeros_like(u), np.sqrt(1 - lean ** 2)], axis=1)
    assert is_curved(points, weights, normal, config, local)
    assert not is_curved(points, weights, normal, config, local, ~edge)
    # a strip of a cylinder of radius 5 cm, as wide: its inner normals turn too, so it stays curved
    cylinder = np.stack([np.sin(u / 0.05), np.zeros_like(u), np.cos(u / 0.05)], axis=1)
    bulge = 1.5 + noise - (np.sqrt(0.05 ** 2 - np.minimum(u ** 2, 0.05 ** 2)) - 0.05)
    assert is_curved(np.stack([u, v, bulge], axis=1), weights, normal, config, cylinder, ~edge)
    # too few inner points: all the normals count
    assert is_curved(points, weights, normal, config, local, np.zeros(len(u), dtype=bool))


SIGMA = 0.004  # metres: Kinect's noise at about 1.7 m


def _wall_with_a_tangent_band(rng: np.random.Generator, views: int = 8):
    """World points of a wall z = 0 (x, y in [0, 0.48] m, normal +z) seen in ``views`` frames, and of the band of a
    cylinder of radius 0.2 m lying beyond the wall's edge (x in [0.48, 0.64]) that touches the wall's plane along
    x = 0.56 from behind: within 12 mm of the plane (3 sigma), as a torus beside a box touches its face's plane."""
    points, frames, band = [], [], []
    for view in range(views):
        xy = rng.uniform([0.0, 0.0], [0.48, 0.48], (150, 2))
        points.append(np.c_[xy, rng.normal(0, SIGMA, len(xy))])
        frames.append(np.full(len(xy), view))
        band.append(np.zeros(len(xy), bool))
        x = rng.uniform(0.48, 0.64, 40)
        y = rng.uniform(0.0, 0.16, 40)
        depth = 0.2 - np.sqrt(0.2 ** 2 - (x - 0.56) ** 2)  # behind the plane, 0 at the tangent line
        points.append(np.c_[x, y, -depth + rng.normal(0, SIGMA, len(x))])
        frames.append(np.full(len(x), view))
        band.append(np.ones(len(x), bool))
    return np.concatenate(points), np.concatenate(frames), np.concatenate(band)


def test_quadric_fit_recovers_a_paraboloid_and_refuses_a_degenerate_sample():
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.2, 0.2, (400, 2))
    points = np.c_[uv, 1.5 * uv[:, 0] ** 2 - 0.5 * uv[:, 1] ** 2]
    fit = quadric_fit(points, np.full(400, 1e4), np.array([0.0, 0.0, 1.0]))
    assert fit is not None
    # plane_basis((0, 0, 1)) is x and y in some order and sign: a and c are 1.5 and -0.5, b is 0
    np.testing.assert_allclose(sorted(fit.quad[[0, 2]]), [-0.5, 1.5], atol=1e-9)
    assert abs(fit.quad[1]) < 1e-9
    assert fit.curvature == pytest.approx(3.0)
    line = np.c_[np.linspace(0, 1, 20), np.zeros(20), np.zeros(20)]
    assert quadric_fit(line, np.ones(20), np.array([0.0, 0.0, 1.0])) is None


def test_consistent_curved_patches_take_a_tangent_band_and_leave_the_wall():
    points, frames, band = _wall_with_a_tangent_band(np.random.default_rng(1))
    weights = np.full(len(points), 1 / SIGMA ** 2)
    e1, e2, n = np.eye(3)
    curved = consistent_curved_patches(points, weights, frames, n, e1, e2, 0.16, PlaneConfig(), 0.8)
    assert curved[band].mean() == 1.0 and not curved[~band].any()
    # one view only: no agreement to test
    one = frames == 0
    assert not consistent_curved_patches(points[one], weights[one], frames[one], n, e1, e2, 0.16, PlaneConfig(),
                                         0.8).any()


def test_consistent_curved_patches_leave_a_wall_whose_noise_is_correlated_in_each_view():
    """A sensor's noise bends the points of a view (smooth over several centimetres, as a real sensor's), and of the
    views that see the wall from about the same place alike (a pattern fixed to the sensor): here the earlier four
    views share one pattern and the later four another. Pooled, the quadric takes the bends for curvature; the
    earlier and the later views bend each their own way."""
    rng = np.random.default_rng(2)
    fields = [smooth_unit_noise(rng, (48, 48), 4.0) * 2.5 * SIGMA for _ in range(2)]  # one cell a centimetre
    points, frames = [], []
    for view in range(8):
        ij = rng.integers(0, 48, (200, 2))
        noise = fields[view // 4][ij[:, 0], ij[:, 1]] + rng.normal(0, SIGMA, len(ij))
        points.append(np.c_[ij / 100.0, noise])
        frames.append(np.full(len(ij), view))
    points, frames = np.concatenate(points), np.concatenate(frames)
    weights = np.full(len(points), 1 / SIGMA ** 2)
    e1, e2, n = np.eye(3)
    cells = [np.flatnonzero((np.floor(points[:, 0] / 0.16) == i) & (np.floor(points[:, 1] / 0.16) == j))
             for i in range(3) for j in range(3)]
    pooled = sum(is_curved(points[c], weights[c], n, PlaneConfig()) for c in cells)
    curved = consistent_curved_patches(points, weights, frames, n, e1, e2, 0.16, PlaneConfig(), 0.8)
    taken = sum(bool(curved[c].any()) for c in cells)
    assert pooled >= 4 and taken <= 1, (pooled, taken)
    assert not consistent_curved_patches(points, weights, frames, n, e1, e2, 0.16, PlaneConfig(), 1.0).any()


def test_consistent_curved_patches_check_their_inputs():
    e1, e2, n = np.eye(3)
    points = np.zeros((50, 3))
    with pytest.raises(InputError, match="weights"):
        consistent_curved_patches(points, np.ones(49), np.zeros(50), n, e1, e2, 0.16, PlaneConfig(), 0.8)
    with pytest.raises(InputError, match="agreement"):
        consistent_curved_patches(points, np.ones(50), np.zeros(50), n, e1, e2, 0.16, PlaneConfig(), 1.5)
    with pytest.raises(InputError, match="patch_m"):
        consistent_curved_patches(points, np.ones(50), np.zeros(50), n, e1, e2, 0.0, PlaneConfig(), 0.8)
