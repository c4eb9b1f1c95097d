"""The multi-view search of the scan planes (:mod:`cnmprep.geometry.planes.scan_search`) on analytic scenes: a thin
board that no frame labelled is found from the pooled views with its exact plane and labelled in the frames, a
cylinder of a pillar's size is not, nor is a strip along it that one frame took for a plane kept (the curvature test
takes the other views' points); the store is bounded and independent of the frames' order; the snap of a weakly
constrained plane to a large one only where its fit allows it (the search's planes by default); the preference for
the plane constrained to the vertical where the local normals face it (a cluttered room's box face fitted across a
step), never for a face whose points lean; parallel faces a step apart (a seat front, its legs behind) face by face."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
from cnmprep.errors import InputError
from cnmprep.formats.reader import open_shard
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.fitting import snap_normal
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes
from cnmprep.geometry.planes.scan_search import search_planes
from cnmprep.geometry.planes.scan_store import ResidualStore
from cnmprep.qa.plane_measures import write_sequence_shard
from cnmprep.synth import SynthConfig, generate_sequence
from cnmprep.synth.sequence import look_at

W, H = 160, 120
K = intrinsics_matrix(146.25, 146.25, 80.0, 60.0)
BLEND_DEG = 10.0  # the board's local normals lean this far toward its edge (their windows straddle it)


def render(pose: np.ndarray, shape: str, rng: np.random.Generator, edge_deg: float | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World z up; a wall y = 3 m (frame plane 1) and either a board 4 cm wide, x in [0, 0.04], y = 2 m, z in
    [0, 2] m (``"board"``) or a vertical cylinder of radius 8 cm about (0, 2) (``"cylinder"``), which no frame
    labels. The board's local normals lean ``BLEND_DEG`` toward its edge, or ``edge_deg`` (when given) on its last
    centimetre (x > 0.03 m: a third of its pixels at this resolution), where the windows straddle the crease.
    Returns depth (Kinect-like noise), the frame's labels and camera-frame normals."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rays = rays_c @ pose[:3, :3].T
    o = pose[:3, 3]
    t = (3.0 - o[1]) / rays[..., 1]
    normal = np.broadcast_to(np.array([0.0, -1.0, 0.0]), rays.shape).copy()
    labels = np.ones((H, W), np.int32)
    if shape == "board":
        tb = (2.0 - o[1]) / rays[..., 1]
        p = o + rays * tb[..., None]
        hit = (tb < t) & (p[..., 0] >= 0.0) & (p[..., 0] <= 0.04) & (p[..., 2] >= 0.0) & (p[..., 2] <= 2.0)
        normal[hit] = [np.sin(np.radians(BLEND_DEG)), -np.cos(np.radians(BLEND_DEG)), 0.0]
        if edge_deg is not None:
            edge = hit & (p[..., 0] > 0.03)
            normal[edge] = [np.sin(np.radians(edge_deg)), -np.cos(np.radians(edge_deg)), 0.0]
    else:
        ox, oy, dx, dy = o[0], o[1] - 2.0, rays[..., 0], rays[..., 1]
        a, b, c = dx * dx + dy * dy, 2 * (ox * dx + oy * dy), ox * ox + oy * oy - 0.08 ** 2
        disc = b * b - 4 * a * c
        tb = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a), np.inf)
        hit = (tb > 0) & (tb < t)
        p = o + rays * np.where(hit, tb, 0.0)[..., None]
        normal[hit] = np.stack([p[..., 0], p[..., 1] - 2.0, np.zeros_like(tb)], axis=-1)[hit] / 0.08
    t = np.where(hit, tb, t)
    labels[hit] = 0
    depth = t + rng.standard_normal(t.shape) * depth_sigma(t)
    n_cam = normal @ pose[:3, :3]
    n_cam *= -np.sign(np.sum(n_cam * rays_c, axis=-1))[..., None]
    return depth.astype(np.float32), labels, n_cam.astype(np.float32)


def poses() -> list[np.ndarray]:
    return [look_at(np.array([-0.4 + 0.8 * i / 7, 0.0, 1.0 + 0.1 * np.sin(i)]), np.array([0.02, 2.0, 1.0]))
            for i in range(8)]


def associate(shape: str, config: ScanPlaneConfig | None = None, edge_deg: float | None = None):
    rng = np.random.default_rng(0)
    planes = ScanPlanes(config or ScanPlaneConfig())
    frames = []
    for i, pose in enumerate(poses()):
        depth, labels, normals = render(pose, shape, rng, edge_deg)
        planes.observe(i, labels, np.array([[0.0, 0.0, 1.0, -1.0]]), depth, K, pose, normals)
        frames.append((depth, labels, normals, pose))
    table, _ = planes.finish()
    return planes, table, frames


def test_search_finds_a_thin_board_no_frame_labelled():
    planes, table, frames = associate("board")
    assert len(table) == 2
    wall, board = table.planes  # the wall (its frames' planes hold more pixels), then the board
    np.testing.assert_allclose(wall, [0.0, -1.0, 0.0, 3.0], atol=1e-3)
    # 4 cm wide at 2 m with 6 mm noise: only many views pin its tilt; the snap of the search's planes (on by
    # default) parallel to the wall makes it exact, as the snap of every small plane does
    np.testing.assert_allclose(board, [0.0, -1.0, 0.0, 2.0], atol=2e-3)
    np.testing.assert_allclose(associate("board", ScanPlaneConfig(snap_deg=3.0))[1].planes[1], board, atol=1e-9)
    assert len(table.frames[1]) == 8
    for depth, labels, normals, pose in frames:
        out = planes.label_frame(depth, normals, K, pose)
        on_board = (labels == 0) & (depth > 0)
        assert np.mean(out[on_board] == 2) >= 0.95
        assert np.mean(out[labels == 1] == 1) >= 0.95
    # without the snap the board is found with its own fit: many views pin its tilt to about 0.5 deg
    for config in (ScanPlaneConfig(search_snap_deg=0.0, snap_deg=0.0), ScanPlaneConfig(search_snap_chi2=1e-6)):
        _, table_free, _ = associate("board", config)
        assert len(table_free) == 2
        board_free = table_free.planes[1]
        assert 0.2 < np.degrees(np.arccos(abs(board_free[:3] @ np.array([0.0, -1.0, 0.0])))) < 1.0
        assert abs(board_free[3] - 2.0) < 5e-3
    # without the search the board is not a scan plane
    _, table_off, _ = associate("board", ScanPlaneConfig(search=False))
    assert len(table_off) == 1


def test_search_planes_take_the_pixels_whose_normals_straddle_their_edges():
    """A third of the board's pixels (its last centimetre) have local normals 40 deg off, as a thin plane's windows
    give across its crease: the search still finds it (the median of its normals is within 12 deg) and its pixels
    take it with the search planes' normal gate (``search_assign_angle_deg``, 50 deg by default); the 30 deg of
    earlier rounds leaves that side unlabelled."""
    shares = {}
    for gate in (50.0, 30.0):
        planes, table, frames = associate("board", ScanPlaneConfig(search_assign_angle_deg=gate), edge_deg=40.0)
        assert len(table) == 2
        np.testing.assert_allclose(table.planes[1], [0.0, -1.0, 0.0, 2.0], atol=2e-3)
        labelled = total = 0
        for depth, labels, normals, pose in frames:
            out = planes.label_frame(depth, normals, K, pose)
            on_board = (labels == 0) & (depth > 0)
            labelled += int(np.count_nonzero(out[on_board] == 2))
            total += int(np.count_nonzero(on_board))
        shares[gate] = labelled / total
    assert ScanPlaneConfig().search_assign_angle_deg == 50.0
    assert shares[50.0] >= 0.95
    assert shares[30.0] <= 0.75


def render_turned(pose: np.ndarray, yaw_deg: float, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World z up; the wall y = 3 m (frame plane 1), the floor z = 0 (frame plane 2) and a board 4 cm wide and 2 m
    high about (0.02, 2) turned ``yaw_deg`` about the vertical from the wall's orientation, which no frame labels
    (as :func:`render`)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rays = rays_c @ pose[:3, :3].T
    o = pose[:3, 3]
    a = np.radians(yaw_deg)
    n_board, along, centre = np.array([np.sin(a), -np.cos(a), 0.0]), np.array([np.cos(a), np.sin(a), 0.0]), \
        np.array([0.02, 2.0, 1.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = (3.0 - o[1]) / rays[..., 1]
        t_floor = np.where(rays[..., 2] < 0, -o[2] / rays[..., 2], np.inf)
        t_board = ((centre - o) @ n_board) / (rays @ n_board)
    p = o + rays * t_board[..., None]
    on_board = (t_board > 0) & (np.abs((p - centre) @ along) <= 0.02) & (p[..., 2] >= 0.0) & (p[..., 2] <= 2.0)
    t_board = np.where(on_board, t_board, np.inf)
    t = np.minimum(np.minimum(t_wall, t_floor), t_board)
    labels = np.where(t == t_board, 0, np.where(t == t_floor, 2, 1)).astype(np.int32)
    normal = np.array([n_board, [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])[labels]
    depth = t + rng.standard_normal(t.shape) * depth_sigma(t)
    n_cam = normal @ pose[:3, :3]
    n_cam *= -np.sign(np.sum(n_cam * rays_c, axis=-1))[..., None]
    return depth.astype(np.float32), labels, n_cam.astype(np.float32)


def turned_board(yaw_deg: float, config: ScanPlaneConfig) -> np.ndarray:
    """The board's (4,) world row from :func:`render_turned`'s 8 views (the wall and the floor are rows 0 and 1)."""
    rng = np.random.default_rng(3)
    planes = ScanPlanes(config)
    for i, pose in enumerate(poses()):
        depth, labels, normals = render_turned(pose, yaw_deg, rng)
        planes.observe(i, labels, np.array([[0.0, 0.0, 1.0, -1.0]] * 2), depth, K, pose, normals)
    table, _ = planes.finish()
    assert len(table) == 3
    np.testing.assert_allclose(np.abs(table.planes[:2, :3]), [[0, 1, 0], [0, 0, 1]], atol=2e-3)
    return table.planes[2]


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(min(abs(float(a[:3] @ b[:3])), 1.0))))


def test_a_thin_board_fitted_without_the_noise_bias():
    """A board 4 cm wide at 2 m turned 6 deg from the wall: the plain fit of its points leans away from the viewing
    directions (the depth noise spreads them along the rays, as wide as the board is thin) and comes out turned
    further; the fit less the noise's moment does not."""
    truth = np.array([np.sin(np.radians(6.0)), -np.cos(np.radians(6.0)), 0.0])
    assert angle_deg(turned_board(6.0, ScanPlaneConfig()), truth) < 1.0
    assert angle_deg(turned_board(6.0, ScanPlaneConfig(noise_debias=False)), truth) > 2.0


