"""Plane segmentation on analytic scenes: exact separation and parameters, curved surfaces, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.geometry.planes import (
    PlaneConfig,
    PlaneSegmentation,
    clean_labels,
    curved_as_planar,
    plane_iou_scores,
    segment_planes,
)

W, H = 160, 120
K = intrinsics_matrix(146.25, 146.25, 79.5, 59.5)  # the 7-Scenes camera at 160x120
METHODS = ("ransac", "grow")


def rays(k: np.ndarray = K, w: int = W, h: int = H) -> np.ndarray:
    """(H, W, 3) ray directions with z = 1."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)


def render(planes: list[tuple[np.ndarray, float]], spheres: list[tuple[np.ndarray, float]] = (),
           cylinders: list[tuple[float, float, float]] = ()
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast planes ``n . X = d`` (n facing the camera), spheres (centre, radius) and vertical
    cylinders (axis along y through x = cx, z = cz; (cx, cz, radius)).

    Returns depth (H, W) float32, normals (H, W, 3) float32 facing the camera, valid (H, W) bool and the
    id of the surface hit (1..len(planes) for planes, then the spheres, then the cylinders; 0 = nothing).
    """
    r = rays()
    best = np.full((H, W), np.inf)
    normal = np.zeros((H, W, 3))
    surface = np.zeros((H, W), dtype=np.int32)
    for i, (n, d) in enumerate(planes, start=1):
        denom = r @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(denom < -1e-9, d / denom, np.inf)
        hit = (t > 0) & (t < best)
        best[hit] = t[hit]
        normal[hit] = n
        surface[hit] = i
    for j, (centre, radius) in enumerate(spheres, start=len(planes) + 1):
        # |t r - c|^2 = radius^2 with r = (x, y, 1): a t^2 - 2 b t + (c.c - radius^2) = 0
        a = (r * r).sum(-1)
        b = r @ centre
        disc = b * b - a * (centre @ centre - radius ** 2)
        t = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        hit = (t > 0) & (t < best)
        best[hit] = t[hit]
        points = t[hit][:, None] * r[hit]
        normal[hit] = (points - centre) / radius
        surface[hit] = j
    for k, (cx, cz, radius) in enumerate(cylinders, start=len(planes) + len(spheres) + 1):
        # (t x - cx)^2 + (t - cz)^2 = radius^2
        x = r[..., 0]
        a = x * x + 1
        b = x * cx + cz
        disc = b * b - a * (cx * cx + cz * cz - radius ** 2)
        t = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        hit = (t > 0) & (t < best)
        best[hit] = t[hit]
        radial = np.stack([t[hit] * x[hit] - cx, np.zeros(hit.sum()), t[hit] - cz], axis=1) / radius
        normal[hit] = radial
        surface[hit] = k
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32)  # z = t because r_z = 1
    valid = depth > 0
    return depth, normal.astype(np.float32), valid, surface


FLOOR = (np.array([0.0, -1.0, 0.0]), -1.0)   # y = 1 m below the camera
BACK = (np.array([0.0, 0.0, -1.0]), -3.0)    # z = 3 m ahead
LEFT = (np.array([1.0, 0.0, 0.0]), -1.0)     # x = -1 m to the left


def best_iou(seg: PlaneSegmentation, surface: np.ndarray, sid: int) -> float:
    scores = plane_iou_scores(seg.labels, np.where(surface == sid, 1, 0))
    return scores.mean_iou


@pytest.mark.parametrize("method", METHODS)
def test_two_perpendicular_planes_are_separated_with_exact_parameters(method):
    depth, normals, valid, surface = render([FLOOR, BACK])
    seg = segment_planes(depth, K, normals, valid, method=method)
    assert seg.num_planes == 2
    assert seg.labels.dtype == np.int32 and seg.labels.shape == (H, W)
    assert seg.params.shape == (2, 4) and seg.params.dtype == np.float64
    expected = {1: np.array([*FLOOR[0], FLOOR[1]]), 2: np.array([*BACK[0], BACK[1]])}
    for sid, row in expected.items():
        match = plane_iou_scores(seg.labels, (surface == sid).astype(np.int32)).best_match[0]
        np.testing.assert_allclose(seg.params[match - 1], row, atol=1e-4)
        assert best_iou(seg, surface, sid) > 0.995
    np.testing.assert_allclose(seg.residuals, 0.0, atol=1e-4)
    # the wall is the larger plane here, so it is plane 1 (numbered by decreasing area)
    areas = [int((seg.labels == i).sum()) for i in (1, 2)]
    assert areas[0] >= areas[1]
    assert seg.stats["num_planes"] == 2
    assert seg.stats["planar_coverage"] > 0.99


@pytest.mark.parametrize("method", METHODS)
def test_box_corner_gives_three_planes(method):
    depth, normals, valid, surface = render([FLOOR, BACK, LEFT])
    seg = segment_planes(depth, K, normals, valid, method=method)
    assert seg.num_planes == 3
    for sid, (n, d) in enumerate([FLOOR, BACK, LEFT], start=1):
        scores = plane_iou_scores(seg.labels, (surface == sid).astype(np.int32))
        assert scores.mean_iou > 0.99
        np.testing.assert_allclose(seg.params[scores.best_match[0] - 1], [*n, d], atol=1e-4)
    # unit normals facing the camera: d < 0
    np.testing.assert_allclose(np.linalg.norm(seg.params[:, :3], axis=1), 1.0, atol=1e-9)
    assert np.all(seg.params[:, 3] < 0)


@pytest.mark.parametrize("method", METHODS)
def test_sphere_is_not_planar(method):
    depth, normals, valid, surface = render([BACK], spheres=[(np.array([0.0, 0.0, 1.6]), 0.45)])
    seg = segment_planes(depth, K, normals, valid, method=method)
    sphere = surface == 2
    assert sphere.sum() > 3000
    assert curved_as_planar(seg.labels, sphere) < 0.05
    assert seg.num_planes == 1
    np.testing.assert_allclose(seg.params[0], [*BACK[0], BACK[1]], atol=1e-4)


@pytest.mark.parametrize("method", METHODS)
def test_cylinder_is_not_planar(method):
    depth, normals, valid, surface = render([BACK], cylinders=[(0.2, 1.8, 0.25)])
    cylinder = surface == 2
    assert cylinder.sum() > 3000
    seg = segment_planes(depth, K, normals, valid, method=method)
    assert curved_as_planar(seg.labels, cylinder) < 0.05
    assert seg.num_planes >= 1
    np.testing.assert_allclose(seg.params[0], [*BACK[0], BACK[1]], atol=1e-4)


@pytest.mark.parametrize("method", METHODS)
def test_sphere_alone_gives_no_plane(method):
    depth, normals, valid, _ = render([], spheres=[(np.array([0.0, 0.0, 1.2]), 0.6)])
    seg = segment_planes(depth, K, normals, valid, method=method)
    assert seg.num_planes == 0
    assert not seg.labels.any()


@pytest.mark.parametrize("method", METHODS)
def test_noisy_planes_with_kinect_noise(method):
    depth, normals, valid, surface = render([FLOOR, BACK, LEFT])
    rng = np.random.default_rng(1)
    noisy = depth + rng.normal(size=depth.shape).astype(np.float32) * 1.425e-3 * depth ** 2
    angle_noise = rng.normal(scale=0.05, size=normals.shape).astype(np.float32)
    noisy_normals = normals + angle_noise
    noisy_normals /= np.linalg.norm(noisy_normals, axis=-1, keepdims=True)
    seg = segment_planes(noisy.astype(np.float32), K, noisy_normals, valid, method=method)
    assert seg.num_planes == 3
    for sid, (n, d) in enumerate([FLOOR, BACK, LEFT], start=1):
        scores = plane_iou_scores(seg.labels, (surface == sid).astype(np.int32))
        assert scores.mean_iou > 0.93
        row = seg.params[scores.best_match[0] - 1]
        assert np.degrees(np.arccos(min(1.0, row[:3] @ n))) < 1.0
        assert abs(row[3] - d) < 0.02
    # residuals are of the order of the noise (sigma at 3 m is 1.3 cm)
    assert np.all(seg.residuals < 0.015) and np.all(seg.residuals > 0)


def test_disjoint_coplanar_patches_are_separate_planes():
    depth, normals, valid, _ = render([BACK])
    gap = slice(70, 90)
    depth[:, gap] = 0
    valid[:, gap] = False
    normals[:, gap] = 0
    for method in METHODS:
        seg = segment_planes(depth, K, normals, valid, method=method)
        assert seg.num_planes == 2, method
        np.testing.assert_allclose(seg.params[0], seg.params[1], atol=1e-4)
        assert not seg.labels[:, gap].any()
        assert set(np.unique(seg.labels[:, :70])) == {1} or set(np.unique(seg.labels[:, :70])) == {2}


def test_holes_inside_a_plane_are_filled():
    depth, normals, valid, _ = render([BACK])
    hole = (slice(50, 60), slice(70, 85))
    depth[hole] = 0
    valid[hole] = False
    seg = segment_planes(depth, K, normals, valid)
    assert seg.num_planes == 1
    assert (seg.labels[hole] == 1).all()
    off = segment_planes(depth, K, normals, valid, config=PlaneConfig(fill_holes_px=0))
    assert not off.labels[hole].any()


def test_small_planes_are_cleaned_with_the_resolution_scaled_minimum():
    # a 5 x 5 px patch in front of the wall: 25 px < 500 * (160 * 120) / (640 * 480) = 31.25 px
    depth, normals, valid, _ = render([BACK])
    depth[20:25, 20:25] = 1.0
    seg = segment_planes(depth, K, normals, valid)
    assert seg.num_planes == 1
    assert not seg.labels[20:25, 20:25].any()


@pytest.mark.parametrize("method", METHODS)
def test_all_invalid_depth_gives_no_planes(method):
    depth = np.zeros((H, W), np.float32)
    seg = segment_planes(depth, K, np.zeros((H, W, 3), np.float32), np.zeros((H, W), bool), method=method)
    assert seg.num_planes == 0
    assert seg.params.shape == (0, 4) and seg.residuals.shape == (0,)
    assert not seg.labels.any() and seg.labels.dtype == np.int32
    assert seg.stats["num_planes"] == 0 and seg.stats["planar_coverage"] == 0.0


def test_non_finite_depth_and_normals_are_invalid_pixels():
    depth, normals, valid, surface = render([FLOOR, BACK])
    depth[10:20, 10:20] = np.nan
    depth[30:40, 100:110] = np.inf
    normals[50:60, 50:60] = np.nan
    seg = segment_planes(depth, K, normals, valid)
    assert seg.num_planes == 2
    assert np.all(np.isfinite(seg.params)) and np.all(np.isfinite(seg.residuals))
    for sid in (1, 2):
        assert best_iou(seg, surface, sid) > 0.98


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("shape", [(2, 2), (5, 7)])
def test_tiny_images_give_valid_outputs(method, shape):
    h, w = shape
    k = intrinsics_matrix(w, w, (w - 1) / 2, (h - 1) / 2)
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = -1
    seg = segment_planes(np.full(shape, 2.0, np.float32), k, normals, np.ones(shape, bool), method=method)
    assert seg.labels.shape == shape and seg.labels.dtype == np.int32
    assert seg.params.shape == (seg.num_planes, 4) and seg.residuals.shape == (seg.num_planes,)
    assert seg.labels.max() == seg.num_planes


def test_same_seed_gives_identical_output():
    depth, normals, valid, _ = render([FLOOR, BACK, LEFT])
    rng = np.random.default_rng(5)
    depth = (depth + rng.normal(size=depth.shape) * 1.425e-3 * depth ** 2).astype(np.float32)
    a = segment_planes(depth, K, normals, valid, seed=3)
    b = segment_planes(depth, K, normals, valid, seed=3)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.residuals, b.residuals)


def test_wall_and_floor_never_merge_even_with_a_loose_distance_test():
    depth, normals, valid, surface = render([FLOOR, BACK])
    config = PlaneConfig(merge_rms_sigmas=1e6, inlier_sigmas=50.0, inlier_floor_m=0.2)
    for method in METHODS:
        seg = segment_planes(depth, K, normals, valid, method=method, config=config)
        for label in range(1, seg.num_planes + 1):
            mask = seg.labels == label
            covered = [(mask & (surface == sid)).sum() / (surface == sid).sum() for sid in (1, 2)]
            assert min(covered) < 0.2, (method, covered)


def test_bad_inputs_raise_input_error():
    depth, normals, valid, _ = render([BACK])
    with pytest.raises(InputError, match="depth"):
        segment_planes(depth[None], K, normals, valid)
    with pytest.raises(InputError, match="K"):
        segment_planes(depth, K[:2], normals, valid)
    with pytest.raises(InputError, match="K"):
        segment_planes(depth, np.full((3, 3), np.nan), normals, valid)
    with pytest.raises(InputError, match="normals"):
        segment_planes(depth, K, normals[:, :-1], valid)
    with pytest.raises(InputError, match="valid"):
        segment_planes(depth, K, normals, valid.astype(np.uint8))
    with pytest.raises(InputError, match="method"):
        segment_planes(depth, K, normals, valid, method="hough")
    with pytest.raises(InputError, match="config"):
        segment_planes(depth, K, normals, valid, config={"max_planes": 3})
    with pytest.raises(InputError, match="seed"):
        segment_planes(depth, K, normals, valid, seed=1.5)
    with pytest.raises(InputError, match="2x2"):
        segment_planes(np.zeros((1, 5), np.float32), K, np.zeros((1, 5, 3), np.float32), np.zeros((1, 5), bool))


def test_config_rejects_out_of_range_values():
    with pytest.raises(InputError, match="merge_angle_deg"):
        PlaneConfig(merge_angle_deg=60.0)
    with pytest.raises(InputError, match="max_planes"):
        PlaneConfig(max_planes=0)
    with pytest.raises(InputError, match="noise_coeff"):
        PlaneConfig(noise_coeff=-1.0)
    for margin in (-1, 1.5, True):
        with pytest.raises(InputError, match="curvature_normal_margin"):
            PlaneConfig(curvature_normal_margin=margin)
    assert PlaneConfig().to_dict()["noise_coeff"] == 1.425e-3


def test_clean_labels_applies_plane_rcnn_rules():
    labels = np.zeros((H, W), np.int32)
    labels[0:40, 0:40] = 7        # 1600 px: kept
    labels[50:55, 50:55] = 3      # 25 px < 31.25: dropped
    labels[100, 0:150] = 9        # 150 px, 1 px wide: area / diagonal = 1 < 10 / 4: dropped
    labels[60:100, 100:140] = 4   # 1600 px but only 25 % valid: dropped
    depth_valid = np.ones((H, W), bool)
    depth_valid[60:90, 100:140] = False
    cleaned = clean_labels(labels, depth_valid)
    assert set(np.unique(cleaned)) == {0, 7}
    assert (cleaned[0:40, 0:40] == 7).all()


def test_clean_labels_judges_each_plane_on_its_extent_and_returns_its_labels():
    labels = np.zeros((H, W), np.int32)
    labels[10:12, 0:100] = 5           # 200 px over a 100 px diagonal: 2 < 2.5, dropped on its labels
    labels[40, 0:100] = 6              # 1 px wide; its extent reaches over plane 7's pixels
    labels[41:60, 0:100] = 7
    extent = labels.copy()
    extent[9:13, 0:100] = 5            # 4 px wide: 400 / 100.1 >= 2.5, kept
    extent[39:60, 0:100] = 6           # only row 39 is unlabelled: 2 px wide, still dropped
    extent[80:120, 0:60] = 8           # an id absent from the labels: ignored
    depth_valid = np.ones((H, W), bool)
    assert set(np.unique(clean_labels(labels, depth_valid))) == {0, 7}
    cleaned = clean_labels(labels, depth_valid, extent=extent)
    assert set(np.unique(cleaned)) == {0, 5, 7}
    np.testing.assert_array_equal(cleaned == 5, labels == 5)  # the labels, not the extent
    np.testing.assert_array_equal(clean_labels(labels, depth_valid, extent=labels), clean_labels(labels, depth_valid))
    full = np.full((H, W), 3, np.int32)  # no unlabelled pixel: the extent changes nothing
    np.testing.assert_array_equal(clean_labels(full, depth_valid, extent=extent), full)
    with pytest.raises(InputError, match="extent"):
        clean_labels(labels, depth_valid, extent=extent[:-1])
    # a box cut from the image is cleaned with the whole image's thresholds: plane 5's 200 px pass 31.25 but not
    # the 500 px of a 640x480 image
    box = (slice(0, 40), slice(0, 120))
    np.testing.assert_array_equal(clean_labels(labels[box], depth_valid[box], extent=extent[box], image_pixels=H * W),
                                  cleaned[box])
    assert not (clean_labels(labels[box], depth_valid[box], extent=extent[box], image_pixels=640 * 480) == 5).any()
    for bad in (H * W - 1, 1.5 * H * W, True):
        with pytest.raises(InputError, match="image_pixels"):
            clean_labels(labels, depth_valid, image_pixels=bad)


def test_smallest_eigenpair_matches_eigh_and_handles_degenerate_matrices():
    from cnmprep.geometry.planes.fitting import smallest_eigenpair

    rng = np.random.default_rng(0)
    for _ in range(500):
        rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        spectrum = np.array([rng.uniform(1e-9, 1e-4), rng.uniform(1e-3, 3), rng.uniform(1e-3, 3)])
        matrix = (rotation * spectrum) @ rotation.T
        vector, value = smallest_eigenpair(matrix)
        assert abs(np.linalg.norm(vector) - 1) < 1e-12
        assert abs(abs(vector @ rotation[:, 0]) - 1) < 1e-9
        assert abs(value - spectrum[0]) < 1e-12 * spectrum.max() + 1e-15
    # literal cases: a plane z = const (covariance without z spread), points on a line, all equal
    vector, value = smallest_eigenpair(np.diag([2.0, 1.0, 0.0]))
    np.testing.assert_allclose(np.abs(vector), [0, 0, 1], atol=1e-12)
    assert abs(value) < 1e-12
    for degenerate in (np.diag([1.0, 0.0, 0.0]), np.zeros((3, 3)), np.eye(3)):
        vector, value = smallest_eigenpair(degenerate)
        assert abs(np.linalg.norm(vector) - 1) < 1e-12
        assert abs(value - np.linalg.eigvalsh(degenerate)[0]) < 1e-8
        assert np.linalg.norm(degenerate @ vector - value * vector) < 1e-8


def test_preemptive_scoring_finds_the_hypothesis_of_the_dominant_plane():
    from cnmprep.geometry.planes.ransac import preemptive_best

    rng = np.random.default_rng(0)
    # 70 % of the sample on z = 2 (normal facing the camera), the rest on x = 1
    count = 1500
    on_floor = rng.random(count) < 0.7
    points = np.where(on_floor[:, None], np.stack([rng.uniform(-1, 1, count), rng.uniform(-1, 1, count),
                                                   np.full(count, 2.0)], 1),
                      np.stack([np.ones(count), rng.uniform(-1, 1, count), rng.uniform(1, 3, count)], 1))
    normals = np.where(on_floor[:, None], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0])
    hyp_n = np.array([[-1.0, 0, 0]] * 40 + [[0, 0, -1.0]] + [[0, -1.0, 0]] * 40, dtype=np.float32)
    hyp_d = np.array([-1.0] * 40 + [-2.0] + [0.5] * 40, dtype=np.float32)
    best, support = preemptive_best(hyp_n, hyp_d, points.astype(np.float32), normals.astype(np.float32),
                                    np.full(count, 0.01, np.float32), np.float32(np.cos(np.radians(20))))
    assert best == 40
    assert support == int(on_floor.sum())


def test_cell_moments_match_float64_statistics():
    from cnmprep.geometry.planes.frame import prepare_frame
    from cnmprep.geometry.planes.grow import cell_moments

    depth, normals, valid, _ = render([FLOOR, BACK, LEFT])
    rng = np.random.default_rng(3)
    depth = (depth + rng.normal(size=depth.shape) * 1.425e-3 * depth ** 2).astype(np.float32)
    depth[20:37, 40:53] = 0
    frame = prepare_frame(depth, K, normals, valid, PlaneConfig())
    # odd cells use every pixel, even cells of 6+ pixels every 2nd pixel (counts scaled back to pixels)
    for size, stride in ((9, 1), (10, 2)):
        count, mean, cov, _ = cell_moments(frame, size)
        assert count.shape == (H // size, W // size)
        for i, j in ((0, 0), (5, 7), (2, 4), (3, 4)):
            cell = (slice(size * i, size * i + size, stride), slice(size * j, size * j + size, stride))
            ok = frame.depth_valid[cell]
            pts = frame.xyz[(slice(None), *cell)].reshape(3, -1)[:, ok.ravel()].astype(np.float64)
            assert count[i, j] == ok.sum() * stride ** 2
            if ok.sum() < 2:
                continue
            np.testing.assert_allclose(mean[i, j], pts.mean(axis=1), atol=1e-6)
            np.testing.assert_allclose(cov[i, j], np.cov(pts, bias=True), atol=1e-9, rtol=1e-4)


def test_max_planes_is_limited_to_the_uint8_label_range():
    assert PlaneConfig(max_planes=254).max_planes == 254
    with pytest.raises(InputError, match="max_planes"):
        PlaneConfig(max_planes=255)


def _eroded(surface: np.ndarray, ids: list[int], px: int) -> np.ndarray:
    """The labels of ``surface``'s ``ids`` (1..), each region eroded by ``px`` pixels (as a normal gate leaves)."""
    import cv2

    out = np.zeros_like(surface)
    for i in ids:
        out[cv2.erode((surface == i).astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0] = i
    return out


def test_boundary_growth_takes_back_the_band_of_a_box_corner_exactly():
    from cnmprep.geometry.planes.labelling import grow_into_boundaries

    depth, _, valid, surface = render([FLOOR, BACK, LEFT])
    params = np.array([[*FLOOR[0], FLOOR[1]], [*BACK[0], BACK[1]], [*LEFT[0], LEFT[1]]])
    # the floor's band 3 pixels wide, the walls' 1: along the creases the walls' regions come nearer
    labels = np.maximum(_eroded(surface, [1], 3), _eroded(surface, [2, 3], 1))
    assert (labels != surface).sum() > 700  # the band is there to take back
    grown = grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 3)
    # exact depth: every pixel of the band is nearest to its own plane, even along the creases; only the tip of the
    # floor's wedge that the image's corner cuts (its region eroded away there) goes to its neighbour
    inner = valid.copy()
    inner[-12:, :40] = False
    np.testing.assert_array_equal(grown[inner], surface[inner])
    assert (grown[valid] != surface[valid]).sum() <= 10
    assert grown.dtype == labels.dtype
    np.testing.assert_array_equal(labels, np.maximum(_eroded(surface, [1], 3), _eroded(surface, [2, 3], 1)))
    only = np.zeros((H, W), bool)  # only the left half may be taken: the same outcome there, nothing elsewhere
    only[:, : W // 2] = True
    partial = grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 3, only=only)
    np.testing.assert_array_equal(partial[only], grown[only])
    np.testing.assert_array_equal(partial[~only], labels[~only])
    with pytest.raises(InputError, match="only"):
        grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 3, only=only[:, :-1])


