"""The split of a scan plane holding two parallel surfaces a step apart
(:mod:`cnmprep.geometry.planes.scan_split`): taken for two box tops side by side 8 mm apart, refused for noise about
one plane, for two layers over one another, for surfaces too far apart and for a crease; and in the scan planes,
two box tops that every frame labels as one plane become two scan planes with their exact equations. A staircase
(tops 6 cm apart) that two frames fitted one tilted plane through is dropped, and the search finds its two tops; without
the drop, the split makes the same two tops, each joined with what the search found beside it. Two strips side by side
a step apart (an L) that one plane through both turns are cut across the plane; without a step, they are not."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes
from cnmprep.geometry.planes.scan_split import split_parallel_step
from cnmprep.synth.sequence import look_at

STEP_M = 0.008


def tops(rng: np.random.Generator, sigma: float, step: float = STEP_M, n: int = 300) -> np.ndarray:
    """Two 20 x 20 cm horizontal tops side by side (x in [0, 0.2] at z = 0, x in [0.2, 0.4] at z = ``step``)."""
    a = np.c_[rng.uniform(0, 0.2, n), rng.uniform(0, 0.2, n), rng.normal(0, sigma, n)]
    b = np.c_[rng.uniform(0.2, 0.4, n), rng.uniform(0, 0.2, n), step + rng.normal(0, sigma, n)]
    return np.r_[a, b]


def test_two_tops_a_step_apart_are_split_with_their_own_planes():
    rng = np.random.default_rng(0)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        points = tops(rng, 0.001)
        split = split_parallel_step(points, np.full(len(points), 1e6), None)
        assert split is not None
        truth = np.r_[np.zeros(300, bool), np.ones(300, bool)]
        assert np.mean(split.side == truth) >= 0.98 or np.mean(split.side != truth) >= 0.98
        for normal, offset in ((split.normal_a, split.offset_a), (split.normal_b, split.offset_b)):
            assert np.degrees(np.arccos(abs(normal[2]))) < 0.6
            assert min(abs(abs(offset) - 0.0), abs(abs(offset) - STEP_M)) < 1e-3
        assert abs(abs(split.offset_a - split.offset_b) - STEP_M) < 1e-3


def test_noise_layers_far_surfaces_and_creases_are_not_split():
    rng = np.random.default_rng(1)
    flat = np.c_[rng.uniform(0, 0.4, 600), rng.uniform(0, 0.2, 600), rng.normal(0, 0.001, 600)]
    weights = np.full(600, 1.0 / 0.001 ** 2)  # inverse noise variances (the flatness test's noise allowance)
    assert split_parallel_step(flat, weights, None) is None
    # two layers over one another (bimodal noise): two planes fit, but they are not side by side
    layers = flat.copy()
    layers[::2, 2] += STEP_M
    assert split_parallel_step(layers, weights, None) is None
    # a 12 cm step is two surfaces that the association should not have joined
    assert split_parallel_step(tops(rng, 0.001, step=0.12), weights, None) is None
    # a crease of 20 deg: two planes, not parallel
    crease = tops(rng, 0.0005, step=0.0)
    right = crease[:, 0] > 0.2
    crease[right, 2] = (crease[right, 0] - 0.2) * np.tan(np.radians(20.0))
    assert split_parallel_step(crease, np.full(600, 1.0 / 0.0005 ** 2), None) is None
    # too few points for two parts
    assert split_parallel_step(tops(rng, 0.001, n=20), np.ones(40), None) is None


def test_a_far_step_is_split_though_its_small_patches_tilt_by_their_noise():
    """A flat box 5.5 cm high beside the floor 2.5 m away (8 mm of noise): each part's 8 cm patches tilt about 3.5 deg
    from their noise alone, over the flatness test's 2.5 deg; allowing each patch 3 standard deviations of its noise
    tilt, the two parts are found level."""
    rng = np.random.default_rng(4)
    points = tops(rng, 0.008, step=0.055)
    weights = np.full(len(points), 1.0 / 0.008 ** 2)
    assert split_parallel_step(points, weights, None, noise_sigmas=0.0) is None
    split = split_parallel_step(points, weights, None)
    assert split is not None
    truth = np.r_[np.zeros(300, bool), np.ones(300, bool)]
    assert max(np.mean(split.side == truth), np.mean(split.side != truth)) >= 0.98
    for normal in (split.normal_a, split.normal_b):
        assert np.degrees(np.arccos(abs(normal[2]))) < 2.0
    with pytest.raises(InputError, match="noise_sigmas"):
        split_parallel_step(points, weights, None, noise_sigmas=-1.0)


def test_split_inputs_are_checked():
    points = tops(np.random.default_rng(2), 0.001)
    with pytest.raises(InputError, match="points"):
        split_parallel_step(points[:, :2], np.ones(600), None)
    with pytest.raises(InputError, match="weights"):
        split_parallel_step(points, np.ones(5), None)
    with pytest.raises(InputError, match="local_normals"):
        split_parallel_step(points, np.ones(600), np.ones((600, 2)))
    with pytest.raises(InputError, match="min_points"):
        split_parallel_step(points, np.ones(600), None, min_points=2)
    with pytest.raises(InputError, match="gain"):
        split_parallel_step(points, np.ones(600), None, gain=1.5)
    for field, value in (("split_gain", 0.0), ("split_max_shared", 2.0), ("split_min_points", 1),
                         ("split_max_gap_m", 0.0), ("split_max_area_m2", -1.0), ("split_noise_sigmas", -1.0)):
        with pytest.raises(InputError, match=field):
            ScanPlaneConfig(**{field: value})


W, H = 160, 120
K = intrinsics_matrix(146.25, 146.25, 80.0, 60.0)
TOP_Z = 0.8


def render_tops(pose: np.ndarray, rng: np.random.Generator, step: float = STEP_M
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World z up: a top x in [-0.3, 0], y in [-0.3, 0.3] at z = 0.8 m and one x in [0, 0.3] at 0.8 m + ``step``;
    the floor elsewhere (not labelled). Returns depth (Kinect-like noise), the frame's labels (both tops one plane, 1),
    camera-frame normals and the GT top index (0 / 1, -1 off the tops)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rays = rays_c @ pose[:3, :3].T
    o = pose[:3, 3]
    t = -o[2] / rays[..., 2]
    which = np.full((H, W), -1)
    for index, (x0, x1, z) in enumerate(((-0.3, 0.0, TOP_Z), (0.0, 0.3, TOP_Z + step))):
        tt = (z - o[2]) / rays[..., 2]
        p = o + rays * tt[..., None]
        hit = (tt > 0) & (tt < t) & (p[..., 0] >= x0) & (p[..., 0] < x1) & (np.abs(p[..., 1]) <= 0.3)
        t = np.where(hit, tt, t)
        which[hit] = index
    depth = t * rays_c[..., 2]
    depth = depth + rng.standard_normal(depth.shape) * depth_sigma(depth)
    n_cam = np.broadcast_to(np.array([0.0, 0.0, 1.0]) @ pose[:3, :3], (H, W, 3)).copy()
    n_cam *= -np.sign(np.sum(n_cam * rays_c, axis=-1))[..., None]
    return depth.astype(np.float32), (which >= 0).astype(np.int32), n_cam.astype(np.float32), which


def test_scan_planes_split_two_tops_that_every_frame_joins():
    rng = np.random.default_rng(0)
    # 0.6-0.8 m away (noise 0.5-0.9 mm): a step of 8 mm is clear of the noise; far more and it is not
    # (docs/scan_planes.md)
    poses = [look_at(np.array([-0.2 + 0.4 * i / 9, -0.35, 1.35]), np.array([0.0, 0.0, TOP_Z])) for i in range(10)]
    frames = [(pose, *render_tops(pose, rng)) for pose in poses]
    results = {}
    for split in (True, False):
        planes = ScanPlanes(ScanPlaneConfig(search=False, split_steps=split))
        for i, (pose, depth, labels, normals, _) in enumerate(frames):
            n_world = np.array([0.0, 0.0, 1.0])
            n_cam = pose[:3, :3].T @ n_world
            d_cam = float(n_cam @ (pose[:3, :3].T @ (np.array([0.0, 0.0, TOP_Z]) - pose[:3, 3])))
            row = np.r_[n_cam, d_cam] * (1 if d_cam < 0 else -1)
            planes.observe(i, labels, row[None], depth, K, pose, normals)
        table, _ = planes.finish()
        results[split] = planes, table
    planes, table = results[True]
    assert len(table) == 2
    heights = sorted(-row[3] / row[2] for row in table.planes)
    np.testing.assert_allclose(heights, [TOP_Z, TOP_Z + STEP_M], atol=1.5e-3)
    for row in table.planes:
        assert np.degrees(np.arccos(abs(row[2]))) < 0.3
    for pose, depth, _, normals, which in frames:
        out = planes.label_frame(depth, normals, K, pose)
        for index in (0, 1):
            ids, counts = np.unique(out[(which == index) & (depth > 0)], return_counts=True)
            assert ids[np.argmax(counts)] > 0 and counts.max() >= 0.9 * counts.sum()
        assert np.unique(out[which == 0]).tolist() != np.unique(out[which == 1]).tolist()
    # without the split the two tops are one plane, tilted by the step
    _, joined = results[False]
    assert len(joined) == 1
    assert np.degrees(np.arccos(abs(joined.planes[0, 2]))) > 0.5


def test_a_staircase_two_frames_fitted_one_plane_through_is_dropped_and_its_tops_found():
    rng = np.random.default_rng(1)
    step = 0.06
    poses = [look_at(np.array([-0.2 + 0.4 * i / 9, -0.35, 1.35]), np.array([0.0, 0.0, TOP_Z])) for i in range(10)]
    frames = []
    for i, pose in enumerate(poses):
        depth, labels, normals, which = render_tops(pose, rng, step)
        if i >= 2:  # only frames 0 and 1 took the two tops for one plane; the others left them unlabelled
            labels[:] = 0
        frames.append((pose, depth, labels, normals, which))
    tables = {}
    for name, config in (("drop", ScanPlaneConfig()),  # the drop comes first (the split follows the search)
                         ("neither", ScanPlaneConfig(split_max_gap_m=0.02, max_normal_bias_deg=0.0)),
                         ("split", ScanPlaneConfig(max_normal_bias_deg=0.0))):
        planes = ScanPlanes(config)
        for i, (pose, depth, labels, normals, _) in enumerate(frames):
            planes.observe(i, labels, np.array([[0.0, 0.0, 1.0, -1.0]]), depth, K, pose, normals)
        tables[name], _ = planes.finish()
    tilt = [np.degrees(np.arccos(abs(row[2]))) for row in tables["neither"].planes]
    assert len(tilt) >= 1 and max(tilt) > 8.0  # without the test: the plane through the staircase, tilted
    for name in ("drop", "split"):  # dropped and the search finds the tops, or split into them (each part joined
        # with the plane the search found beside it on the points the tilted plane left: one plane per top)
        rows = [row for row in tables[name].planes if abs(row[3]) > 0.1]  # the floor (z = 0), unlabelled, is found too
        assert len(rows) == 2
        for row in rows:
            assert np.degrees(np.arccos(abs(row[2]))) < 1.0  # the two tops, level
        np.testing.assert_allclose(sorted(-row[3] / row[2] for row in rows), [TOP_Z, TOP_Z + step], atol=3e-3)
    with pytest.raises(InputError, match="max_normal_bias_deg"):
        ScanPlaneConfig(max_normal_bias_deg=-1.0)


def ell(rng: np.random.Generator, step: float, sigma: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """A shelf's front seen from about 3 m, as one plane's sample: a board's front edge (a 2 cm x 35 cm strip at y = 0)
    and, a ``step`` behind it, a side panel's front (4.5 cm x 31 cm, upright), noise ``sigma`` along their normal y.
    Returns the points and which are the panel's."""
    a = np.c_[rng.uniform(1.94, 2.29, 60), np.zeros(60), rng.uniform(0.42, 0.44, 60)]
    b = np.c_[rng.uniform(2.29, 2.335, 250), np.full(250, -step), rng.uniform(0.09, 0.40, 250)]
    points = np.r_[a, b]
    points[:, 1] += rng.normal(0, sigma, len(points))
    return points, np.r_[np.zeros(60, bool), np.ones(250, bool)]