def test_snaps_take_the_vertical_alone_when_the_cameras_fix_it():
    """The level cameras fix the vertical, so the floor is the snaps' only reference: a board parallel to the wall
    is snapped perpendicular to the floor (vertical) and keeps its own fitted yaw, as a turned one would; with every
    large plane a reference it is snapped onto the wall's normal exactly."""
    wall = np.array([0.0, -1.0, 0.0])
    upright = turned_board(0.0, ScanPlaneConfig())
    assert abs(upright[2]) < 2e-3  # the floor's fitted normal is within 1e-3 of z
    assert 0.1 < angle_deg(upright, wall) < 1.0
    every = turned_board(0.0, ScanPlaneConfig(snap_upright_deg=0.0))
    assert angle_deg(every, wall) < 0.05


def test_search_leaves_a_cylinder_alone():
    planes, table, frames = associate("cylinder")
    assert len(table) == 1
    for depth, labels, normals, pose in frames:
        out = planes.label_frame(depth, normals, K, pose)
        assert np.count_nonzero(out[(labels == 0) & (depth > 0)]) == 0


def test_store_is_bounded_per_voxel_and_independent_of_frame_order():
    rng = np.random.default_rng(1)
    views = [(rng.uniform(0.0, 0.2, (300, 3)), rng.uniform(0.001, 0.01, 300), rng.normal(size=(300, 3)),
              np.arange(300), i) for i in range(4)]
    stores = []
    for order in ((0, 1, 2, 3), (3, 1, 0, 2)):
        store = ResidualStore(0.1, 20)
        for k in order:
            store.add(*views[k])
        stores.append(store)
    a, b = stores
    assert len(a) == 8 * 20  # 1200 points in the 8 voxels of 10 cm, at most 20 kept in each
    np.testing.assert_array_equal(a.codes, b.codes)
    np.testing.assert_array_equal(a.rows, b.rows)
    assert len(np.unique(a.rows[:, 4])) == 4  # every view keeps a share
    with pytest.raises(InputError, match="per_voxel"):
        ResidualStore(0.1, 0)


