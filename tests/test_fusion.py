"""TSDF fusion: accuracy on an analytic room, occlusion weights, the two backends, the CLIs."""

from __future__ import annotations

import json

import h5py
import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from cnmprep.errors import DatasetError, InputError
from cnmprep.formats.predictions import PREDICTIONS_FORMAT, PREDICTIONS_VERSION
from cnmprep.formats.writer import ShardWriter
from cnmprep.fusion import (
    FusionConfig,
    TsdfVolume,
    chamfer_distance,
    fuse_predictions,
    fuse_shard,
    occlusion_weights,
    point_to_mesh_distance,
    sample_mesh_points,
    write_mesh,
)
from cnmprep.geometry.camera import backproject, intrinsics_matrix, scale_intrinsics

# An analytic room: an axis-aligned box (world y points down, the floor is y = ROOM_MAX[1]) with a ball
# resting on the floor. Depth, normals and plane ids are exact ray-casting results.
ROOM_MIN = np.array([-2.0, -1.2, -2.0])
ROOM_MAX = np.array([2.0, 1.3, 2.5])
BALL_CENTRE = np.array([0.4, 1.3 - 0.35, 1.0])
BALL_RADIUS = 0.35


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) cam_to_world of a camera at ``eye`` looking at ``target`` with world +y as image down."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def render_room(K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int):
    """Exact depth (H, W) float32, camera-frame normals (H, W, 3) float32 facing the camera, plane ids
    (H, W) int32 (box faces 1..6, the ball 0)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rot, origin = cam_to_world[:3, :3], cam_to_world[:3, 3]
    rays = rays_cam @ rot.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(rays > 0, (ROOM_MAX - origin) / rays, (ROOM_MIN - origin) / rays)
    t_axes[~np.isfinite(t_axes)] = np.inf
    axis = np.argmin(t_axes, axis=-1)
    t_hit = np.take_along_axis(t_axes, axis[..., None], axis=-1)[..., 0]
    sign = np.sign(np.take_along_axis(rays, axis[..., None], axis=-1)[..., 0])
    normal_w = np.zeros(rays.shape)
    np.put_along_axis(normal_w, axis[..., None], -sign[..., None], axis=-1)
    plane = (1 + 2 * axis + (sign > 0)).astype(np.int32)
    oc = origin - BALL_CENTRE
    b = 2 * rays @ oc
    a = np.sum(rays * rays, axis=-1)
    disc = b * b - 4 * a * (oc @ oc - BALL_RADIUS**2)
    t_ball = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    on_ball = (t_ball > 0) & (t_ball < t_hit)
    t_hit = np.where(on_ball, t_ball, t_hit)
    hit = origin + rays * t_hit[..., None]
    ball_n = (hit - BALL_CENTRE) / BALL_RADIUS
    normal_w = np.where(on_ball[..., None], ball_n, normal_w)
    plane[on_ball] = 0
    return t_hit.astype(np.float32), (normal_w @ rot).astype(np.float32), plane


def room_trajectory(num_frames: int) -> list[np.ndarray]:
    """Camera poses on a circle, turning a full revolution, looking slightly down."""
    poses = []
    for k in range(num_frames):
        yaw = 2 * np.pi * k / num_frames
        eye = np.array([0.4 * np.cos(yaw), 0.1, 0.25 + 0.4 * np.sin(yaw)])
        target = eye + np.array([np.sin(yaw), 0.45, np.cos(yaw)])
        poses.append(look_at(eye, target))
    return poses


def room_reference_mesh() -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(*(ROOM_MAX - ROOM_MIN))
    box.translate(ROOM_MIN)
    ball = o3d.geometry.TriangleMesh.create_sphere(BALL_RADIUS, resolution=200)
    ball.translate(BALL_CENTRE)
    return box + ball


def room_frames(num_frames: int, width: int, height: int):
    K = intrinsics_matrix(0.75 * width, 0.75 * width, (width - 1) / 2, (height - 1) / 2)
    frames = []
    for pose in room_trajectory(num_frames):
        depth, normal, plane = render_room(K, pose, width, height)
        frames.append({"depth": depth, "normal": normal, "plane": plane, "pose": pose, "K": K})
    return frames


def room_color(normal: np.ndarray, plane: np.ndarray) -> np.ndarray:
    shade = (128 + 100 * normal[..., 2:3] * -1).clip(0, 255)
    tint = np.array([[1, 1, 1], [1, .6, .6], [.6, 1, .6], [.6, .6, 1], [1, 1, .6], [1, .6, 1], [.6, 1, 1]])
    return (shade * tint[plane]).astype(np.uint8)


def room_plane_params(frame) -> np.ndarray:
    """(P, 4) rows (n, d), n . X = d in the camera frame, of the room frame's plane ids 1..P (exact normals)."""
    K, depth, plane, normal = frame["K"], frame["depth"], frame["plane"], frame["normal"]
    v, u = np.mgrid[:depth.shape[0], :depth.shape[1]]
    points = np.dstack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth])
    rows = np.zeros((int(plane.max(initial=0)), 4))
    for pid in range(1, len(rows) + 1):
        at = (plane == pid) & (depth > 0)
        if at.any():
            n = normal[at].mean(axis=0)
            n /= np.linalg.norm(n)
            rows[pid - 1] = [*n, float(np.mean(points[at] @ n))]
    return rows


