"""Synthetic scenes: determinism, exact ground truth, sensor model, trajectory, CLI."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

import cnmprep.synth.scene as scene_module
from cnmprep.cli.synth import command as synth_command
from cnmprep.errors import InputError
from cnmprep.geometry.camera import backproject
from cnmprep.qa.plane_measures import upright_tilt_deg
from cnmprep.resize import resample_color_to_depth
from cnmprep.synth import DEFAULT_SCAN_NAMES, LAYOUTS, SynthConfig, generate_sequence, scan_path, write_layout
from cnmprep.synth.layouts import tum_config_intrinsics
from cnmprep.synth.scene import PLANE_KINDS
from cnmprep.synth.sequence import CORRELATED_KINECT_NOISE, kinect_depth, smooth_unit_noise, trajectory

SMALL = dict(width=160, height=120, color_width=324, color_height=242)


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SynthConfig(seed=3, num_frames=12, invalid_pose_frames=(3, 7), **SMALL))


@pytest.fixture(scope="module")
def exact_seq():
    return generate_sequence(SynthConfig(seed=3, num_frames=12, noise=False, **SMALL))


def _world_points(frame, K):
    points = backproject(frame.depth_gt, K).reshape(-1, 3)
    pose = frame.true_cam_to_world
    return points @ pose[:3, :3].T + pose[:3, 3]


def test_default_intrinsics_are_the_7scenes_camera_scaled_exactly():
    np.testing.assert_array_equal(SynthConfig().K, [[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    # 160 x 120 is a quarter: f = 585 / 4, c = (320 + 0.5) / 4 - 0.5 (pixel centres at integers)
    np.testing.assert_array_equal(SynthConfig(**SMALL).K, [[146.25, 0, 79.625], [0, 146.25, 59.625], [0, 0, 1]])
    np.testing.assert_array_equal(SynthConfig().K_color, [[1170.187988, 0, 647.75], [0, 1170.187988, 483.75],
                                                          [0, 0, 1]])


def test_frames_have_the_documented_shapes_and_dtypes(seq):
    f = seq.frames[0]
    assert seq.K.shape == (3, 3) and seq.K.dtype == np.float64
    assert f.color.shape == (120, 160, 3) and f.color.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.depth_gt.dtype == np.float32 and f.depth.shape == (120, 160)
    assert f.normal_gt.shape == (120, 160, 3) and f.normal_gt.dtype == np.float32
    assert f.plane_id.dtype == np.int32 and f.curved_mask.dtype == bool
    assert f.cam_to_world.shape == (4, 4) and f.cam_to_world.dtype == np.float64
    assert [fr.frame_id for fr in seq.frames] == list(range(12))
    assert {p.kind for p in seq.planes} == set(PLANE_KINDS)
    assert [p.id for p in seq.planes] == list(range(1, len(seq.planes) + 1))


def test_deterministic_under_the_seed(seq):
    again = generate_sequence(SynthConfig(seed=3, num_frames=12, invalid_pose_frames=(3, 7), **SMALL))
    for a, b in zip(seq.frames, again.frames):
        for key in ("color", "depth", "depth_gt", "normal_gt", "plane_id", "curved_mask"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        np.testing.assert_array_equal(a.cam_to_world, b.cam_to_world)
    other = generate_sequence(SynthConfig(seed=4, num_frames=2, **SMALL))
    assert not np.array_equal(other.frames[0].depth_gt, seq.frames[0].depth_gt)


def test_lazy_frames_render_the_same_frames(seq):
    lazy = generate_sequence(SynthConfig(seed=3, num_frames=12, invalid_pose_frames=(3, 7), **SMALL), lazy=True)
    assert len(lazy.frames) == 12
    for index in (11, 0, 7):
        for key in ("color", "depth", "depth_gt", "normal_gt", "plane_id", "cam_to_world"):
            np.testing.assert_array_equal(getattr(lazy.frames[index], key), getattr(seq.frames[index], key))
    assert lazy.frames[-1].frame_id == 11 and [f.frame_id for f in lazy.frames[2:4]] == [2, 3]
    with pytest.raises(IndexError):
        lazy.frames[12]


def test_depth_gt_lies_on_the_gt_planes_in_every_frame(exact_seq):
    checked = set()
    for frame in exact_seq.frames:
        points = _world_points(frame, exact_seq.K)
        ids = frame.plane_id.ravel()
        for pid in np.unique(ids[ids > 0]):
            plane = exact_seq.plane(int(pid))
            residual = points[ids == pid] @ plane.normal - plane.offset
            assert np.max(np.abs(residual)) < 2e-6, (pid, plane.kind)  # float32 depth rounding only
            checked.add(int(pid))
    assert len(checked) >= 6


def test_curved_pixels_lie_on_their_sphere_or_cylinder(exact_seq):
    room = exact_seq.room
    seen = 0
    for frame in exact_seq.frames[::3]:
        view = room.render(frame.true_cam_to_world, exact_seq.K, 160, 120, with_color=False)
        points = _world_points(frame, exact_seq.K)
        for index in np.unique(view.surface_index[frame.curved_mask]):
            surface = room.surfaces[index]
            rel = points[(view.surface_index == index).ravel() & frame.curved_mask.ravel()] - surface.centre
            if surface.kind == "cylinder":
                rel[:, 2] = 0.0
            np.testing.assert_allclose(np.linalg.norm(rel, axis=1), surface.radius, atol=2e-6)
            seen += 1
    assert seen >= 1
    assert not np.any(exact_seq.frames[0].plane_id[exact_seq.frames[0].curved_mask])


def test_normals_are_unit_face_the_camera_and_match_the_planes(exact_seq):
    for frame in exact_seq.frames[::4]:
        hit = frame.depth_gt > 0
        n = frame.normal_gt[hit]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
        points = backproject(frame.depth_gt, exact_seq.K)[hit]
        assert np.all(np.einsum("ij,ij->i", n, points) < 0)
        np.testing.assert_array_equal(frame.normal_gt[~hit], 0.0)
        for pid in np.unique(frame.plane_id[frame.plane_id > 0]):
            plane_cam = exact_seq.plane(int(pid)).in_camera(frame.true_cam_to_world)
            assert plane_cam[3] < 0
            np.testing.assert_allclose(frame.normal_gt[frame.plane_id == pid], np.broadcast_to(
                plane_cam[:3], (int(np.sum(frame.plane_id == pid)), 3)), atol=1e-6)


def test_every_frame_sees_several_planes(exact_seq):
    for frame in exact_seq.frames:
        ids, counts = np.unique(frame.plane_id[frame.plane_id > 0], return_counts=True)
        assert np.sum(counts > 0.01 * frame.plane_id.size) >= 3, ids


def test_invalid_pose_frames_are_nan_but_rendered_from_the_true_pose(seq):
    for frame in seq.frames:
        assert np.all(np.isfinite(frame.true_cam_to_world))
        if frame.frame_id in (3, 7):
            assert np.all(np.isnan(frame.cam_to_world)) and not frame.pose_valid
        else:
            np.testing.assert_array_equal(frame.cam_to_world, frame.true_cam_to_world)


def test_depth_noise_sigma_grows_with_z_squared():
    cfg = SynthConfig(seed=5, num_frames=10, width=320, height=240, hole_fraction=0.0, max_range=10.0)
    seq = generate_sequence(cfg)
    z = np.concatenate([f.depth_gt.ravel() for f in seq.frames])
    err = np.concatenate([(f.depth - f.depth_gt).ravel() for f in seq.frames])
    ok = (z > 0) & np.concatenate([(f.depth > 0).ravel() for f in seq.frames])
    near, far = ok & (z > 1.0) & (z < 1.6), ok & (z > 2.6) & (z < 3.4)
    assert near.sum() > 5000 and far.sum() > 5000
    # a zero-mean Gaussian mixture with sigma = c z^2 has std = c sqrt(mean z^4)
    coeff_near = np.std(err[near]) / np.sqrt(np.mean(z[near].astype(np.float64) ** 4))
    coeff_far = np.std(err[far]) / np.sqrt(np.mean(z[far].astype(np.float64) ** 4))
    assert coeff_near == pytest.approx(1.425e-3, rel=0.05)
    assert coeff_far == pytest.approx(1.425e-3, rel=0.05)
    assert np.std(err[far]) / np.std(err[near]) > 3.0  # ~ (3 / 1.3)^2: grows with z^2, not z
    assert abs(np.mean(err[far])) < 0.1 * np.std(err[far])


def _wall_noise(config: SynthConfig, seed: int, z: float = 2.0) -> np.ndarray:
    """(480, 640) float64 depth noise in units of the model's sigma on a wall facing the camera at ``z``."""
    depth_gt = np.full((480, 640), z, dtype=np.float32)
    noisy = kinect_depth(depth_gt, np.ones_like(depth_gt), config, np.random.default_rng(seed))
    return (noisy.astype(np.float64) - z) / (config.depth_noise_coeff * z * z)