def test_boundary_growth_stops_at_depth_edges_holes_and_its_reach():
    from cnmprep.geometry.planes.labelling import grow_into_boundaries

    depth, _, valid, surface = render([BACK], spheres=[(np.array([0.0, 0.0, 2.0]), 0.3)])
    depth[:, 100:104] = 0  # a strip without depth through the wall
    params = np.array([[*BACK[0], BACK[1]]])
    labels = _eroded(surface, [1], 4)
    labels[depth == 0] = 0
    one = grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 1)
    many = grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 10)
    assert not np.any(many[surface == 2])  # the sphere, 0.7-1 m in front of the wall, never takes it
    assert not np.any(many[depth == 0])  # nor the strip without depth
    np.testing.assert_array_equal(many[(surface == 1) & (depth > 0)], 1)  # the wall's band is taken back
    import cv2

    reach = cv2.dilate((labels > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.all(reach[one > 0]) and (one > 0).sum() > (labels > 0).sum()  # a reach of 1: one pixel further
    np.testing.assert_array_equal(grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 0), labels)


def test_boundary_growth_checks_its_inputs():
    from cnmprep.geometry.planes.labelling import grow_into_boundaries

    depth, _, _, surface = render([BACK])
    params = np.array([[*BACK[0], BACK[1]]])
    thresh = PlaneConfig()
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="reach_px"):
            grow_into_boundaries(surface, depth, K, params, thresh, bad)
    with pytest.raises(InputError, match="labels: expected ids 0..1"):
        grow_into_boundaries(surface * 2, depth, K, params, thresh, 1)
    with pytest.raises(InputError, match="depth"):
        grow_into_boundaries(surface, depth[:-1], K, params, thresh, 1)
    with pytest.raises(InputError, match="max_angle_deg"):
        grow_into_boundaries(surface, depth, K, params, thresh, 1, max_angle_deg=0)