def test_snap_normal_only_where_the_fit_allows_it():
    # a strip 1 m long in x, 2 cm wide in z, with 5 mm of noise along y (weights 1 / sigma^2): tilted 2 deg about x
    rng = np.random.default_rng(2)
    tilt = np.radians(2.0)
    x, s = rng.uniform(0.0, 1.0, 400), rng.uniform(-0.01, 0.01, 400)
    pts = np.stack([x, 2.0 + s * np.sin(tilt) + rng.normal(0.0, 0.005, 400), s * np.cos(tilt)], axis=1)
    w = np.full(400, 1.0 / 0.005 ** 2)
    first, second = w @ pts, (pts * w[:, None]).T @ pts
    fitted = np.array([0.0, np.cos(tilt), -np.sin(tilt)])
    wall, floor = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(snap_normal(w.sum(), first, second, fitted, wall, 3.0, 9.21, 6.63), [0, 1, 0],
                               atol=1e-12)
    np.testing.assert_allclose(snap_normal(w.sum(), first, second, -fitted, wall, 3.0, 9.21, 6.63), [0, -1, 0],
                               atol=1e-12)
    # perpendicular to the floor: the smallest-variance direction in the horizontal plane
    out = snap_normal(w.sum(), first, second, fitted, floor, 3.0, 9.21, 6.63)
    assert abs(out[2]) < 1e-12 and out[1] > 0.99999  # horizontal; its yaw fitted on the noisy strip
    # beyond the angle, or with data that pin the tilt (1 mm noise, 20 cm wide), the fit stays
    np.testing.assert_array_equal(snap_normal(w.sum(), first, second, fitted, wall, 1.0, 9.21, 6.63), fitted)
    s = rng.uniform(-0.1, 0.1, 400)
    pts = np.stack([x, 2.0 + s * np.sin(tilt) + rng.normal(0.0, 0.001, 400), s * np.cos(tilt)], axis=1)
    w = np.full(400, 1.0 / 0.001 ** 2)
    first, second = w @ pts, (pts * w[:, None]).T @ pts
    np.testing.assert_array_equal(snap_normal(w.sum(), first, second, fitted, np.concatenate([wall, floor]), 3.0,
                                              9.21, 6.63), fitted)