def _autocorrelation(noise: np.ndarray, lag: int) -> float:
    a, b = noise[:, :-lag].ravel(), noise[:, lag:].ravel()
    return float(np.corrcoef(a, b)[0, 1])


def test_default_depth_noise_is_independent_per_pixel():
    noise = _wall_noise(SynthConfig(hole_fraction=0.0), seed=1)
    assert np.std(noise) == pytest.approx(1.0, abs=0.01)
    for lag in (1, 2, 8):
        assert abs(_autocorrelation(noise, lag)) < 0.01


def test_correlated_depth_noise_has_the_configured_scale_and_autocorrelation():
    config = SynthConfig(hole_fraction=0.0, depth_noise_scale=2.0, depth_noise_fields=((0.5, 3.0),))
    noise = _wall_noise(config, seed=2)
    assert np.std(noise) == pytest.approx(2.0, rel=0.03)
    # half the variance smoothed by a Gaussian of 3 px: autocorrelation 0.5 exp(-lag^2 / 36)
    for lag, expected in ((1, 0.5 * np.exp(-1 / 36)), (3, 0.5 * np.exp(-9 / 36)), (6, 0.5 * np.exp(-1.0)),
                          (15, 0.0)):
        assert _autocorrelation(noise, lag) == pytest.approx(expected, abs=0.03)