def test_boundary_growth_with_a_front_bound_stops_at_a_ball_sunk_into_a_wall():
    from cnmprep.geometry.planes.labelling import grow_into_boundaries

    wall, radius = (np.array([0.0, 0.0, -1.0]), -1.5), 0.2  # a wall 1.5 m ahead facing the camera
    ball = (np.array([0.0, 0.0, 1.5 + 0.85 * radius]), radius)  # sunk into it: a 3 cm cap, 32 deg at its rim
    depth, normals, _, surface = render([wall], spheres=[ball])
    params = np.array([[*wall[0], wall[1]]])
    labels = (surface == 1).astype(np.int32)
    free = grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 4, normals, 45.0)
    bounded = grow_into_boundaries(labels, depth, K, params, PlaneConfig(), 4, normals, 45.0, front_sigmas=1.0)
    taken_free, taken_bounded = (free[surface == 2] > 0).sum(), (bounded[surface == 2] > 0).sum()
    # without the bound the growth climbs the cap while it is within the wall's inlier distance (15 mm); with it,
    # only where the cap is within 1 sigma (3.2 mm) of the wall: its rim
    assert taken_free >= 20 and taken_bounded <= taken_free / 4
    np.testing.assert_array_equal(bounded[surface == 1], 1)


def test_speck_fill_takes_back_a_walls_specks_by_distance_alone():
    from cnmprep.geometry.planes.filling import fill_enclosed_inliers

    wall = (np.array([0.0, 0.0, -1.0]), -1.5)
    depth, _, _, surface = render([wall])
    rng = np.random.default_rng(0)
    depth = depth + rng.normal(0.0, 1.425e-3 * 1.5 ** 2, depth.shape).astype(np.float32)  # the model's noise
    params = np.array([[*wall[0], wall[1]]])
    labels = surface.copy()
    labels[30:33, 40:43] = 0  # specks a normal gate leaves: 9, 4 and 1 pixels
    labels[60:62, 100:102] = 0
    labels[90, 20] = 0
    labels[20:60, 120:150] = 0  # a hole larger than ``small``
    labels[0:3, 70:73] = 0  # a speck on the image border: not enclosed
    filled = fill_enclosed_inliers(labels, depth, K, params, PlaneConfig(), small=16)
    speck = np.zeros_like(labels, dtype=bool)
    speck[30:33, 40:43] = speck[60:62, 100:102] = speck[90, 20] = True
    np.testing.assert_array_equal(filled[speck], 1)
    assert not filled[20:60, 120:150].any() and not filled[0:3, 70:73].any()
    np.testing.assert_array_equal(filled[~speck], labels[~speck])
    depth[30:33, 40:43] = 0  # pixels without depth are never filled
    assert not fill_enclosed_inliers(labels, depth, K, params, PlaneConfig(), small=16)[30:33, 40:43].any()
    np.testing.assert_array_equal(fill_enclosed_inliers(labels, depth, K, params, PlaneConfig(), small=0), labels)