def write_room_shard(path, num_frames=12, width=160, height=120, invalid_pose_at=(), with_cnm=False):
    """A shard of the analytic room; returns the frames written (with exact depth)."""
    frames = room_frames(num_frames, width, height)
    with ShardWriter(path, scan=path.stem, dataset="synthetic", width=width, height=height,
                     color_encoding="raw", with_cnm=with_cnm, cnm_config={"source": "analytic"}) as writer:
        for i, fr in enumerate(frames):
            pose = np.full((4, 4), np.nan) if i in invalid_pose_at else fr["pose"]
            extra = {}
            if with_cnm:
                coverage = float((fr["plane"] > 0).mean())
                extra = {"normal": fr["normal"], "cnm": fr["normal"], "plane": fr["plane"],
                         "plane_params": room_plane_params(fr), "stats": {"planar_coverage": coverage}}
            writer.add_frame(frame_id=10 * i, depth=fr["depth"], K=fr["K"], cam_to_world=pose,
                             color=room_color(fr["normal"], fr["plane"]), **extra)
    return frames


def world_points(frames, stride: int = 3) -> np.ndarray:
    pts = []
    for fr in frames:
        cam = backproject(fr["depth"], fr["K"])[::stride, ::stride].reshape(-1, 3)
        cam = cam[cam[:, 2] > 0]
        pts.append(cam @ fr["pose"][:3, :3].T + fr["pose"][:3, 3])
    return np.concatenate(pts)


@pytest.fixture(scope="module")
def room():
    return room_frames(12, 200, 150)


def fuse(frames, config, weights=None, depths=None):
    volume = TsdfVolume(config)
    for i, fr in enumerate(frames):
        depth = fr["depth"] if depths is None else depths[i]
        volume.integrate(depth, fr["K"], fr["pose"], weight=None if weights is None else weights[i])
    return volume.extract_mesh()


def test_renderer_is_exact():
    K = intrinsics_matrix(100, 100, 49.5, 39.5)
    depth, normal, plane = render_room(K, np.eye(4), 100, 80)
    # Pixel (40, 50) looks along (0.005, 0.005, 1) at the wall z = 2.5 (plane id 1 + 2 * 2 + 1 = 6).
    assert depth[40, 50] == pytest.approx(2.5, abs=1e-6)
    assert plane[40, 50] == 6 and normal[40, 50].tolist() == [0.0, 0.0, -1.0]
    cam_pts = backproject(depth, K)
    assert np.all(np.sum(cam_pts * normal, axis=-1) < 0)
    assert np.allclose(np.linalg.norm(normal, axis=-1), 1, atol=1e-5)


def test_fused_ground_truth_within_millimetres_of_true_surfaces(room):
    # 2 cm voxels keep this test fast; the synthetic-sequence test below checks 1 cm voxels.
    mesh = fuse(room, FusionConfig(voxel_size=0.02, with_color=False))
    result = chamfer_distance(mesh, room_reference_mesh(), world_points(room), num_samples=50_000)
    assert result["accuracy"] < 0.003
    assert result["completeness"] < 0.005
    assert result["chamfer"] < 0.004