def test_smooth_unit_noise_has_unit_variance_everywhere_including_the_borders():
    rng = np.random.default_rng(3)
    fields = np.stack([smooth_unit_noise(rng, (60, 80), 4.0) for _ in range(200)])
    assert fields.dtype == np.float32 and fields.shape == (200, 60, 80)
    per_pixel = fields.std(axis=0)
    assert per_pixel.mean() == pytest.approx(1.0, abs=0.02)
    assert per_pixel[0].mean() == pytest.approx(1.0, abs=0.06)  # the top row, as the middle: no border effect
    assert per_pixel[:, -1].mean() == pytest.approx(1.0, abs=0.06)


def test_the_real_kinect_preset_is_stronger_and_correlated_over_tens_of_pixels():
    noise = np.stack([_wall_noise(SynthConfig(hole_fraction=0.0, **CORRELATED_KINECT_NOISE), seed=s)
                      for s in range(3)])
    assert np.std(noise) == pytest.approx(1.8, rel=0.15)
    near = np.mean([_autocorrelation(n, 1) for n in noise])
    far = np.mean([_autocorrelation(n, 32) for n in noise])
    assert near == pytest.approx(0.3 * np.exp(-1 / 25) + 0.55 * np.exp(-1 / 4900), abs=0.05)
    assert far == pytest.approx(0.55 * np.exp(-1024 / 4900), abs=0.15)


def test_noise_structure_keeps_the_holes_and_the_default_draws():
    base = SynthConfig(seed=4, num_frames=2, width=160, height=120)
    plain = generate_sequence(base)
    correlated = generate_sequence(SynthConfig(**{**base.to_dict(), **CORRELATED_KINECT_NOISE}))
    for a, b in zip(plain.frames, correlated.frames, strict=True):
        np.testing.assert_array_equal(a.depth > 0, b.depth > 0)
        assert not np.array_equal(a.depth, b.depth)
    again = generate_sequence(SynthConfig(**{**base.to_dict(), "depth_noise_scale": 1.0, "depth_noise_fields": []}))
    np.testing.assert_array_equal(again.frames[1].depth, plain.frames[1].depth)