def test_speck_fill_leaves_a_ball_sunk_into_a_wall_and_a_region_two_planes_touch():
    from cnmprep.geometry.planes.filling import fill_enclosed_inliers

    wall, radius = (np.array([0.0, 0.0, -1.0]), -1.5), 0.2
    ball = (np.array([0.0, 0.0, 1.5 + 0.85 * radius]), radius)  # a 3 cm cap: under half of it within 15 mm
    depth, _, _, surface = render([wall], spheres=[ball])
    params = np.array([[*wall[0], wall[1]]])
    labels = (surface == 1).astype(np.int32)
    cap = surface == 2
    assert 200 < cap.sum() < 1000
    filled = fill_enclosed_inliers(labels, depth, K, params, PlaneConfig(), small=2000)
    assert not filled[cap].any()  # the cap's rim is within the wall's noise, its top is not: the region stays
    floor = (np.array([0.0, -1.0, 0.0]), -0.5)
    depth, _, _, surface = render([wall, floor])
    labels = surface.copy()
    labels[(np.abs(np.arange(H)[:, None] - np.argmax(surface == 2, axis=0)[None, :]) <= 1)] = 0  # the crease
    labels[:, :2], labels[:, -2:] = surface[:, :2], surface[:, -2:]  # off the image border: wall above, floor below
    assert (labels == 0).sum() == 3 * (W - 4)
    params = np.array([[*wall[0], wall[1]], [*floor[0], floor[1]]])
    filled = fill_enclosed_inliers(labels, depth, K, params, PlaneConfig(), small=10_000)
    np.testing.assert_array_equal(filled, labels)  # two planes touch it: not enclosed by one