def test_search_settings_are_checked():
    with pytest.raises(InputError, match="search_max_chi2"):
        ScanPlaneConfig(search_max_chi2=0.0)
    with pytest.raises(InputError, match="search_min_points"):
        ScanPlaneConfig(search_min_points=0)
    with pytest.raises(InputError, match="snap_deg"):
        ScanPlaneConfig(snap_deg=50.0)
    with pytest.raises(InputError, match="search_snap_deg"):
        ScanPlaneConfig(search_snap_deg=-1.0)
    with pytest.raises(InputError, match="search_snap_chi2"):
        ScanPlaneConfig(search_snap_chi2=0.0)
    with pytest.raises(InputError, match="search_max_normal_deg"):
        ScanPlaneConfig(search_max_normal_deg=0.0)
    with pytest.raises(InputError, match="snap_upright_deg"):
        ScanPlaneConfig(snap_upright_deg=-1.0)
    with pytest.raises(InputError, match="search_prefer_constrained_deg"):
        ScanPlaneConfig(search_prefer_constrained_deg=-1.0)


def test_search_inputs_checked_at_entry():
    pts = np.zeros((50, 3))
    with pytest.raises(InputError, match="sigma"):
        search_planes(pts, np.zeros(49), np.zeros(50, np.int64), None, 0.08, PlaneConfig(), min_points=10,
                      min_frames=2, max_chi2=1.0, max_normal_deg=18.0)
    with pytest.raises(InputError, match="normals"):
        search_planes(pts, np.zeros(50), np.zeros(50, np.int64), np.zeros((50, 2)), 0.08, PlaneConfig(),
                      min_points=10, min_frames=2, max_chi2=1.0, max_normal_deg=18.0)
    store = ResidualStore(0.08, 4)
    with pytest.raises(InputError, match="pixel"):
        store.add(pts, np.zeros(50), np.zeros((50, 3)), np.zeros(50), 0)
    with pytest.raises(InputError, match="snap_normal"):
        snap_normal(0.0, np.zeros(3), np.eye(3), np.array([0.0, 0.0, 1.0]), np.eye(3), 3.0, 9.21, 6.63)