def test_an_l_of_two_strips_a_step_apart_is_cut_across_the_plane():
    """Seen as one plane, the two strips 2 cm apart give one fit turned by the step (about 5 deg at validation seed
    27); the heights along that fit do not separate them, a cut along the plane under two parallel planes does."""
    for seed in range(10):
        points, panel = ell(np.random.default_rng(seed), 0.02)
        weights = np.full(len(points), 1.0 / 0.005 ** 2)
        assert split_parallel_step(points, weights, None) is None  # the cut of heights only
        split = split_parallel_step(points, weights, None, step_f=25.0)
        assert split is not None and split.parallel
        assert max(np.mean(split.side == panel), np.mean(split.side != panel)) >= 0.98
        assert 0.015 < abs(split.offset_b - split.offset_a) < 0.025
        assert np.array_equal(split.normal_a, split.normal_b)
        assert np.degrees(np.arccos(abs(split.normal_a[1]))) < 1.5


def test_an_l_without_a_step_or_with_one_under_the_least_is_not_cut_and_bad_settings_raise():
    for seed in range(10):
        for step, least in ((0.0, 0.01), (0.005, 0.01), (0.02, 0.03), (0.12, 0.01)):
            points, _ = ell(np.random.default_rng(seed), step)
            weights = np.full(len(points), 1.0 / 0.005 ** 2)
            assert split_parallel_step(points, weights, None, step_f=25.0, min_step_m=least) is None, (seed, step)
    points, _ = ell(np.random.default_rng(0), 0.02)
    with pytest.raises(InputError, match="step_f"):
        split_parallel_step(points, np.ones(len(points)), None, step_f=-1.0)
    with pytest.raises(InputError, match="min_step_m"):
        split_parallel_step(points, np.ones(len(points)), None, step_f=25.0, min_step_m=0.2)
    with pytest.raises(InputError, match="split_step_f"):
        ScanPlaneConfig(split_step_f=-1.0)
    with pytest.raises(InputError, match="split_min_step_m"):
        ScanPlaneConfig(split_min_step_m=0.5)