def test_hole_fill_casts_the_rays_of_holes_onto_the_plane_their_nearest_measured_pixel_shows():
    from cnmprep.geometry.planes.filling import fill_holes_along_rays

    wall, floor = (np.array([0.0, 0.0, -1.0]), -3.0), (np.array([0.0, -1.0, 0.0]), -1.0)  # z = 3, y = 1 (below)
    depth, _, _, surface = render([wall, floor])
    params = np.array([[*wall[0], wall[1]], [*floor[0], floor[1]]])
    labels = surface.astype(np.int32)
    labels[:, 100:] = np.where(surface[:, 100:] == 1, 0, labels[:, 100:])  # the wall's right part: not a plane here
    hole = np.zeros_like(labels, dtype=bool)
    hole[20:30, 40:50] = True  # inside the wall: nearest measured pixels 1-5 px away
    hole[10:16, 96:106] = True  # straddling the wall's labelled edge: each pixel takes its nearest pixel's side
    hole[112:120, 75:85] = True  # on the floor (rows 109 on), on the image border
    depth[hole] = 0.0
    labels[hole] = 0
    seen = []

    def everywhere(points, ids):
        seen.append((points.copy(), ids.copy()))
        return np.ones(len(ids), dtype=bool)

    filled = fill_holes_along_rays(labels, depth, K, params, everywhere, reach_px=8)
    np.testing.assert_array_equal(filled[20:30, 40:50], 1)
    np.testing.assert_array_equal(filled[10:16, 96:100], 1)  # nearer the labelled wall (column 99 and left)
    np.testing.assert_array_equal(filled[10:16, 101:106], 0)  # nearer the unlabelled part
    np.testing.assert_array_equal(filled[112:120, 75:85], 2)
    np.testing.assert_array_equal(filled[~hole], labels[~hole])  # pixels with depth never change
    points, ids = np.concatenate([p for p, _ in seen]), np.concatenate([i for _, i in seen])
    np.testing.assert_allclose(points[ids == 1, 2], 3.0)  # the rays' points lie on their planes, camera frame
    np.testing.assert_allclose(points[ids == 2, 1], 1.0)
    # the plane must cover the point: here only the floor's part left of x = 0 (columns up to 79)
    left = fill_holes_along_rays(labels, depth, K, params, lambda p, i: (i == 2) & (p[:, 0] < 0), reach_px=8)
    assert not left[20:30, 40:50].any() and not left[10:16, 96:106].any()
    np.testing.assert_array_equal(left[112:120, 75:80], 2)
    np.testing.assert_array_equal(left[112:120, 80:85], 0)
    # reach: the inner pixels of the 10 x 10 hole are 5 px from the nearest measured one
    short = fill_holes_along_rays(labels, depth, K, params, everywhere, reach_px=3)
    assert short[20, 40] == 1 and short[25, 45] == 0
    np.testing.assert_array_equal(fill_holes_along_rays(labels, depth, K, params, everywhere, reach_px=0), labels)
    behind = np.array([[0.0, 0.0, 1.0, -3.0], [*floor[0], floor[1]]])  # z = -3: behind the camera
    assert not fill_holes_along_rays(labels, depth, K, behind, everywhere, reach_px=8)[20:30, 40:50].any()
    for bad in (-1.0, float("nan")):
        with pytest.raises(InputError, match="reach_px"):
            fill_holes_along_rays(labels, depth, K, params, everywhere, reach_px=bad)