def strip_frames(scatter_rad: float) -> list:
    """Frames of a pillar (radius 8 cm, 2 m away) in which frame 0's segmenter takes the strip that faces it for a
    plane (label 2): world points within 6 mm of the tangent plane y = 1.92 m, flat within the noise in that frame.
    Its local normals are the tangent plane's, each tilted at random by ``scatter_rad`` radians per axis (a far
    strip's noisy windows: about 1.18x that, median)."""
    rng = np.random.default_rng(3)
    frames = []
    for i, pose in enumerate(poses()):
        depth, labels, normals = render(pose, "cylinder", rng)
        if i == 0:
            u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
            world = (rays * depth[..., None]) @ pose[:3, :3].T + pose[:3, 3]
            strip = (labels == 0) & (np.abs(world[..., 1] - 1.92) < 0.006)
            labels[strip] = 2
            tilted = np.zeros((int(strip.sum()), 3))
            tilted[:, [0, 2]] = rng.normal(0.0, scatter_rad, (len(tilted), 2))
            tilted[:, 1] = -1.0
            tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
            normals[strip] = tilted @ pose[:3, :3]  # world -> camera
            normals[strip] *= -np.sign(np.sum(normals[strip] * rays[strip], axis=-1))[:, None]
        frames.append((depth, labels, normals, pose))
    assert np.count_nonzero(frames[0][1] == 2) > 150
    return frames


def strip_table(frames: list, config: ScanPlaneConfig) -> np.ndarray:
    planes = ScanPlanes(config)
    for i, (depth, labels, normals, pose) in enumerate(frames):
        params = np.array([[0.0, 0.0, 1.0, -1.0], [0.0, 0.0, 1.0, -1.0]])[:int(labels.max())]
        planes.observe(i, labels, params, depth, K, pose, normals)
    return planes.finish()[0].planes


def test_a_strip_along_a_large_cylinder_one_frame_took_for_a_plane_is_dropped():
    """The points the other views leave unexplained span the pillar's arc; the curvature test that also takes them
    (``curvature_store``) drops the strip that one frame took for a plane, the test on that frame's points alone does
    not. By default it takes them for planes seen in at most 2 frames whose local normals spread a median of at
    least 1.5 deg (this strip's: about 6 deg, or about 2 deg with a third of the scatter; 4 deg, the gate of earlier
    rounds, leaves the latter); with normals smoothed flat (under 1 deg) it takes them only with that gate off."""
    wall = [0.0, -1.0, 0.0, 3.0]
    assert ScanPlaneConfig().curvature_store and ScanPlaneConfig().curvature_store_max_frames == 2
    assert ScanPlaneConfig().curvature_store_spread_deg == 1.5
    scattered = strip_frames(0.09)
    alone = strip_table(scattered, ScanPlaneConfig(curvature_store=False))
    strip = [row for row in alone if abs(row[3] - 3.0) > 0.05]
    assert len(strip) == 1 and abs(abs(strip[0][1]) - 1.0) < 0.05  # the strip, as a plane facing y
    default = strip_table(scattered, ScanPlaneConfig())
    assert len(default) == 1
    np.testing.assert_allclose(default[0], wall, atol=1e-3)  # the wall only
    mild = strip_frames(0.03)
    np.testing.assert_allclose(strip_table(mild, ScanPlaneConfig()), [wall], atol=1e-3)
    assert len(strip_table(mild, ScanPlaneConfig(curvature_store_spread_deg=4.0))) == 2
    flat = strip_frames(0.0)
    assert len(strip_table(flat, ScanPlaneConfig())) == 2  # the gate: normals do not spread
    every = strip_table(flat, ScanPlaneConfig(curvature_store_spread_deg=0.0))
    assert len(every) == 1
    np.testing.assert_allclose(every[0], wall, atol=1e-3)
    assert len(strip_table(scattered, ScanPlaneConfig(curvature_store_max_frames=0))) == 1  # any number of frames


def test_the_store_curvature_gate_settings_are_checked():
    for bad in (-1, True, 2.5):
        with pytest.raises(InputError, match="curvature_store_max_frames"):
            ScanPlaneConfig(curvature_store_max_frames=bad)
    for bad in (-1.0, 45.0):
        with pytest.raises(InputError, match="curvature_store_spread_deg"):
            ScanPlaneConfig(curvature_store_spread_deg=bad)