def test_holes_and_range_limit(seq):
    frame = seq.frames[0]
    hit = frame.depth_gt > 0
    hole_rate = np.mean(frame.depth[hit] == 0)
    assert 0.02 < hole_rate < 0.2
    assert np.all(frame.depth[~hit] == 0)
    near = generate_sequence(SynthConfig(seed=3, num_frames=1, max_range=2.0, noise=False, **SMALL)).frames[0]
    assert near.depth_gt.max() <= 2.0 and np.any(near.depth_gt == 0)
    assert np.all(near.normal_gt[near.depth_gt == 0] == 0) and np.all(near.plane_id[near.depth_gt == 0] == 0)


def test_no_noise_gives_exact_depth(exact_seq):
    for frame in exact_seq.frames:
        np.testing.assert_array_equal(frame.depth, frame.depth_gt)


def test_trajectory_moves_like_a_handheld_scan():
    poses = trajectory(np.array([4.5, 4.0, 2.6]), 200, seed=0)
    steps = np.linalg.norm(poses[10:, :3, 3] - poses[:-10, :3, 3], axis=1)
    assert 0.1 < np.median(steps) < 0.3
    assert np.all(steps < 0.4)
    for pose in poses[::20]:
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
        assert 1.2 < pose[2, 3] < 1.7