def test_hole_fill_does_not_depend_on_how_opencv_numbers_the_nearest_pixels(monkeypatch):
    import cv2

    from cnmprep.geometry.planes import filling

    wall, floor = (np.array([0.0, 0.0, -1.0]), -3.0), (np.array([0.0, -1.0, 0.0]), -1.0)
    depth, _, _, surface = render([wall, floor])
    params = np.array([[*wall[0], wall[1]], [*floor[0], floor[1]]])
    rng = np.random.default_rng(1)
    hole = cv2.resize(rng.random((6, 8)), (W, H)) < 0.2
    depth[hole] = 0.0
    labels = np.where(hole, 0, surface).astype(np.int32)
    everywhere = lambda p, i: np.ones(len(i), dtype=bool)  # noqa: E731
    expected = filling.fill_holes_along_rays(labels, depth, K, params, everywhere, reach_px=6)
    assert (expected[hole] > 0).mean() > 0.5
    original = cv2.distanceTransformWithLabels

    def reversed_numbers(*args, **kwargs):
        distance, nearest = original(*args, **kwargs)
        return distance, (nearest.max() + 1 - nearest).astype(nearest.dtype)

    monkeypatch.setattr(filling.cv2, "distanceTransformWithLabels", reversed_numbers)
    np.testing.assert_array_equal(filling.fill_holes_along_rays(labels, depth, K, params, everywhere, 6), expected)