def test_a_room_plane_is_kept_whatever_its_local_normals_lean():
    """The staircase drop (``max_normal_bias_deg``) is for small planes: a wall seen from 3 m (several square metres)
    whose local normals all lean 10 deg (a sensor's distortion) keeps its scan plane."""
    rng = np.random.default_rng(4)
    lean = np.radians(10.0)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(lean), -np.sin(lean)], [0.0, np.sin(lean), np.cos(lean)]])
    planes = ScanPlanes(ScanPlaneConfig(search=False))
    for i, pose in enumerate(poses()):
        depth, labels, normals = render(pose, "cylinder", rng)
        planes.observe(i, labels, np.array([[0.0, 0.0, 1.0, -1.0]]), depth, K, pose,
                       (normals @ tilt.T).astype(np.float32))
    table, _ = planes.finish()
    assert len(table) == 1 and table.area_m2[0] > ScanPlaneConfig().curvature_max_area_m2
    np.testing.assert_allclose(table.planes[0], [0.0, -1.0, 0.0, 3.0], atol=1e-3)


def test_a_thin_strip_whose_fit_tilts_is_found_again_constrained_to_the_vertical():
    """A rim 2.5 cm tall and 1 m long with 4 mm of noise across it, whose points lean 8 deg about its long axis
    (the tilt its points barely fix) while its local normals face straight out: the unconstrained fit contradicts
    the normals and is rejected; with the scan's vertical as the reference the retry finds the vertical face."""
    rng = np.random.default_rng(3)
    num = 480
    y, z = rng.uniform(0.0, 1.0, num), rng.uniform(0.73, 0.755, num)
    x = 0.78 + (z - 0.7425) * np.tan(np.radians(8.0)) + rng.normal(0.0, 0.004, num)
    points, sigma = np.stack([x, y, z], axis=1), np.full(num, 0.004)
    frames, normals = np.arange(num) % 3, np.tile([-1.0, 0.0, 0.0], (num, 1))
    settings = dict(min_points=40, min_frames=2, max_chi2=1.25, max_normal_deg=5.0)
    up = np.array([[0.0, 0.0, 1.0]])
    assert search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings) == []
    assert search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings, references=up) == []
    found = search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings, references=up,
                          retry_deg=20.0)
    assert len(found) == 1
    assert abs(found[0].normal[2]) < 1e-12 and abs(found[0].normal[0]) > np.cos(np.radians(0.5))
    assert abs(abs(found[0].offset) - 0.78) < 0.002 and len(found[0].members) > 0.9 * num
    # a retry only where the reference is near: a strip leaning 30 deg is not forced upright
    x = 0.78 + (z - 0.7425) * np.tan(np.radians(30.0)) + rng.normal(0.0, 0.004, num)
    points = np.stack([x, y, z], axis=1)
    found = search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings, references=up,
                          retry_deg=20.0)
    assert all(abs(f.normal[2]) > np.sin(np.radians(20.0)) for f in found)


def stepped_strip(rng: np.random.Generator, normal_noise_deg: float = 3.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A box face 4 cm tall and 45 cm long at x = 1.7 m (normal -x, toward the cameras), 4 mm of noise, and just
    above its top edge a parallel face set back 1.5 cm (a second box stacked a step behind), within the labelling
    threshold of the first but outside its band; local normals face -x with ``normal_noise_deg`` of scatter."""
    strip, step = 240, 40
    y = rng.uniform(0.0, 0.45, strip + step)
    z = np.concatenate([rng.uniform(0.70, 0.74, strip), rng.uniform(0.74, 0.75, step)])
    x = np.concatenate([np.full(strip, 1.70), np.full(step, 1.715)]) + rng.normal(0.0, 0.004, strip + step)
    tilt = np.radians(rng.normal(0.0, normal_noise_deg, (strip + step, 2)))
    normals = np.stack([-np.ones(strip + step), np.tan(tilt[:, 0]), np.tan(tilt[:, 1])], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return np.stack([x, y, z], axis=1), np.full(strip + step, 0.004), np.arange(strip + step) % 4, normals


def test_a_thin_face_beside_a_parallel_step_is_found_with_the_band_recheck():
    """The curvature test on what a plane would label fits the step behind the strip's edge as a bend and drops the
    face; with the recheck on the band's members alone (its normals face its fit) the face is found, at its plane.
    A strip whose normals turn by more than the recheck's angle is still dropped."""
    settings = dict(min_points=24, min_frames=2, max_chi2=1.25, max_normal_deg=12.0)
    points, sigma, frames, normals = stepped_strip(np.random.default_rng(5))
    face = np.flatnonzero(points[:, 2] < 0.74)
    assert not any(abs(f.normal[0]) > np.cos(np.radians(5.0))
                   for f in search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings))
    found = search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings, band_recheck_deg=6.0)
    assert len(found) == 1
    centre = np.array([1.70, 0.225, 0.72])
    assert abs(found[0].normal[0]) > np.cos(np.radians(1.0)) and abs(found[0].normal @ centre - found[0].offset) < 0.002
    assert np.isin(face, found[0].members).mean() > 0.9
    # the same face with local normals scattered by 6 deg a component (median angle about 7 deg, within the search's
    # 12 deg normal test but over the recheck's 6): dropped as curved
    points, sigma, frames, normals = stepped_strip(np.random.default_rng(5), normal_noise_deg=6.0)
    assert not any(abs(f.normal[0]) > np.cos(np.radians(5.0))
                   for f in search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings,
                                          band_recheck_deg=6.0))
    assert any(abs(f.normal[0]) > np.cos(np.radians(5.0))
               for f in search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings,
                                      band_recheck_deg=8.0))
    with pytest.raises(InputError, match="band_recheck_deg"):
        search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings, band_recheck_deg=90.0)


