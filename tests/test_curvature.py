"""The curvature test on analytic surfaces: the normals' gradient of a cylinder, a flat strip whose edge normals bend
(as windows reaching across its edges bend them), and the inner points the normal test takes."""

from __future__ import annotations

import numpy as np

from cnmprep.geometry.planes import PlaneConfig
from cnmprep.geometry.planes.curvature import is_curved, label_interior, normal_gradient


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