def test_drop_specks_removes_each_planes_small_pieces_and_keeps_the_rest():
    import cv2

    from cnmprep.geometry.planes.labelling import drop_specks

    labels = np.zeros((12, 16), dtype=np.int32)
    labels[:, :8] = 1
    labels[:, 8:] = 2
    labels[2:4, 10:12] = 1  # a 4 px piece of plane 1 inside plane 2: touching 2 does not join it to anything
    labels[6, 3] = 2  # a 1 px piece of plane 2 inside plane 1
    labels[8:10, 12:14] = 3  # two pieces of plane 3 meeting only at a corner: 4-connected, two pieces
    labels[10:12, 14:16] = 3
    labels[11, 13] = 3
    out = drop_specks(labels, 5)
    expected = labels.copy()
    expected[2:4, 10:12] = 0
    expected[6, 3] = 0
    expected[8:10, 12:14] = 0  # 4 px
    np.testing.assert_array_equal(out, expected)  # the other piece of 3: 4 + 1 px joined by an edge, 5 px
    assert out.dtype == labels.dtype
    np.testing.assert_array_equal(drop_specks(labels, 1), labels)
    # against each label's own 4-connected components, on random labels
    rng = np.random.default_rng(2)
    noisy = rng.integers(0, 4, (40, 50)).astype(np.uint16)
    noisy[5:30, 5:40] = 1
    noisy[rng.random(noisy.shape) < 0.05] = 2
    expected = np.zeros_like(noisy)
    for label in range(1, 4):
        count, comp, stats, _ = cv2.connectedComponentsWithStats((noisy == label).astype(np.uint8), connectivity=4)
        big = stats[:, cv2.CC_STAT_AREA] >= 6
        big[0] = False
        expected[big[comp]] = label
    np.testing.assert_array_equal(drop_specks(noisy, 6), expected)
    for bad in (-1, 2.5, True):
        with pytest.raises(InputError, match="min_pixels"):
            drop_specks(labels, bad)
    with pytest.raises(InputError, match="labels"):
        drop_specks(labels.astype(np.float32), 5)