def test_a_face_whose_points_lean_is_not_forced_upright_by_the_preference():
    """A face 5 cm tall whose points lean 8 deg about its long axis, within the search's default normal test
    (12 deg) whatever its normals: with ``prefer_constrained_deg`` the plane constrained to the scan's vertical is
    tried, but its points do not fit it within the noise, so the tilted plane stays, with normals facing straight out
    (which contradict it) as with normals leaning with it."""
    rng = np.random.default_rng(3)
    num = 480
    y, z = rng.uniform(0.0, 1.0, num), rng.uniform(0.7175, 0.7675, num)
    x = 0.78 + (z - 0.7425) * np.tan(np.radians(8.0)) + rng.normal(0.0, 0.004, num)
    points, sigma, frames = np.stack([x, y, z], axis=1), np.full(num, 0.004), np.arange(num) % 3
    tilt = np.radians(rng.normal(0.0, 3.0, (num, 2)))
    straight = np.stack([-np.ones(num), np.tan(tilt[:, 0]), np.tan(tilt[:, 1])], axis=1)
    straight /= np.linalg.norm(straight, axis=1, keepdims=True)
    c, s = np.cos(np.radians(8.0)), np.sin(np.radians(8.0))
    leaning = straight @ np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # rows turned 8 deg with the points
    settings = dict(min_points=40, min_frames=2, max_chi2=1.25, max_normal_deg=12.0,
                    references=np.array([[0.0, 0.0, 1.0]]), retry_deg=20.0, prefer_constrained_deg=2.0)
    for normals in (straight, leaning):
        found = search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), **settings)
        assert len(found) == 1 and len(found[0].members) > 0.9 * num
        assert 6.0 < np.degrees(np.arcsin(abs(found[0].normal[2]))) < 11.0
    with pytest.raises(InputError, match="prefer_constrained_deg"):
        search_planes(points, sigma, frames, straight, 0.08, PlaneConfig(),
                      **{**settings, "prefer_constrained_deg": -1.0})


def room_scan_planes(tmp_path, seed: int, frames: range, config: ScanPlaneConfig, name: str):
    """``build-cnm`` in scan scope on frames ``frames`` of the cluttered synthetic room ``seed`` (24-frame
    trajectory, 640x480). Returns the views, their scan plane labels (H, W) and the plane table (P, 4)."""
    seq = generate_sequence(SynthConfig(seed=seed, num_frames=24, clutter=True, step_scale=4.0), lazy=True)
    views = dataclasses.replace(seq, frames=[seq.frames[i] for i in frames])
    source = tmp_path / "in" / f"s{seed}.h5"
    if not source.exists():
        write_sequence_shard(views, source)
    record = build_cnm_shard(CnmTask(source=str(source), scan=name, out_dir=str(tmp_path / "out"),
                                     config=CnmConfig(plane_scope="scan", scan_planes=config)))
    with open_shard(record["file"]) as shard:
        labels = [shard.read(i, fields=["plane"])["plane"] for i in range(len(shard))]
        return views, labels, np.asarray(shard.planes)