def test_open3d_backend_matches_own_integrator(room):
    ours = fuse(room, FusionConfig(voxel_size=0.02, with_color=False))
    theirs = fuse(room, FusionConfig(voxel_size=0.02, with_color=False, backend="open3d"))
    d = point_to_mesh_distance(sample_mesh_points(ours, 50_000), theirs)
    assert np.median(d) < 0.0015
    assert abs(len(ours.vertices) - len(theirs.vertices)) < 0.05 * len(theirs.vertices)


def test_occlusion_weights_suppress_corrupted_region(room):
    # A phantom surface: a quarter of every view pulled 25 % towards the camera, flagged with P = 1.
    depths, probs = [], []
    for fr in room:
        d = fr["depth"].copy()
        h, w = d.shape
        region = (slice(h // 4, h // 2), slice(w // 3, w // 3 + w // 4))
        d[region] *= 0.75
        p = np.zeros((h, w), np.float32)
        p[region] = 1.0
        depths.append(d)
        probs.append(p)
    cfg = FusionConfig(voxel_size=0.02, with_color=False)
    reference, truth_points = room_reference_mesh(), world_points(room)
    plain = chamfer_distance(fuse(room, cfg, depths=depths), reference, truth_points, num_samples=50_000)
    weights = [occlusion_weights(p, "prob") for p in probs]
    weighted = chamfer_distance(fuse(room, cfg, weights=weights, depths=depths), reference, truth_points,
                                num_samples=50_000)
    # Measured: 61 mm without weights, 1.3 mm with them (12 views, 2 cm voxels).
    assert plain["accuracy"] > 0.01
    assert weighted["accuracy"] < 0.002
    assert weighted["accuracy"] < plain["accuracy"] / 3


def test_fractional_weights_move_the_surface_to_the_weighted_mean():
    # Two fronto-parallel walls seen from the same pose: depth 1.0 with weight 1, depth 1.06 with weight 0.5.
    # Inside the truncation band of both, the zero crossing of the weighted TSDF average is at
    # (1 * 1.0 + 0.5 * 1.06) / 1.5 = 1.02 m.
    K = intrinsics_matrix(60, 60, 31.5, 23.5)
    cfg = FusionConfig(voxel_size=0.01, trunc=0.08, with_color=False)
    volume = TsdfVolume(cfg)
    volume.integrate(np.full((48, 64), 1.0, np.float32), K, np.eye(4), weight=np.ones((48, 64), np.float32))
    volume.integrate(np.full((48, 64), 1.06, np.float32), K, np.eye(4), weight=np.full((48, 64), 0.5, np.float32))
    verts = np.asarray(volume.extract_mesh().vertices)
    central = verts[(np.abs(verts[:, 0]) < 0.2) & (np.abs(verts[:, 1]) < 0.15)]
    assert len(central) > 100
    assert np.allclose(central[:, 2], 1.02, atol=2e-4)
    # One frame of weight 0.4 stays below the default meshing threshold of 0.5: nothing is extracted.
    faint = TsdfVolume(cfg)
    faint.integrate(np.full((48, 64), 1.0, np.float32), K, np.eye(4), weight=np.full((48, 64), 0.4, np.float32))
    assert len(faint.extract_mesh().triangles) == 0


def test_occlusion_weights_modes():
    prob = np.array([[0.0, 0.25], [0.5, 1.0]], np.float32)
    assert np.allclose(occlusion_weights(prob, "prob"), [[1.0, 0.75], [0.5, 0.0]])
    assert np.array_equal(occlusion_weights(prob, "mask", 0.3), [[1.0, 1.0], [0.0, 0.0]])
    assert occlusion_weights(prob, "none") is None
    with pytest.raises(InputError, match="weight mode"):
        occlusion_weights(prob, "soft")
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        occlusion_weights(prob + 1, "prob")


def test_integrate_rejects_bad_input():
    volume = TsdfVolume(FusionConfig(with_color=False))
    K = intrinsics_matrix(60, 60, 31.5, 23.5)
    depth = np.ones((48, 64), np.float32)
    with pytest.raises(InputError, match="not finite"):
        volume.integrate(depth, K, np.full((4, 4), np.nan))
    with pytest.raises(InputError, match="not a rigid transform"):
        volume.integrate(depth, K, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match=r"expected shape \(48, 64\)"):
        volume.integrate(depth, K, np.eye(4), weight=np.ones((4, 4), np.float32))
    with pytest.raises(InputError, match="0/1 masks"):
        TsdfVolume(FusionConfig(backend="open3d", with_color=False)).integrate(
            depth, K, np.eye(4), weight=np.full((48, 64), 0.5, np.float32))
    with pytest.raises(InputError, match="voxel_size"):
        FusionConfig(voxel_size=0)
    with pytest.raises(InputError, match="backend"):
        FusionConfig(backend="cuda-magic")
    with pytest.raises(InputError, match="at most block_resolution voxels"):
        FusionConfig(voxel_size=0.01, trunc=0.2)


@pytest.mark.parametrize("backend", ["torch", "open3d"])
def test_fuse_shard_skips_invalid_poses_and_colours_the_mesh(tmp_path, backend):
    frames = write_room_shard(tmp_path / "room.h5", num_frames=8, invalid_pose_at=(3,))
    result = fuse_shard(tmp_path / "room.h5", FusionConfig(voxel_size=0.03, backend=backend))
    assert (result.frames_fused, result.frames_invalid_pose) == (7, 1)
    assert result.mesh.has_vertex_colors()
    assert 0.05 < np.asarray(result.mesh.vertex_colors).mean() < 0.95
    acc = point_to_mesh_distance(sample_mesh_points(result.mesh, 20_000), room_reference_mesh())
    assert np.median(acc) < 0.01 and len(frames) == 8


def write_predictions(path, frames, scan, probs, K, cam_to_world, depth_scale=1.0):
    """A complete predictions file (the layout of cnmprep.formats.predictions, as ``cnmnet infer`` writes it)."""
    with h5py.File(path, "w") as f:
        f.attrs.update({"format": PREDICTIONS_FORMAT, "format_version": PREDICTIONS_VERSION, "complete": True})
        f["depth"] = np.stack([fr["depth"] * depth_scale for fr in frames]).astype(np.float32)
        f["occlusion"] = np.stack(probs).astype(np.float32)
        f["ref"] = np.arange(len(frames), dtype=np.int64) * 10
        f["scan"] = np.array([scan] * len(frames), dtype=h5py.string_dtype())
        f["K"] = np.stack(K).astype(np.float32)
        f["cam_to_world"] = np.stack(cam_to_world)


def test_cli_fuse_ground_truth_writes_ply_and_resumes(tmp_path):
    from cnmprep.cli.fuse import command

    write_room_shard(tmp_path / "room.h5", num_frames=6)
    out = tmp_path / "mesh.ply"
    runner = CliRunner()
    res = runner.invoke(command, [str(tmp_path / "room.h5"), "-o", str(out), "--voxel", "0.04"])
    assert res.exit_code == 0, res.output
    mesh = o3d.io.read_triangle_mesh(str(out))
    assert len(mesh.triangles) > 1000
    summary = json.loads((tmp_path / "mesh.ply.json").read_text())
    assert summary["frames_fused"] == 6 and summary["config"]["voxel_size"] == 0.04
    stamp = out.stat().st_mtime_ns
    res = runner.invoke(command, [str(tmp_path / "room.h5"), "-o", str(out), "--voxel", "0.04", "--threads", "1"])
    assert res.exit_code == 0 and "exists" in res.output and out.stat().st_mtime_ns == stamp
    res = runner.invoke(command, [str(tmp_path / "room.h5"), "-o", str(out), "--voxel", "0.05"])
    assert res.exit_code == 1 and "other settings" in res.output and out.stat().st_mtime_ns == stamp
    res = runner.invoke(command, [str(tmp_path / "room.h5"), "-o", str(out), "--voxel", "0.04", "--overwrite"])
    assert res.exit_code == 0 and out.stat().st_mtime_ns != stamp
    res = runner.invoke(command, [str(tmp_path / "missing.h5"), "-o", str(tmp_path / "m.ply")])
    assert res.exit_code == 1 and "shard file not found" in res.output
    res = runner.invoke(command, [str(tmp_path / "room.h5"), "-o", str(tmp_path / "m.ply"), "--voxel", "-1"])
    assert res.exit_code == 2


def test_fuse_predictions_and_cnmnet_cli(tmp_path):
    from cnmnet.cli.fuse import command

    shard_dir = tmp_path / "shards"
    frames = write_room_shard(shard_dir / "room.h5", num_frames=6, width=160, height=120)
    # Predictions at half the shard size, rendered exactly with the shard's intrinsics scaled to 80x60.
    half = []
    for fr in frames:
        depth, _, _ = render_room(scale_intrinsics(fr["K"], (160, 120), (80, 60)), fr["pose"], 80, 60)
        half.append({"depth": depth})
    probs = [np.zeros((60, 80), np.float32) for _ in half]
    Ks = [scale_intrinsics(fr["K"], (160, 120), (80, 60)) for fr in frames]
    poses = [fr["pose"] for fr in frames]
    write_predictions(tmp_path / "pred.h5", half, "room", probs, Ks, poses)
    result = fuse_predictions(tmp_path / "pred.h5", shard_dir, FusionConfig(voxel_size=0.04), weights="prob")
    assert result.frames_fused == 6
    acc = point_to_mesh_distance(sample_mesh_points(result.mesh, 20_000), room_reference_mesh())
    assert np.median(acc) < 0.01
    out = tmp_path / "pred_mesh.ply"
    res = CliRunner().invoke(command, ["--pred", str(tmp_path / "pred.h5"), "--shards", str(shard_dir),
                                       "-o", str(out), "--voxel", "0.04", "--weights", "mask",
                                       "--prob-threshold", "0.5"])
    assert res.exit_code == 0, res.output
    assert len(o3d.io.read_triangle_mesh(str(out)).triangles) > 500
    assert json.loads((tmp_path / "pred_mesh.ply.json").read_text())["weights"] == "mask"
    # A checkpoint without a trained RefineNet writes an all-NaN occlusion map: only weights "none" fuse.
    write_predictions(tmp_path / "unrefined.h5", half, "room", [np.full((60, 80), np.nan, np.float32)] * 6, Ks, poses)
    with pytest.raises(DatasetError, match="lacks"):
        fuse_predictions(tmp_path / "unrefined.h5", shard_dir, FusionConfig(voxel_size=0.04), weights="prob")
    assert fuse_predictions(tmp_path / "unrefined.h5", shard_dir, FusionConfig(voxel_size=0.04),
                            weights="none").frames_fused == 6
    with h5py.File(tmp_path / "two.h5", "w") as f:
        f["depth"] = np.zeros((2, 4, 4), np.float32)
        f["ref"] = np.array([0, 10])
        f["scan"] = np.array(["room", "other"], dtype=h5py.string_dtype())
    res = CliRunner().invoke(command, ["--pred", str(tmp_path / "two.h5"), "--shards", str(shard_dir),
                                       "-o", str(tmp_path / "two.ply")])
    assert res.exit_code == 2 and "--scan (other, room)" in res.output
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f["depth"] = np.zeros((1, 4, 4), np.float32)
    with pytest.raises(DatasetError, match="not a complete cnmnet-predictions file"):
        fuse_predictions(tmp_path / "bad.h5", shard_dir)
    res = CliRunner().invoke(command, ["--pred", str(tmp_path / "bad.h5"), "--shards", str(shard_dir),
                                       "-o", str(tmp_path / "x.ply")])
    assert res.exit_code == 1 and "bad.h5" in res.output


def test_fused_synthetic_sequence_lies_on_the_scene_mesh():
    from cnmprep.synth import SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=1, num_frames=12, width=240, height=180, noise=False))
    volume = TsdfVolume(FusionConfig(voxel_size=0.01, with_color=False))
    truth = []
    for fr in seq.frames:
        volume.integrate(fr.depth_gt, seq.K, fr.true_cam_to_world)
        truth.append(world_points([{"depth": fr.depth_gt, "K": seq.K, "pose": fr.true_cam_to_world}]))
    truth_points = np.concatenate(truth)
    scene = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(seq.room.vertices.astype(np.float64)),
                                      o3d.utility.Vector3iVector(seq.room.faces.astype(np.int32)))
    result = chamfer_distance(volume.extract_mesh(), scene, truth_points, num_samples=100_000)
    # Measured: 0.3 mm and 0.1 mm (exact depth, mostly planar scene).
    assert result["accuracy"] < 0.002 and result["completeness"] < 0.003