def test_speck_fill_checks_its_inputs():
    from cnmprep.geometry.planes.filling import fill_enclosed_inliers

    depth, _, _, surface = render([BACK])
    params = np.array([[*BACK[0], BACK[1]]])
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="small"):
            fill_enclosed_inliers(surface, depth, K, params, PlaneConfig(), bad)
    with pytest.raises(InputError, match="labels: expected ids 0..1"):
        fill_enclosed_inliers(surface * 2, depth, K, params, PlaneConfig(), 4)
    with pytest.raises(InputError, match="depth"):
        fill_enclosed_inliers(surface, depth[:-1], K, params, PlaneConfig(), 4)


def test_strided_segmentation_keeps_the_planes_and_returns_full_size_labels():
    depth, normals, valid, surface = render([FLOOR, BACK, LEFT])
    full = segment_planes(depth, K, normals, valid)
    seg = segment_planes(depth, K, normals, valid, stride=2)
    assert seg.labels.shape == (H, W) and seg.labels.dtype == np.int32
    # each subsampled pixel's label over its 2 x 2 block
    blocks = seg.labels.reshape(H // 2, 2, W // 2, 2)
    assert np.all(blocks == blocks[:, :1, :, :1])
    assert seg.num_planes == full.num_planes == 3
    for sid, (n, d) in enumerate([FLOOR, BACK, LEFT], start=1):
        scores = plane_iou_scores(seg.labels, (surface == sid).astype(np.int32))
        assert scores.mean_iou > 0.9  # the floor's 1485 px: 0.90, the blocks along its edges
        # the intrinsics of the subsampled image are K with its first two rows halved (pixel (r, c) there is
        # (2r, 2c) here): with any other principal point the left wall would not come out at x = -1 m
        np.testing.assert_allclose(seg.params[scores.best_match[0] - 1], [*n, d], atol=1e-4)
    # the same planes as at full resolution, the labels differing only in the pixel beside a boundary
    same_id = {int(np.argmin(np.abs(full.params - row).sum(axis=1))) + 1: i + 1 for i, row in enumerate(seg.params)}
    mapped = np.vectorize(lambda v: same_id.get(int(v), 0))(full.labels)
    edges = cv2.dilate(cv2.Canny(full.labels.astype(np.uint8) * 60, 1, 1), np.ones((3, 3), np.uint8)) > 0
    assert np.count_nonzero(mapped != seg.labels) > 0
    assert not np.any((mapped != seg.labels) & ~edges)
    half_k = K.copy()
    half_k[:2] /= 2
    sub = segment_planes(np.ascontiguousarray(depth[::2, ::2]), half_k, np.ascontiguousarray(normals[::2, ::2]),
                         np.ascontiguousarray(valid[::2, ::2]))
    np.testing.assert_array_equal(seg.labels[::2, ::2], sub.labels)
    np.testing.assert_allclose(seg.params, sub.params)


def test_a_stride_that_does_not_divide_the_image_is_cropped_back_to_its_size():
    depth, normals, valid, _ = render([FLOOR, BACK])
    seg = segment_planes(depth[:, :157], K, np.ascontiguousarray(normals[:, :157]), valid[:, :157], stride=3)
    assert seg.labels.shape == (H, 157)
    assert seg.num_planes == 2


@pytest.mark.parametrize("stride", [0, -1, True, 2.0, 61])
def test_strided_segmentation_rejects_a_bad_stride(stride):
    depth, normals, valid, _ = render([BACK])
    with pytest.raises(InputError, match="stride"):
        segment_planes(depth, K, normals, valid, stride=stride)