def test_a_box_face_fitted_across_a_step_takes_the_vertical_its_normals_face(tmp_path):
    """A cluttered room's box face (synthetic seed 25, frames 19-23: a vertical face 10-15 px tall under a box top,
    a parallel face 5 cm behind it): the search's plain fit across the face, the crease points of the faces beside
    it and the face behind tilts 8.2 deg off vertical while the face's local normals face out; by default the plane
    constrained to the vertical, at the face's offset, is taken, and labels the face."""

    def face_planes(prefer: float) -> dict[int, float]:
        """The scan planes labelling most of the face's pixels in a frame: id -> angle to the face (deg)."""
        views, labels, table = room_scan_planes(tmp_path, 25, range(19, 24),
                                                ScanPlaneConfig(search_prefer_constrained_deg=prefer), f"p{prefer:g}")
        face = next(p for p in views.planes if p.id == 23)
        out = {}
        for frame, frame_labels in zip(views.frames, labels):
            on_face = frame_labels[frame.plane_id == face.id]
            for pid in np.unique(on_face[on_face > 0]):
                if (on_face == pid).mean() > 0.5:
                    out[int(pid)] = float(np.degrees(np.arccos(min(1.0, abs(table[pid - 1, :3] @ face.normal)))))
        return out

    tilted = face_planes(0.0)
    assert tilted and all(7.0 < deg < 9.5 for deg in tilted.values())
    upright = face_planes(2.0)
    assert upright and all(deg < 0.2 for deg in upright.values())


def test_the_store_curvature_test_keeps_a_flat_face_one_view_fitted_a_degree_off(tmp_path):
    """A cluttered room's box face (synthetic seed 26, frames 0-10; seen in frames 4-8, associated in one of them,
    whose fit is a degree off): the other views' unexplained points chosen within the noise of that fit are cut at
    a slant, which the curvature test read as a bend, and the face was dropped; chosen again around the plane
    refitted on them too, they lie flat, and the face is labelled in the frames that see it."""
    views, labels, _ = room_scan_planes(tmp_path, 26, range(11), ScanPlaneConfig(), "default")
    covered = [float((frame_labels[frame.plane_id == 27] > 0).mean())
               for frame, frame_labels in zip(views.frames, labels) if 4 <= frame.frame_id <= 8]
    assert len(covered) == 5 and min(covered) > 0.5


def test_a_seat_front_with_its_legs_a_step_behind_is_found_face_by_face(tmp_path):
    """A cluttered room's chair (synthetic seed 14, all 24 frames): its seat's front, 4 cm tall and 46 cm wide at
    1.3-2 m, with the legs' fronts 2 cm behind it. The search's plain fit across the seat front and the legs tilts
    5 deg and fails the chi-square test, and no frame labels the face; with the faces tried in turn, constrained to
    the vertical (``search_step_faces``), the seat front is found within 1 deg and labelled in the frames that see
    it."""

    def seat_front(faces: int) -> list[tuple[float, float]]:
        """(share of the face's pixels labelled, angle of their main scan plane to the face in deg) per frame that
        sees over 300 px of it."""
        views, labels, table = room_scan_planes(tmp_path, 14, range(24), ScanPlaneConfig(search_step_faces=faces),
                                                f"f{faces}")
        face = next(p for p in views.planes if p.id == 159)
        out = []
        for frame, frame_labels in zip(views.frames, labels):
            on_face = frame_labels[frame.plane_id == face.id]
            if len(on_face) > 300:
                ids, counts = np.unique(on_face[on_face > 0], return_counts=True)
                angle = 90.0 if not len(ids) else float(np.degrees(np.arccos(min(1.0, abs(
                    table[ids[np.argmax(counts)] - 1, :3] @ face.normal)))))
                out.append((float((on_face > 0).mean()), angle))
        return out

    assert all(share < 0.1 for share, _ in seat_front(0))
    found = [(share, angle) for share, angle in seat_front(3) if share > 0.7]
    assert len(found) >= 8 and all(angle < 1.0 for _, angle in found)


def test_the_step_faces_setting_is_checked():
    points, sigma, frames, normals = stepped_strip(np.random.default_rng(5))
    for bad in (-1, True, 1.5):
        with pytest.raises(InputError, match="step_faces"):
            search_planes(points, sigma, frames, normals, 0.08, PlaneConfig(), min_points=24, min_frames=2,
                          max_chi2=1.25, max_normal_deg=12.0, step_faces=bad)
        with pytest.raises(InputError, match="search_step_faces"):
            ScanPlaneConfig(search_step_faces=bad)