def test_open3d_voxel_layout_assumed_by_the_integrator():
    # The torch integrator computes voxel positions and buffer rows itself; Open3D's own answer must agree.
    import open3d.core as o3c

    volume = TsdfVolume(FusionConfig(voxel_size=0.05, with_color=False))
    keys = o3c.Tensor(np.array([[0, 0, 0], [-2, 1, 3], [5, -4, 0]], np.int32))
    volume.grid.hashmap().activate(keys)
    buf, _ = volume.grid.hashmap().find(keys)
    coords, flat = volume.grid.voxel_coordinates_and_flattened_indices(buf)
    res = 8
    z, y, x = np.meshgrid(np.arange(res), np.arange(res), np.arange(res), indexing="ij")
    offsets = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    expect_coords = ((keys.numpy()[:, None, :] * res + offsets[None]) * 0.05).reshape(-1, 3)
    expect_flat = (buf.numpy().astype(np.int64)[:, None] * res**3 + np.arange(res**3)).ravel()
    assert np.allclose(coords.numpy(), expect_coords, atol=1e-5)
    assert np.array_equal(flat.numpy(), expect_flat)


@pytest.mark.real_data
def test_real_sevenscenes_fusion_checks_poses(sevenscenes_seq, tmp_path):
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
    from cnmprep.formats.reader import open_shard

    convert_scan(ScanTask(source=str(sevenscenes_seq), dataset="7scenes", scan="rk", out_dir=str(tmp_path),
                          config=ConvertConfig(size=(320, 240), every=5)))
    with open_shard(tmp_path / "rk.h5") as shard:
        frames = [shard.read(i, fields=("depth",)) for i in range(len(shard))]
    assert len(frames) == 10
    volume = TsdfVolume(FusionConfig(voxel_size=0.02, with_color=False))
    for fr in frames[:-1]:
        volume.integrate(fr["depth"], fr["K"], fr["pose"])
    mesh = volume.extract_mesh()
    last = frames[-1]
    on_mesh = point_to_mesh_distance(world_points([last]), mesh)
    shifted = dict(last, pose=last["pose"] @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.05], [0, 0, 0, 1.0]]))
    off_mesh = point_to_mesh_distance(world_points([shifted]), mesh)
    # The held-out frame's depth lands on the surface fused from the others; a 5 cm error along its view
    # axis shows. Measured medians: 9.9 mm (sensor noise at 2-3 m, 2 cm voxels) and 38 mm.
    assert np.median(on_mesh) < 0.015
    assert np.median(off_mesh) > 0.03 and np.median(off_mesh) > 3 * np.median(on_mesh)