def test_texture_is_multi_view_consistent(exact_seq):
    """The same surface point has the same colour in two views (plane sweep stereo relies on it)."""
    K = exact_seq.K
    ref, src = exact_seq.frames[0], exact_seq.frames[4]
    points = _world_points(ref, K)
    world_to_src = np.linalg.inv(src.true_cam_to_world)
    cam = points @ world_to_src[:3, :3].T + world_to_src[:3, 3]
    u = np.rint(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    inside = (ref.depth_gt.ravel() > 0) & (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    seen = inside.copy()
    seen[inside] = np.abs(src.depth_gt[v[inside], u[inside]] - cam[inside, 2]) < 0.01
    assert seen.sum() > 3000
    diff = np.abs(ref.color.reshape(-1, 3)[seen].astype(int) - src.color[v[seen], u[seen]].astype(int))
    assert np.median(diff) <= 4
    assert np.std(ref.color[..., 1]) > 15  # textured, not flat


def test_config_rejects_bad_values():
    with pytest.raises(InputError, match="num_frames"):
        SynthConfig(num_frames=0)
    with pytest.raises(InputError, match="fx, fy, cx, cy"):
        SynthConfig(fx=500.0)
    with pytest.raises(InputError, match="at least 8"):
        SynthConfig(width=4)
    with pytest.raises(InputError, match=r"invalid_pose_frames must be frame ids in 0..4, got \[5\]"):
        SynthConfig(num_frames=5, invalid_pose_frames=(2, 5))
    for bad in ({"depth_noise_scale": 0.0}, {"depth_noise_scale": float("nan")},
                {"depth_noise_fields": ((0.0, 2.0),)}, {"depth_noise_fields": ((0.5, 0.0),)},
                {"depth_noise_fields": ((0.6, 2.0), (0.5, 9.0))}, {"depth_noise_fields": ((1.5, 2.0),)},
                {"depth_noise_fields": ((0.5, float("inf")),)}):
        with pytest.raises(InputError, match="depth_noise_scale > 0 and depth_noise_fields"):
            SynthConfig(**bad)


def test_tilted_pieces_are_3_to_10_deg_off_upright_and_leave_the_rest_of_the_room_as_it_was():
    for seed in (1, 2):
        plain = scene_module.Room(seed, clutter=True)
        tilted = scene_module.Room(seed, clutter=True, tilted=True)
        for a, b in zip(plain.planes, tilted.planes[:len(plain.planes)], strict=True):
            assert a.id == b.id and a.kind == b.kind and a.offset == b.offset
            np.testing.assert_array_equal(a.normal, b.normal)
        new = tilted.planes[len(plain.planes):]
        assert len(new) == 20  # two leaning boards, two propped slabs: five faces each (no bottom)
        tilts = np.array([upright_tilt_deg(p.normal) for p in new])
        # the faces turned about the wall-parallel axis are tilted, the two ends stay upright
        assert np.sum(tilts > 1) == 12 and np.all((tilts[tilts > 1] >= 3) & (tilts[tilts > 1] <= 10))
        assert np.all(tilts[tilts <= 1] < 1e-6)
        vertices = np.concatenate([np.asarray(v) for v in tilted._vertices[len(plain.surfaces):]])
        assert vertices[:, 2].min() > -0.005 and np.all(vertices[:, :2] >= 0)
        assert np.all(vertices[:, :2] <= tilted.size[:2])
    with pytest.raises(InputError, match="tilted: expected clutter=True"):
        SynthConfig(tilted=True)


def test_upright_tilt_is_the_angle_to_the_nearest_of_upright_and_level():
    assert upright_tilt_deg(np.array([1.0, 0.0, 0.0])) == 0.0
    assert upright_tilt_deg(np.array([0.0, 0.0, -1.0])) == 0.0
    assert upright_tilt_deg(np.array([np.cos(np.deg2rad(5.0)), 0.0, np.sin(np.deg2rad(5.0))])) == pytest.approx(5.0)
    assert upright_tilt_deg(np.array([0.0, np.sin(np.deg2rad(7.0)), np.cos(np.deg2rad(7.0))])) == pytest.approx(7.0)
    with pytest.raises(InputError, match="normal"):
        upright_tilt_deg(np.zeros(2))


def test_write_layout_rejects_bad_arguments(exact_seq, tmp_path):
    with pytest.raises(InputError, match="layout must be one of"):
        write_layout(exact_seq, tmp_path, layout="nyu")
    with pytest.raises(InputError, match="TUM RGB-D has no intrinsics file"):
        write_layout(exact_seq, tmp_path, layout="tum")
    with pytest.raises(InputError, match="scan_name"):
        write_layout(exact_seq, tmp_path, layout="scannet", scan_name="a/b")
    custom = generate_sequence(SynthConfig(num_frames=1, fx=150.0, fy=150.0, cx=80.0, cy=60.0, **SMALL))
    with pytest.raises(InputError, match="7-Scenes has no intrinsics file"):
        write_layout(custom, tmp_path, layout="7scenes")


def test_scan_path_matches_what_write_layout_returns(exact_seq, tmp_path):
    one = generate_sequence(SynthConfig(seed=1, num_frames=2, **SMALL))
    for layout in LAYOUTS:
        seq = one
        if layout == "tum":  # TUM takes the camera of the sensor the scan name tells
            seq = generate_sequence(SynthConfig(seed=1, num_frames=2, **SMALL, **tum_config_intrinsics(
                DEFAULT_SCAN_NAMES["tum"], (SMALL["width"], SMALL["height"]))))
        assert write_layout(seq, tmp_path / layout, layout) == scan_path(tmp_path / layout, layout)
    assert scan_path(tmp_path, "7scenes", "kitchen_seq-03") == tmp_path / "kitchen" / "seq-03"


ARGS = ["--frames", "3", "--size", "64x48", "--color-size", "96x72", "--seed", "2"]


def test_cli_writes_layout_ground_truth_and_resumes(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    result = runner.invoke(synth_command, ["-o", str(out), "--layout", "sun3d", *ARGS])
    assert result.exit_code == 0, result.output
    scan = out / "synthroom_sun3d"
    assert len(list((scan / "image").glob("*.jpg"))) == 3
    record = json.loads((out / "synthroom_sun3d.synth.json").read_text())
    assert record["settings"]["config"]["seed"] == 2 and record["frames"] == 3
    expected = generate_sequence(SynthConfig(seed=2, num_frames=3, width=64, height=48, color_width=96,
                                             color_height=72))
    with h5py.File(out / "synthroom_sun3d.ground_truth.h5") as f:
        np.testing.assert_array_equal(f["depth_gt"][2], expected.frames[2].depth_gt)
        np.testing.assert_array_equal(f["plane_id"][1], expected.frames[1].plane_id)
        assert json.loads(f.attrs["config"])["num_frames"] == 3
        assert f["planes/id"].shape == (len(expected.planes),)

    stamp = (out / "synthroom_sun3d.ground_truth.h5").stat().st_mtime_ns
    again = runner.invoke(synth_command, ["-o", str(out), "--layout", "sun3d", *ARGS])
    assert again.exit_code == 0 and "already complete" in again.output
    assert (out / "synthroom_sun3d.ground_truth.h5").stat().st_mtime_ns == stamp

    clash = runner.invoke(synth_command, ["-o", str(out), "--layout", "sun3d", *ARGS, "--no-noise"])
    assert clash.exit_code == 1 and "different settings" in clash.output

    redo = runner.invoke(synth_command, ["-o", str(out), "--layout", "sun3d", *ARGS, "--no-noise", "--overwrite"])
    assert redo.exit_code == 0, redo.output
    assert json.loads((out / "synthroom_sun3d.synth.json").read_text())["settings"]["config"]["noise"] is False


def test_cli_correlated_noise_structure_is_saved_and_resumes(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    args = ["-o", str(out), "--layout", "sun3d", *ARGS, "--noise-structure", "correlated"]
    result = runner.invoke(synth_command, args)
    assert result.exit_code == 0, result.output
    config = json.loads((out / "synthroom_sun3d.synth.json").read_text())["settings"]["config"]
    assert config["depth_noise_scale"] == 1.8 and config["depth_noise_fields"] == [[0.3, 2.5], [0.55, 35.0]]
    again = runner.invoke(synth_command, args)
    assert again.exit_code == 0 and "already complete" in again.output
    plain = runner.invoke(synth_command, ["-o", str(out), "--layout", "sun3d", *ARGS])
    assert plain.exit_code == 1 and "different settings" in plain.output
    assert runner.invoke(synth_command, [*args[:-1], "pink"]).exit_code == 2


def test_cli_redoes_a_partial_scan(tmp_path):
    out = tmp_path / "out"
    partial = out / "scene0000_00"
    partial.mkdir(parents=True)
    (partial / "scene0000_00.sens").write_bytes(b"\x04\x00")  # killed mid-write: no marker
    result = CliRunner().invoke(synth_command, ["-o", str(out), *ARGS])
    assert result.exit_code == 0, result.output
    assert (partial / "scene0000_00.sens").stat().st_size > 1000
    assert (out / "scene0000_00.synth.json").exists()


def test_cli_usage_errors_exit_2(tmp_path):
    runner = CliRunner()
    assert runner.invoke(synth_command, ["-o", str(tmp_path), "--size", "64by48"]).exit_code == 2
    assert runner.invoke(synth_command, ["-o", str(tmp_path), "--layout", "nyu"]).exit_code == 2
    assert runner.invoke(synth_command, ["-o", str(tmp_path), "--layout", "tum", "--scan-name", "my_seq",
                                         *ARGS]).exit_code == 2  # the name must tell the sensor
    assert runner.invoke(synth_command, ["-o", str(tmp_path), "--scan-name", "a b", *ARGS]).exit_code == 2
    assert runner.invoke(synth_command, ["--frames", "2"]).exit_code == 2
    tilted_alone = runner.invoke(synth_command, ["-o", str(tmp_path / "t"), "--tilted", *ARGS])
    assert tilted_alone.exit_code == 2 and "expected clutter=True" in tilted_alone.output


def test_colour_camera_sees_the_same_scene_as_the_depth_camera(exact_seq):
    """Resampling the colour camera's image into the depth camera reproduces the depth camera's colour."""
    color_cam = exact_seq.render_color_camera(5)
    assert color_cam.shape == (242, 324, 3)
    warped = resample_color_to_depth(color_cam, exact_seq.K_color, exact_seq.K, (160, 120))
    diff = np.abs(warped.astype(int) - exact_seq.frames[5].color.astype(int))
    assert np.median(diff) <= 4 and np.mean(diff) < 8


def test_rendering_in_bands_of_rows_gives_identical_images(exact_seq, monkeypatch):
    pose = exact_seq.frames[2].true_cam_to_world
    whole = exact_seq.room.render(pose, exact_seq.K, 160, 120)
    monkeypatch.setattr(scene_module, "MAX_RAYS_PER_CAST", 160 * 7)  # 18 bands, the last one 1 row short
    banded = exact_seq.room.render(pose, exact_seq.K, 160, 120)
    for name in ("depth", "normal", "plane_id", "curved_mask", "surface_index", "color", "cos_incidence"):
        np.testing.assert_array_equal(getattr(banded, name), getattr(whole, name))