def test_write_mesh_uses_the_project_temporary_names_and_clears_stale_ones(tmp_path):
    import socket

    from cnmprep.files import stale_temporaries

    write_room_shard(tmp_path / "room.h5", num_frames=4)
    out = tmp_path / "mesh.ply"
    stale = out.with_name(f".{out.name}.{socket.gethostname()}.999999999.tmp.ply")  # a pid no process has
    stale.write_bytes(b"left by a killed run")
    assert stale_temporaries(out) == [stale]
    write_mesh(fuse_shard(tmp_path / "room.h5", FusionConfig(voxel_size=0.05)), out)
    assert out.is_file() and not stale.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.ply", "mesh.ply.json", "room.h5"]


def test_integrators_by_name_share_the_protocol():
    from cnmprep.fusion import BACKENDS, INTEGRATORS, Open3DIntegrator, TorchIntegrator, make_integrator

    assert BACKENDS == tuple(INTEGRATORS) == ("torch", "open3d")
    assert isinstance(make_integrator("torch"), TorchIntegrator)
    assert isinstance(make_integrator("open3d"), Open3DIntegrator)
    assert make_integrator("torch").fractional_weights and not make_integrator("open3d").fractional_weights
    with pytest.raises(InputError, match="backend must be one of"):
        make_integrator("cuda-magic")
