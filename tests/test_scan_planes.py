"""Scan-scope planes (``build-cnm --plane-scope scan``) on analytic scenes: one id per physical plane in every
frame, the exact plane equations in the shard's plane table, determinism, frames without a pose, and the
plane table's round trip through the shard format."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.errors import InputError, ShardError
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes
from cnmprep.geometry.planes.table import ScanPlaneTable
from cnmprep.synth.sequence import look_at

W, H = 160, 120
K = intrinsics_matrix(146.25, 146.25, 80.0, 60.0)  # 7-Scenes' camera at 160 x 120
ROOM = np.array([4.0, 3.5, 2.6])
# the six planes of the box room [0, 4] x [0, 3.5] x [0, 2.6] as world rows n . X + d = 0, n into the room
ROOM_PLANES = np.array([[1, 0, 0, 0], [-1, 0, 0, 4.0], [0, 1, 0, 0], [0, -1, 0, 3.5], [0, 0, 1, 0],
                        [0, 0, -1, 2.6]], dtype=np.float64)


def box_room_depth(cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact z depth (H, W) float32 and the index 0..5 of the wall each pixel sees, inside the box room."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rays = rays @ cam_to_world[:3, :3].T
    origin = cam_to_world[:3, 3]
    denom = rays @ ROOM_PLANES[:, :3].T  # (H, W, 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(ROOM_PLANES[:, :3] @ origin + ROOM_PLANES[:, 3]) / denom
    t[~(t > 0)] = np.inf
    return t.min(axis=-1).astype(np.float32), t.argmin(axis=-1)


def box_room_poses(num: int) -> np.ndarray:
    """A camera moving through the room centre while turning (a full turn), looking down at the floor and up
    at the ceiling in turn, so that every wall, the floor and the ceiling are seen."""
    poses = []
    for i in range(num):
        a = 2 * np.pi * i / num
        eye = np.array([2.0 + 0.4 * np.cos(a), 1.75 + 0.3 * np.sin(a), 1.3 + 0.1 * np.sin(2 * a)])
        pitch = 0.5 * np.sin(a)  # looks up at the ceiling for half the turn, down at the floor for the other
        target = eye + np.array([np.cos(a * 1.5), np.sin(a * 1.5), np.tan(pitch)])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def write_box_room(path, poses: np.ndarray, invalid: tuple[int, ...] = ()):
    with ShardWriter(path, scan=path.stem, dataset="synthetic", width=W, height=H) as writer:
        for i, pose in enumerate(poses):
            depth, _ = box_room_depth(pose)
            recorded = np.full((4, 4), np.nan) if i in invalid else pose
            writer.add_frame(frame_id=i, depth=depth, K=K, cam_to_world=recorded,
                             color_jpeg=encode_jpeg(np.full((H, W, 3), 128, np.uint8)), timestamp=i / 30)
    return path


@pytest.fixture(scope="module")
def box_room(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("box_room")
    poses = box_room_poses(40)
    src = write_box_room(tmp / "in" / "boxroom.h5", poses)
    record = build_cnm_shard(CnmTask(source=str(src), scan="boxroom", out_dir=str(tmp / "out"),
                                     config=CnmConfig(plane_scope="scan")))
    return poses, src, record, tmp


def test_box_room_keeps_six_plane_ids_with_exact_equations(box_room):
    poses, _, record, _ = box_room
    with open_shard(record["file"]) as shard:
        assert shard.plane_scope == "scan" and shard.format_version == 3
        planes = shard.planes
        assert planes.shape == (6, 4) and record["scan_planes"] == 6
        # every scan plane is one of the room's planes, to a millimetre and a hundredth of a degree
        match = {}
        for pid, row in enumerate(planes, start=1):
            k = int(np.argmax(ROOM_PLANES[:, :3] @ row[:3]))
            assert np.degrees(np.arccos(min(1.0, ROOM_PLANES[k, :3] @ row[:3]))) < 0.01
            assert abs(row[3] - ROOM_PLANES[k, 3]) < 1e-3
            match[pid] = k
        assert sorted(match.values()) == list(range(6))
        seen_in = {pid: set() for pid in match}
        depth_of = {}
        for i in range(len(shard)):
            fr = shard.read(i, fields=["plane", "depth"])
            depth_of[i] = fr["depth"]
            assert (fr["plane"] > 0).mean() >= 0.9  # all planar but for corners (normals smeared there)
            _, wall = box_room_depth(poses[i])
            for pid in np.unique(fr["plane"]):
                if pid == 0:
                    continue
                on = fr["plane"] == pid
                # the same id is the same wall in every frame, but for pixels at a corner that lie within the
                # noise threshold of both planes
                wrong = on & (wall != match[pid])
                assert wrong.sum() <= 0.05 * on.sum()
                v, u = np.nonzero(wrong)
                z = depth_of[i][wrong].astype(np.float64)
                world = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1) @ poses[i][:3, :3].T
                world += poses[i][:3, 3]
                assert np.all(np.abs(world @ planes[pid - 1, :3] + planes[pid - 1, 3]) <= 3 * 1.425e-3 * z**2 + 0.006)
                seen_in[pid].add(i)
            # plane_params are the scan planes in the camera frame (n . X = d, d < 0)
            expected = ScanPlaneTable(planes=planes, area_m2=np.zeros(6), pixels=np.zeros(6, np.int64)).in_camera(
                poses[i])
            top = int(fr["plane"].max())
            np.testing.assert_allclose(fr["plane_params"], expected[:top], atol=1e-5)
        assert all(len(frames) >= 3 for frames in seen_in.values())
        for pid, frames in enumerate(shard.plane_frames, start=1):
            assert set(frames.tolist()) == seen_in[pid]
        # areas: what the camera saw of each wall, at most the wall's area (floor 4 x 3.5 = 14 m^2)
        assert np.all(shard.plane_area > 0.5) and np.all(shard.plane_area <= 14.0 * 1.2)


def test_boundary_growth_labels_the_corners_band_with_the_right_walls(box_room):
    """The rendering's normal gate leaves the pixels along the room's edges unlabelled (their normals' windows
    straddle the corner); the growth (``grow_px``, on by default) gives them to their own wall."""
    poses, src, record, tmp = box_room
    off = build_cnm_shard(CnmTask(source=str(src), scan="boxroom", out_dir=str(tmp / "no_growth"),
                                  config=CnmConfig(plane_scope="scan", scan_planes=ScanPlaneConfig(grow_px=0))))
    assert ScanPlaneConfig().grow_px > 0
    with open_shard(record["file"]) as grown, open_shard(off["file"]) as plain:
        planes = grown.planes
        gained = elsewhere = 0
        for i in range(len(grown)):
            frame = grown.read(i, fields=["plane", "depth"])
            labels, before = frame["plane"], plain.read(i, fields=["plane"])["plane"]
            np.testing.assert_array_equal(labels[before > 0], before[before > 0])  # only unlabelled pixels change
            new = (labels > 0) & (before == 0)
            _, wall = box_room_depth(poses[i])
            own = np.full(int(labels.max()) + 1, -1)
            for pid in np.unique(labels[labels > 0]):
                own[pid] = np.argmax(np.bincount(wall[labels == pid]))
            # a grown pixel is on its plane's wall, or within the noise threshold of that plane (a corner's pixels
            # lie within it of both walls; one-pixel wedges along the image's border)
            other = new & (own[labels] != wall)
            v, u = np.nonzero(other)
            z = frame["depth"][other].astype(np.float64)
            world = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1) @ poses[i][:3, :3].T
            world += poses[i][:3, 3]
            rows = planes[labels[other] - 1]
            assert np.all(np.abs(np.sum(world * rows[:, :3], axis=1) + rows[:, 3]) <= 3 * 1.425e-3 * z**2 + 0.005)
            gained += int(new.sum())
            elsewhere += int(other.sum())
            assert (labels > 0).mean() >= 0.99
        assert gained > 0.002 * len(grown) * W * H and elsewhere <= 0.05 * gained


def test_speck_fill_takes_back_the_specks_correlated_noise_leaves_in_the_walls(tmp_path):
    """With a real sensor's noise (correlated over pixels, :data:`CORRELATED_KINECT_NOISE`) the local normals of a
    wall tilt past the rendering's normal gate in specks; the fill (``fill_specks_px``, on by default) gives the
    specks one plane encloses back to it where their points are its inliers, and nothing else changes."""
    from cnmprep.qa.plane_measures import write_sequence_shard
    from cnmprep.synth.sequence import CORRELATED_KINECT_NOISE, SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=3, num_frames=8, width=320, height=240, step_scale=4.0,
                                        **CORRELATED_KINECT_NOISE))
    src = write_sequence_shard(seq, tmp_path / "in" / "room.h5")
    assert ScanPlaneConfig().fill_specks_px > 0
    records = {fill: build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / f"fill{fill}"),
                                             config=CnmConfig(plane_scope="scan",
                                                              scan_planes=ScanPlaneConfig(fill_specks_px=fill))))
               for fill in (0, 400)}
    with open_shard(records[400]["file"]) as filled, open_shard(records[0]["file"]) as plain:
        np.testing.assert_array_equal(filled.planes, plain.planes)
        gained = wrong = 0
        for i in range(len(filled)):
            labels, before = filled.read(i, fields=["plane"])["plane"], plain.read(i, fields=["plane"])["plane"]
            np.testing.assert_array_equal(labels[before > 0], before[before > 0])
            new = (labels > 0) & (before == 0)
            truth = seq.frames[i].plane_id
            own = np.zeros(int(labels.max()) + 1, dtype=np.int64)  # the GT plane each scan plane mostly covers
            for pid in np.unique(labels[labels > 0]):
                own[pid] = np.argmax(np.bincount(truth[labels == pid]))
            gained += int(new.sum())
            wrong += int((new & (own[labels] != truth)).sum())
        assert gained > 0.001 * len(filled) * 320 * 240 and wrong <= 0.01 * gained, (gained, wrong)


def test_sensor_holes_take_the_wall_their_rays_meet(tmp_path):
    """Holes in the depth that no single plane encloses (here on the image border, where the frames' own hole
    filling stops) take the scan plane their nearest measured pixel shows, where the pixel's ray meets it
    (``hole_reach_px``, on by default): the wall the camera sees there; with the fill off they stay unlabelled."""
    poses = box_room_poses(12)
    rng = np.random.default_rng(4)
    holes = []
    with ShardWriter(tmp_path / "in" / "holes.h5", scan="holes", dataset="synthetic", width=W, height=H) as writer:
        for i, pose in enumerate(poses):
            depth, _ = box_room_depth(pose)
            hole = np.zeros((H, W), dtype=bool)
            for row in rng.integers(8, H - 14, size=3):  # 6 x 4 px holes on the left and the right border
                hole[row:row + 6, :4] = hole[row + 3:row + 9, -4:] = True
            depth[hole] = 0.0
            holes.append(hole)
            writer.add_frame(frame_id=i, depth=depth, K=K, cam_to_world=pose,
                             color_jpeg=encode_jpeg(np.full((H, W, 3), 128, np.uint8)), timestamp=i / 30)
    assert ScanPlaneConfig().hole_reach_px == 16  # 4 px at 160 x 120
    labelled = {}
    for reach in (16, 0):
        record = build_cnm_shard(CnmTask(source=str(tmp_path / "in" / "holes.h5"), scan="holes",
                                         out_dir=str(tmp_path / f"reach{reach}"),
                                         config=CnmConfig(plane_scope="scan",
                                                          scan_planes=ScanPlaneConfig(hole_reach_px=reach))))
        with open_shard(record["file"]) as shard:
            planes = shard.planes
            wall_of = np.array([int(np.argmax(ROOM_PLANES[:, :3] @ row[:3])) for row in planes])
            right = total = filled = 0
            for i in range(len(shard)):
                fr = shard.read(i, fields=["plane", "cnm"])
                _, wall = box_room_depth(poses[i])
                on = holes[i] & (fr["plane"] > 0)
                filled += int(on.sum())
                total += int(holes[i].sum())
                right += int((wall_of[fr["plane"][on] - 1] == wall[on]).sum())
                # the CNM of a filled hole is its plane's normal, in the camera frame, facing the camera
                expected = (poses[i][:3, :3].T @ planes[fr["plane"][on] - 1, :3].T).T  # n into the room
                np.testing.assert_allclose(fr["cnm"][on], expected, atol=2e-3)
        labelled[reach] = (filled, right, total)
    filled, right, total = labelled[16]
    assert filled >= 0.9 * total and right >= 0.97 * filled, labelled
    assert labelled[0][0] <= 0.02 * total, labelled


def test_boundary_growth_settings_are_checked():
    for field, value in (("grow_px", -1), ("grow_px", True), ("grow_px", 1.5), ("grow_angle_deg", 0.0),
                         ("grow_angle_deg", 95.0), ("grow_front_sigmas", float("nan")), ("fill_specks_px", -2),
                         ("fill_specks_px", 3.0), ("hole_reach_px", -1), ("hole_reach_px", 2.5), ("speck_min_px", -3),
                         ("curved_patch_agreement", 1.5),
                         ("curved_patch_agreement", float("nan"))):
        with pytest.raises(InputError, match=field):
            ScanPlaneConfig(**{field: value})
    assert ScanPlaneConfig(grow_px=0, grow_front_sigmas=-1.0).grow_px == 0  # off, and no front bound


def test_scan_scope_is_deterministic_and_cnm_uses_scan_normals(box_room):
    poses, src, record, tmp = box_room
    again = build_cnm_shard(CnmTask(source=str(src), scan="boxroom", out_dir=str(tmp / "again"),
                                    config=CnmConfig(plane_scope="scan")))
    with h5py.File(record["file"], "r") as a, h5py.File(again["file"], "r") as b:
        for name in ("planes", "plane_area", "plane"):
            np.testing.assert_array_equal(a[name][:], b[name][:])
        assert a["plane"].dtype == np.uint16
    with open_shard(record["file"]) as shard:
        fr = shard.read(5, fields=["cnm", "plane"])
        for pid in np.unique(fr["plane"])[1:]:
            n_world = shard.planes[pid - 1, :3]
            n_cam = poses[5][:3, :3].T @ n_world
            cnm = fr["cnm"][fr["plane"] == pid]
            assert np.all(np.abs(cnm @ n_cam) > 1 - 1e-6)


def test_frames_without_pose_fall_back_to_their_own_planes(tmp_path):
    poses = box_room_poses(8)
    src = write_box_room(tmp_path / "in" / "lost.h5", poses, invalid=(3,))
    record = build_cnm_shard(CnmTask(source=str(src), scan="lost", out_dir=str(tmp_path / "out"),
                                     config=CnmConfig(plane_scope="scan")))
    assert record["plane_fallback_frames"] == 1 and record["invalid_poses"] == 1
    with open_shard(record["file"]) as shard:
        assert shard.stats["plane_fallback"].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]
        own = shard.read(3, fields=["plane"])["plane"]
        ids = np.unique(own)[1:]
        assert len(ids) >= 1 and np.all(ids > record["scan_planes"])
        assert np.all(np.isnan(shard.planes[ids - 1]))
        assert all(shard.plane_frames[i - 1].tolist() == [3] for i in ids)
        assert np.all(np.isfinite(shard.planes[:record["scan_planes"]]))


def test_plane_table_round_trip_and_checks(tmp_path):
    path = tmp_path / "t.h5"
    table = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, -4.0], [np.nan] * 4])
    plane = np.zeros((8, 8), np.uint16)
    plane[:4] = 1
    plane[4:, :4] = 3
    with ShardWriter(path, scan="t", dataset="synthetic", width=8, height=8, with_cnm=True, cnm_config={"t": 1},
                     plane_scope="scan") as w:
        w.add_frame(frame_id=7, depth=np.ones((8, 8)), K=intrinsics_matrix(8, 8, 4, 4), cam_to_world=np.eye(4),
                    color=np.zeros((8, 8, 3), np.uint8), normal=np.dstack([np.zeros((8, 8, 2)), -np.ones((8, 8))]),
                    plane=plane, plane_params=np.zeros((3, 4)), plane_normals=np.zeros((3, 3)))
        w.set_plane_table(table, np.array([2.5, 1.0, np.nan]), [np.array([7]), np.array([7]), np.array([7])])
    with open_shard(path) as shard:
        np.testing.assert_array_equal(shard.planes, table)
        assert shard.plane_area[:2].tolist() == [2.5, 1.0] and [f.tolist() for f in shard.plane_frames] == [[7]] * 3
        assert shard.read(0, fields=["plane"])["plane"].max() == 3
    with h5py.File(path, "r") as f:  # visible to any HDF5 tool
        assert f["planes"].shape == (3, 4) and f["planes"].dtype == np.float64 and f.attrs["plane_scope"] == "scan"
    with pytest.raises(ShardError, match="plane table"):
        with ShardWriter(tmp_path / "u.h5", scan="u", dataset="synthetic", width=8, height=8, with_cnm=True,
                         plane_scope="scan") as w:
            w.add_frame(frame_id=0, depth=np.ones((8, 8)), K=intrinsics_matrix(8, 8, 4, 4), cam_to_world=np.eye(4),
                        color=np.zeros((8, 8, 3), np.uint8), normal=np.dstack([np.zeros((8, 8, 2)), -np.ones((8, 8))]),
                        plane=plane, plane_params=np.zeros((3, 4)), plane_normals=np.zeros((3, 3)))
    assert not (tmp_path / "u.h5").exists()
    with pytest.raises(InputError, match="unit normals"):
        ShardWriter(tmp_path / "v.h5", scan="v", dataset="s", width=8, height=8, with_cnm=True,
                    plane_scope="scan").set_plane_table(np.array([[0.0, 0.0, 2.0, 0.0]]), np.ones(1), [np.zeros(1)])
    with pytest.raises(InputError, match="plane_scope"):
        ShardWriter(tmp_path / "x.h5", scan="x", dataset="s", width=8, height=8, plane_scope="world")
    with h5py.File(path, "r+") as f:
        del f["plane_frames"]
    with pytest.raises(ShardError, match="plane_frames"):
        open_shard(path)


def test_association_keeps_coplanar_separate_surfaces_apart():
    """Box tops of one height 28 cm apart are separate scan planes; the two halves of one top are one."""
    k = intrinsics_matrix(100.0, 100.0, 40.0, 30.0)
    pose = look_at(np.array([0.0, 0.0, 2.0]), np.array([0.01, 0.0, 0.0]))  # looking straight down (almost)
    depth = np.full((60, 80), 1.2, np.float32)  # tops at z = 0.8 m seen from 2 m
    labels = np.zeros((60, 80), np.int32)
    labels[10:50, 0:12] = 1  # 1.2 cm per pixel: 1, (3, 4) and 2 are 28 cm apart (voxels of 8 cm)
    labels[10:50, 68:80] = 2
    labels[10:30, 35:45] = 3
    labels[30:50, 35:45] = 4  # 3 and 4 touch: one surface split in two
    planes = ScanPlanes(ScanPlaneConfig())
    prov = planes.observe(0, labels, np.zeros((4, 4)), depth, k, pose)
    table, remap = planes.finish()
    final = remap[prov[1:]]
    assert final[0] != final[1] and final[2] == final[3] and len(table) == 3
    assert np.all(np.abs(table.planes[:, 2]) > 0.9999)  # the image plane is tilted 0.3 deg from horizontal
    np.testing.assert_allclose(table.planes[:, 3] * np.sign(table.planes[:, 2]), -0.8, atol=0.01)
    with pytest.raises(InputError, match="finite pose"):
        planes.observe(1, labels, np.zeros((4, 4)), depth, k, np.full((4, 4), np.nan))
    with pytest.raises(InputError, match="angle_deg"):
        ScanPlaneConfig(angle_deg=75.0)


def crease_depth(pose: np.ndarray, yaw_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact depth (160 x 120, :data:`K`) of a shallow vertical V: two boards 30 cm wide meeting at x = 0, y = 2 m,
    turned +-``yaw_deg`` about the vertical (world z up), in front of a wall y = 3 m; (H, W) int 1 / 2 on the
    left / right board, 0 on the wall; and (H, W) the world x of each pixel's point."""
    u, v = np.meshgrid(np.arange(160, dtype=np.float64), np.arange(120, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ pose[:3, :3].T
    o, a = pose[:3, 3], np.radians(yaw_deg)
    depth, side = (3.0 - o[1]) / rays[..., 1], np.zeros((120, 160), np.int32)
    for label, sign in ((1, 1.0), (2, -1.0)):
        normal = np.array([sign * np.sin(a), -np.cos(a), 0.0])
        t = ((np.array([0.0, 2.0, 0.0]) - o) @ normal) / (rays @ normal)
        x = o[0] + t * rays[..., 0]
        hit = (t > 0) & (t < depth) & (sign * x <= 0) & (np.abs(x) <= 0.3)
        depth, side = np.where(hit, t, depth), np.where(hit, label, side)
    return depth.astype(np.float32), side, o[0] + depth * rays[..., 0]


def test_a_frame_plane_bridging_two_scan_planes_joins_them_only_if_they_are_coplanar():
    """Two boards meeting at a 6 deg crease are two scan planes; a later frame that segments a strip across the
    crease as one plane (its fit between the two, within the association's 5 deg of each, its centroid on both)
    joins the nearer of them, and the two stay apart (they used to be joined through it)."""
    planes = ScanPlanes(ScanPlaneConfig(search=False, split_steps=False))
    truth = [np.array([sign * np.sin(np.radians(3.0)), -np.cos(np.radians(3.0)), 0.0]) for sign in (1.0, -1.0)]
    for i, x in enumerate((-0.1, 0.1)):
        pose = look_at(np.array([x, 0.0, 0.0]), np.array([0.0, 2.0, 0.0]))
        depth, side, point_x = crease_depth(pose, 3.0)
        if i == 1:  # one plane over a strip 16 cm wide across the crease
            side = ((side > 0) & (np.abs(point_x) < 0.08)).astype(np.int32)
        prov = planes.observe(i, side, np.zeros((2, 4)), depth, K, pose)
    table, remap = planes.finish()
    assert len(table) == 2 and remap[prov[1]] in (1, 2)
    normals = table.planes[:, :3] * np.sign(-table.planes[:, 1:2])
    order = np.argsort(-normals[:, 0])  # the left board's normal turns to +x
    for row, normal in zip(normals[order], truth):
        assert np.degrees(np.arccos(min(1.0, float(row @ normal)))) < 1.0  # the strip's points tilt the one it joins


def strip_frame(pose: np.ndarray, bend_deg: float, half_width: float = 0.03
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact depth (160 x 120, :data:`K`) of a vertical board 6 cm wide (x in [-half_width, half_width]) at y = 1.5 m
    in front of a wall y = 3 m (world z up); labels 1 on the board, 2 on the wall; camera-frame local normals, exact
    except on the board's outermost pixel columns, which lean ``bend_deg`` outwards as a window reaching across its
    edges bends them (the pattern of a cylinder's normals, on a flat board)."""
    u, v = np.meshgrid(np.arange(160, dtype=np.float64), np.arange(120, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ pose[:3, :3].T
    o = pose[:3, 3]
    t_wall, t_board = (3.0 - o[1]) / rays[..., 1], (1.5 - o[1]) / rays[..., 1]
    board = np.abs(o[0] + t_board * rays[..., 0]) <= half_width
    depth = np.where(board, t_board, t_wall)  # camera z = t: the rays' camera z is 1
    labels = np.where(board, 1, 2).astype(np.int32)
    world_normals = np.broadcast_to(np.array([0.0, -1.0, 0.0]), (120, 160, 3)).copy()
    edge = board & ~(np.roll(board, 1, axis=1) & np.roll(board, -1, axis=1))
    side = np.where(np.roll(board, 1, axis=1), 1.0, -1.0)  # +1 on the right edge (world +x)
    a = np.radians(bend_deg)
    world_normals[edge] = np.stack([side[edge] * np.sin(a), -np.full(edge.sum(), np.cos(a)), np.zeros(edge.sum())],
                                   axis=1)
    return depth.astype(np.float32), labels, (world_normals @ pose[:3, :3]).astype(np.float32)


def test_a_thin_board_whose_edge_normals_bend_stays_a_plane():
    """The curvature test's normal test reads a board's edge normals, bent by windows reaching across its edges, as
    a cylinder's turn; only the normals one sample inside a frame plane's border count
    (``PlaneConfig.curvature_normal_margin``), so the board stays a scan plane with its exact equation."""
    from cnmprep.geometry.planes import PlaneConfig

    kept = {}
    for margin in (1, 0):
        planes = ScanPlanes(ScanPlaneConfig(search=False, split_steps=False, snap_deg=0.0),
                            PlaneConfig(curvature_normal_margin=margin))
        pose = look_at(np.array([0.02, 0.0, 0.0]), np.array([0.0, 2.0, 0.0]))
        depth, labels, normals = strip_frame(pose, 30.0)
        prov = planes.observe(0, labels, np.zeros((2, 4)), depth, K, pose, normals)
        table, remap = planes.finish()
        kept[margin] = table.planes[remap[prov[1]] - 1] if remap[prov[1]] > 0 else None
    assert kept[0] is None  # without the margin the board is dropped as curved
    board = kept[1] * np.sign(-kept[1][1])
    np.testing.assert_allclose(board, [0.0, -1.0, 0.0, 1.5], atol=2e-3)


def test_the_cleaning_judges_a_thin_board_on_its_extent_and_keeps_its_rendered_pixels():
    """A board 3 px wide whose edge columns' local normals lean 38 deg (past the rendering's 20 deg gate and the
    boundary growth's 30) renders 1 px wide, under PlaneRCNN's width rule (2.5 px at 160 x 120), which the GT's
    rendering of the whole board passes. The cleaning judges each plane on its extent (``clean_extent_px``, on by
    default: the edge pixels are the board's inliers by distance, within 45 deg), so the board stays, with its
    rendered pixels alone; judged on its labels (``clean_extent_px=0``) it is dropped."""
    from cnmprep.cnm_scan import render_scan_planes
    from cnmprep.geometry.planes import PlaneConfig

    near = look_at(np.array([0.0, 0.9, 0.0]), np.array([0.0, 2.0, 0.0]))  # the board 8 px wide, seen once
    planes = ScanPlanes(ScanPlaneConfig(search=False, split_steps=False, snap_deg=0.0))
    near_depth, near_truth, near_normals = strip_frame(near, 0.0, half_width=0.016)
    prov = planes.observe(0, near_truth, np.zeros((2, 4)), near_depth, K, near, near_normals)
    table, remap = planes.finish()
    board = remap[prov[1]]
    assert board > 0
    pose = look_at(np.array([0.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0]))  # from further back: 3 px wide
    depth, truth, exact = strip_frame(pose, 0.0, half_width=0.016)
    assert (truth == 1).sum(axis=1).max() == 3
    _, _, bent = strip_frame(pose, 38.0, half_width=0.016)
    params = table.in_camera(pose)
    labelled = {}
    for reach in (4, 0):
        planes.config = ScanPlaneConfig(search=False, split_steps=False, snap_deg=0.0, clean_extent_px=reach)
        labels = render_scan_planes(planes, depth, bent, K, pose, params, np.zeros((H, W), np.int32), True,
                                    PlaneConfig())
        labelled[reach] = labels == board
    inner = (truth == 1) & np.all(bent == exact, axis=2)  # the middle column
    rendered = planes.label_frame(depth, bent, K, pose) == board  # the rows the near view saw
    assert rendered.sum() >= 40 and not (rendered & ~inner).any()
    assert not (rendered & ~labelled[4]).any() and not (labelled[4] & ~inner).any()
    assert not labelled[0].any()
    with pytest.raises(InputError, match="clean_extent_angle_deg"):
        ScanPlaneConfig(clean_extent_angle_deg=0.0)
    with pytest.raises(InputError, match="clean_extent_px"):
        ScanPlaneConfig(clean_extent_px=-1)


def test_the_extent_is_judged_in_the_dropped_planes_box_as_on_the_whole_image():
    """The second look runs in the box around the dropped planes with K's principal point moved (walls at an angle
    to the image, so the distances depend on the pixel): the outcome equals the growth and cleaning of the whole
    image, a strip of one wall rescued, a single pixel of another not."""
    from cnmprep.cnm_scan import _clean
    from cnmprep.geometry.planes import PlaneConfig, clean_labels
    from cnmprep.geometry.planes.labelling import grow_into_boundaries

    pose = box_room_poses(12)[1]
    depth, wall = box_room_depth(pose)
    truth = wall + 1
    rot, t = pose[:3, :3], pose[:3, 3]
    normals = (ROOM_PLANES[:, :3] @ rot)[wall].astype(np.float32)  # world normals into the room, in the camera
    params = np.concatenate([ROOM_PLANES[:, :3] @ rot, -(ROOM_PLANES[:, :3] @ t + ROOM_PLANES[:, 3])[:, None]], 1)
    strip_wall, dot_wall = int(truth[60, 90]), int(truth[100, 20])
    kept_wall = next(int(i) for i in np.argsort(-np.bincount(truth.ravel())) if i not in (strip_wall, dot_wall))
    assert len({strip_wall, dot_wall, kept_wall}) == 3
    labels = np.where(truth == kept_wall, kept_wall, 0).astype(np.int32)
    strip = np.zeros((H, W), bool)
    strip[40:80, 90:92] = True
    labels[strip & (truth == strip_wall)] = strip_wall
    labels[100, 20] = dot_wall
    config, pc = ScanPlaneConfig(), PlaneConfig()
    out = _clean(labels, depth, normals, K, params, config, pc)
    full = grow_into_boundaries(labels, depth, K, params, pc, 2, normals, config.clean_extent_angle_deg,
                                config.grow_front_sigmas)
    cleaned = clean_labels(labels, depth > 0, pc)
    expected = np.where(cleaned > 0, cleaned, clean_labels(np.where(cleaned == 0, labels, 0), depth > 0, pc, full))
    np.testing.assert_array_equal(out, expected)
    assert (out == strip_wall).sum() == (labels == strip_wall).sum() >= 60 and not (out == dot_wall).any()
    assert not (clean_labels(labels, depth > 0, pc) == strip_wall).any()  # dropped on its labels alone


def split_floor_frame(pose: np.ndarray, tops_z: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (160 x 120, :data:`K`) and labels of a floor z = 0 seen from above, cut in two along y by a long
    box (x in [-0.3, 0.3], top z = 0.5 m; labels 1 / 2 the floor left / right of it, 3 its top, 0 its sides); or,
    with ``tops_z``, two boards at that height left and right of the middle (labels 1 / 2) with the floor between
    them (label 3)."""
    u, v = np.meshgrid(np.arange(160, dtype=np.float64), np.arange(120, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ pose[:3, :3].T
    o = pose[:3, 3]
    t_floor = -o[2] / rays[..., 2]
    x_floor = o[0] + t_floor * rays[..., 0]
    if tops_z is not None:
        t_top = (tops_z - o[2]) / rays[..., 2]
        x_top = o[0] + t_top * rays[..., 0]
        on_top = np.abs(x_top) > 0.3
        depth = np.where(on_top, t_top, t_floor)
        labels = np.where(on_top, np.where(x_top < 0, 1, 2), 3)
        return depth.astype(np.float32), labels.astype(np.int32)
    t_top = (0.5 - o[2]) / rays[..., 2]
    on_top = np.abs(o[0] + t_top * rays[..., 0]) <= 0.3
    depth = np.where(on_top, t_top, t_floor)
    labels = np.where(on_top, 3, np.where(x_floor < -0.3, 1, np.where(x_floor > 0.3, 2, 0)))
    for side in (-0.3, 0.3):  # the box's sides, where a ray reaches them before the floor
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (side - o[0]) / rays[..., 0]
        z_side = o[2] + t_side * rays[..., 2]
        hit = (t_side > 0) & (z_side >= 0) & (z_side <= 0.5) & (t_side < depth)
        depth, labels = np.where(hit, t_side, depth), np.where(hit, 0, labels)
    return depth.astype(np.float32), labels.astype(np.int32)


def test_a_floor_cut_in_two_by_a_box_is_one_plane_but_two_table_tops_stay_two():
    """Nothing is seen behind the floor, so its two pieces, which a box standing on it keeps from ever touching,
    are one scan plane (``ScanPlaneConfig.bounding_min_m2``); two coplanar boards with the floor seen between them
    are two."""
    pose = look_at(np.array([0.0, 0.0, 2.5]), np.array([0.0, 1.0, 0.0]))
    depth, labels = split_floor_frame(pose, None)
    assert (labels == 1).sum() > 2000 and (labels == 2).sum() > 2000
    for bounding, pieces in ((0.5, 1), (0.0, 2)):
        planes = ScanPlanes(ScanPlaneConfig(bounding_min_m2=bounding))
        prov = planes.observe(0, labels, np.zeros((3, 4)), depth, K, pose)
        table, remap = planes.finish()
        assert len({int(remap[prov[1]]), int(remap[prov[2]])}) == pieces and remap[prov[3]] not in remap[prov[1:3]]
        floor = table.planes[remap[prov[1]] - 1]
        np.testing.assert_allclose(floor * np.sign(floor[2]), [0.0, 0.0, 1.0, 0.0], atol=1e-3)
    depth, labels = split_floor_frame(pose, 0.7)
    for behind, boards in ((0.002, 2), (1.0, 1)):  # the floor's points behind the boards keep them apart
        planes = ScanPlanes(ScanPlaneConfig(bounding_min_m2=0.5, bounding_max_behind=behind))
        prov = planes.observe(0, labels, np.zeros((3, 4)), depth, K, pose)
        table, remap = planes.finish()
        assert np.all(table.area_m2 > 1.5) and len({int(remap[prov[1]]), int(remap[prov[2]])}) == boards
    for field, value in (("bounding_min_m2", -1.0), ("bounding_max_behind", 1.5), ("bounding_max_behind", np.nan)):
        with pytest.raises(InputError, match=field):
            ScanPlaneConfig(**{field: value})


def test_qa_writes_the_scan_planes_cloud_in_the_panels_colours(box_room):
    import open3d as o3d

    from cnmprep.qa.colors import plane_palette
    from cnmprep.qa.report import QaConfig, build_report

    _, _, record, tmp = box_room
    build_report([record["file"]], tmp / "qa", QaConfig(ply_frames=(0,), tile_width=80, thumb_width=40))
    cloud = o3d.io.read_point_cloud(str(tmp / "qa" / "boxroom" / "scan_planes.ply"))
    pts, colours = np.asarray(cloud.points), np.round(np.asarray(cloud.colors) * 255).astype(int)
    assert len(pts) > 1000
    with open_shard(record["file"]) as shard:
        planes = shard.planes
    palette = plane_palette(len(planes)).astype(int)
    for pid in range(1, len(planes) + 1):
        mine = np.all(colours == palette[pid], axis=1)  # the id's colour, as in every panel
        assert mine.sum() > 50
        np.testing.assert_allclose(pts[mine] @ planes[pid - 1, :3] + planes[pid - 1, 3], 0, atol=1e-5)


def test_cli_scopes_and_the_summary_counts_fallback_frames(tmp_path):
    from click.testing import CliRunner

    from cnmprep.cli.main import cli

    src = write_box_room(tmp_path / "in" / "cli.h5", box_room_poses(6), invalid=(2,))
    scan = CliRunner().invoke(cli, ["build-cnm", str(src), "-o", str(tmp_path / "scan"), "--workers", "1"],
                              catch_exceptions=False)
    assert scan.exit_code == 0, scan.output
    assert "1 with invalid poses (1 of them with per-frame planes, not the scan's)" in scan.output
    frame = CliRunner().invoke(cli, ["build-cnm", str(src), "-o", str(tmp_path / "frame"), "--workers", "1",
                                     "--plane-scope", "frame"], catch_exceptions=False)
    assert frame.exit_code == 0, frame.output
    assert "per-frame planes" not in frame.output
    with open_shard(tmp_path / "scan" / "cli.h5") as a, open_shard(tmp_path / "frame" / "cli.h5") as b:
        assert a.plane_scope == "scan" and a.planes is not None and a.cnm_config["plane_scope"] == "scan"
        assert b.plane_scope == "frame" and b.planes is None and b.cnm_config["plane_scope"] == "frame"
    with h5py.File(tmp_path / "frame" / "cli.h5", "r") as f:
        assert f["plane"].dtype == np.uint8 and "planes" not in f
    again = CliRunner().invoke(cli, ["build-cnm", str(src), "-o", str(tmp_path / "scan"), "--workers", "1",
                                     "--plane-scope", "frame"], catch_exceptions=False)
    assert again.exit_code == 1 and "--overwrite" in again.output  # a finished shard of the other scope is kept


def test_verify_flags_ids_beyond_the_plane_table(box_room):
    import shutil

    from cnmprep.formats.verify import verify_shard

    _, _, record, tmp = box_room
    assert verify_shard(record["file"]) == []
    broken = tmp / "broken.h5"
    shutil.copy(record["file"], broken)
    with h5py.File(broken, "r+") as f:
        f["plane"][3, 0, 0] = 7  # the table has 6 rows
    assert any("plane id 7, the plane table has 6 rows" in p for p in verify_shard(broken))


def test_scan_scope_writer_leaves_no_scratch_and_writes_planes_once(tmp_path):
    """The first pass's planes live in a scratch file beside the temporary shard: gone after the commit and
    after an abort; the shard holds the rewritten planes (and add_frame's where no rewrite came)."""
    table = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, -4.0]])
    first, second = np.ones((8, 8), np.uint16), np.full((8, 8), 2, np.uint16)

    def frame(i):
        return dict(frame_id=i, depth=np.ones((8, 8)), K=intrinsics_matrix(8, 8, 4, 4), cam_to_world=np.eye(4),
                    color=np.zeros((8, 8, 3), np.uint8), normal=np.dstack([np.zeros((8, 8, 2)), -np.ones((8, 8))]),
                    plane=first, plane_params=np.zeros((1, 4)), plane_normals=np.zeros((1, 3)))

    path = tmp_path / "s.h5"
    with ShardWriter(path, scan="s", dataset="synthetic", width=8, height=8, with_cnm=True, cnm_config={"t": 1},
                     plane_scope="scan") as w:
        for i in range(2):
            w.add_frame(**frame(i))
        assert w.read_back(1)["plane"].max() == 1
        w.rewrite_planes(1, plane=second, plane_params=np.zeros((2, 4)), plane_normals=np.tile([0, 0, -1.0], (2, 1)),
                         stats={})
        w.set_plane_table(table, np.array([1.0, 2.0]), [np.array([0]), np.array([1])])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]
    with open_shard(path) as shard:
        assert [shard.read(i, fields=["plane"])["plane"].max() for i in range(2)] == [1, 2]
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path / "a.h5", scan="a", dataset="synthetic", width=8, height=8, with_cnm=True,
                         plane_scope="scan") as w:
            w.add_frame(**frame(0))
            raise RuntimeError("killed mid-scan")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_keyframes_segment_a_slow_camera_sparsely_and_every_frame_gets_the_scan_planes(tmp_path, monkeypatch):
    """A slow camera (a quarter turn over 40 frames, 2.25 deg a frame): only the keyframes (5 cm or 5 deg from the
    last one) segment and associate their own planes, a frame without a pose falls back to its own, and every
    frame still carries the six walls' ids, with the statistics of the planes it stores."""
    from cnmprep.geometry.camera import camera_motion

    poses = box_room_poses(160)[:40]
    src = write_box_room(tmp_path / "in" / "slow.h5", poses, invalid=(10,))
    observed: list[int] = []
    observe = ScanPlanes.observe

    def spy(self, frame_id, *args, **kwargs):
        observed.append(int(frame_id))
        return observe(self, frame_id, *args, **kwargs)

    monkeypatch.setattr(ScanPlanes, "observe", spy)
    assert CnmConfig().keyframe_m == 0  # every frame by default
    config = CnmConfig(plane_scope="scan", keyframe_m=0.05, keyframe_deg=5.0)
    record = build_cnm_shard(CnmTask(source=str(src), scan="slow", out_dir=str(tmp_path / "kf"), config=config))
    expected, last = [], None
    for i, pose in enumerate(poses):
        if i == 10:
            continue
        moved = (np.inf, np.inf) if last is None else camera_motion(last, pose)
        if moved[0] >= config.keyframe_m or moved[1] >= config.keyframe_deg:
            expected.append(i)
            last = pose
    assert observed == expected and 8 <= len(expected) <= 20, observed
    assert record["plane_fallback_frames"] == 1
    with open_shard(record["file"]) as shard:
        for i in range(len(shard)):
            frame = shard.read(i, fields=["plane", "normal"])
            labels, valid = frame["plane"], np.any(frame["normal"] != 0, axis=-1)
            coverage = float((valid & (labels > 0)).sum() / valid.sum())
            assert frame["stats"]["planar_coverage"] == pytest.approx(coverage, abs=1e-12)  # of what is stored
            assert coverage > 0.9, (i, coverage)
    observed.clear()
    every = build_cnm_shard(CnmTask(source=str(src), scan="slow", out_dir=str(tmp_path / "every"),
                                    config=CnmConfig(plane_scope="scan", keyframe_m=0.0)))
    assert observed == [i for i in range(40) if i != 10]
    with open_shard(every["file"]) as a, open_shard(record["file"]) as b:  # the same walls, exact equations
        walls = []
        for table in (a.planes[:every["scan_planes"]], b.planes[:record["scan_planes"]]):
            found = []
            for row in table:
                k = int(np.argmax(ROOM_PLANES[:, :3] @ row[:3]))
                assert np.degrees(np.arccos(min(1.0, ROOM_PLANES[k, :3] @ row[:3]))) < 0.2  # a quarter turn: the
                assert abs(row[3] - ROOM_PLANES[k, 3]) < 5e-3  # ceiling is seen at grazing angles only
                found.append(k)
            walls.append(sorted(found))
        assert walls[0] == walls[1] and len(walls[0]) >= 3


def test_keyframe_settings_are_checked():
    for bad in (-0.01, float("nan"), float("inf"), True):
        with pytest.raises(InputError, match="keyframe_m: expected a finite number >= 0"):
            CnmConfig(keyframe_m=bad)
    with pytest.raises(InputError, match="keyframe_deg: expected a finite number >= 0"):
        CnmConfig(keyframe_deg=-1.0)


def test_scan_scope_segments_the_frames_own_planes_on_a_strided_grid_and_keeps_the_walls(tmp_path, monkeypatch):
    """``scan_segment_stride`` is given at 640x480 and scales with the image: 2 there, 1 at 320x240 and 160x120 (8
    at 160x120 is 2). Frames with a pose segment on that grid; a frame without one keeps its own planes, so it
    segments at full size, as frame scope always does; the walls come out with their exact equations."""
    import cnmprep.cnm as cnm_module
    from cnmprep.cnm import segment_stride

    assert CnmConfig().scan_segment_stride == 2
    assert [segment_stride(2, s) for s in ((480, 640), (240, 320), (120, 160), (192, 256), (968, 1296))] == \
        [2, 1, 1, 1, 4]
    assert segment_stride(8, (120, 160)) == 2
    for bad in (0, 9, True, 2.0):
        with pytest.raises(InputError, match="scan_segment_stride: expected an integer in"):
            CnmConfig(scan_segment_stride=bad)
    poses = box_room_poses(12)
    src = write_box_room(tmp_path / "in" / "room.h5", poses, invalid=(3,))
    strides: list[int] = []
    segment = cnm_module.segment_planes

    def spy(*args, stride=1, **kwargs):
        strides.append(stride)
        return segment(*args, stride=stride, **kwargs)

    monkeypatch.setattr(cnm_module, "segment_planes", spy)
    record = build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "scan"),
                                     config=CnmConfig(plane_scope="scan", scan_segment_stride=8)))
    assert strides == [1 if i == 3 else 2 for i in range(12)]
    with open_shard(record["file"]) as shard:
        for row in shard.planes[:record["scan_planes"]]:
            k = int(np.argmax(ROOM_PLANES[:, :3] @ row[:3]))
            assert np.degrees(np.arccos(min(1.0, ROOM_PLANES[k, :3] @ row[:3]))) < 0.05
            assert abs(row[3] - ROOM_PLANES[k, 3]) < 2e-3
    strides.clear()
    build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "frame"),
                            config=CnmConfig(plane_scope="frame", scan_segment_stride=8)))
    assert strides == [1] * 12


def test_frames_without_pose_share_the_per_frame_rows_so_ids_stay_bounded(tmp_path):
    """Every frame but two without a pose: their planes take ids S + 1.. (S scan planes) in each frame, so the
    table and each frame's parameters grow with the most planes of one frame, not with the number of frames."""
    poses = box_room_poses(12)
    src = write_box_room(tmp_path / "in" / "lost.h5", poses, invalid=tuple(range(2, 12)))
    record = build_cnm_shard(CnmTask(source=str(src), scan="lost", out_dir=str(tmp_path / "out"),
                                     config=CnmConfig(plane_scope="scan")))
    assert record["plane_fallback_frames"] == 10
    scan = record["scan_planes"]
    with open_shard(record["file"]) as shard:
        most = 0
        for i in range(2, 12):
            frame = shard.read(i, fields=["plane", "plane_params"])
            own = np.unique(frame["plane"][frame["plane"] > 0])
            assert len(own) >= 1 and own.min() == scan + 1 and own.max() == scan + len(own)
            assert len(frame["plane_params"]) == scan + len(own)  # not one row per earlier frame's plane
            most = max(most, len(own))
            for pid in own:
                assert i in shard.plane_frames[pid - 1].tolist()
        assert len(shard.planes) == scan + most and np.all(np.isnan(shard.planes[scan:]))


def _label_frame_reference(planes: ScanPlanes, depth, normals, k, pose) -> np.ndarray:
    """label_frame by its definition, plane by plane: among the planes occupying a pixel's voxel, those whose
    distance is within the threshold and local normal within the gate; the nearest in units of the threshold, the
    smaller id on a tie."""
    from cnmprep.geometry.planes.scan_store import pack_voxels

    pc, table = planes.plane_config, planes.table
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    ok = (z > 0) & np.isfinite(z) & np.any(normals != 0, axis=-1)
    z = np.where(ok, z, 0.0)
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], axis=-1)
    pts = (cam.reshape(-1, 3) @ pose[:3, :3].T + pose[:3, 3]).reshape(h, w, 3)
    codes = pack_voxels(pts, planes.config.voxel_m)
    thresh = pc.inlier_sigmas * depth_sigma(z, pc.noise_coeff) + pc.inlier_floor_m
    cam_planes = table.in_camera(pose)
    codes_all, ids_all, _ = planes._index
    best, best_cost = np.zeros((h, w), np.int32), np.full((h, w), np.inf)
    for pid in range(1, len(table) + 1):
        occupied = np.isin(codes, codes_all[ids_all == pid])
        cost = np.abs(pts @ table.planes[pid - 1, :3] + table.planes[pid - 1, 3]) / thresh
        gate = planes.config.search_assign_angle_deg if planes._ungated[pid - 1] else pc.normal_angle_deg
        agree = normals.astype(np.float64) @ cam_planes[pid - 1, :3] >= np.cos(np.deg2rad(gate))
        better = ok & occupied & agree & (cost <= 1.0) & (cost < best_cost)
        best[better], best_cost[better] = pid, cost[better]
    return best


def test_label_frame_follows_its_definition_on_every_lookup_path(monkeypatch):
    """The rendering of the scan planes into a frame (dense voxel table of the scan's box, of the frame's box, or a
    binary search when both are too large) gives the labels of its definition, pixel for pixel, on noisy frames
    with invalid depth, undefined normals and points outside every plane's voxels."""
    import cnmprep.geometry.planes.scan as scan_mod

    rng = np.random.default_rng(3)
    poses = box_room_poses(12)
    planes = ScanPlanes(ScanPlaneConfig())
    frames = []
    for i, pose in enumerate(poses):
        depth, wall = box_room_depth(pose)
        depth = depth * (1 + 0.004 * rng.standard_normal(depth.shape)).astype(np.float32)
        normals = (ROOM_PLANES[wall, :3] @ pose[:3, :3]).astype(np.float32)  # camera frame, into the room
        normals += (0.15 * rng.standard_normal(normals.shape)).astype(np.float32)  # some beyond the 20 deg gate
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        depth[rng.random(depth.shape) < 0.03] = 0.0
        depth[0, :5] = np.nan
        depth[1, :5] = 40.0  # far outside the room and the scan's voxels
        normals[rng.random(depth.shape) < 0.03] = 0.0
        planes.observe(i, (wall + 1).astype(np.int32), np.zeros((6, 4)), depth, K, pose, normals)
        frames.append((depth, normals, pose))
    table, _ = planes.finish()
    assert len(table) == 6
    for depth, normals, pose in frames[::3]:
        expected = _label_frame_reference(planes, depth, normals, K, pose)
        assert 0.5 < np.mean(expected > 0) < 0.99  # the gates reject some pixels, most are labelled
        np.testing.assert_array_equal(planes.label_frame(depth, normals, K, pose), expected)
        with monkeypatch.context() as m:  # the frame's box: the scan's is too large for a table
            m.setattr(planes, "_voxels", planes._voxels[:4] + (None,))
            np.testing.assert_array_equal(planes.label_frame(depth, normals, K, pose), expected)
            m.setattr(scan_mod, "LOOKUP_MAX_CELLS", 0)  # the binary search: both are
            np.testing.assert_array_equal(planes.label_frame(depth, normals, K, pose), expected)
    small = np.zeros((H // 2, W // 2, 3), np.float32)
    assert not planes.label_frame(np.zeros((H // 2, W // 2), np.float32), small, K, poses[0]).any()  # new size
    # covers: a plane occupies the voxels of its own points (8 cm voxels), not its plane's extension beyond the
    # room, nor another plane's voxels away from it
    ids = {int(np.argmax(ROOM_PLANES[:, :3] @ row[:3])): pid for pid, row in enumerate(table.planes, start=1)}
    floor, wall_x0 = ids[4], ids[0]
    pose = max(poses, key=lambda p: int((box_room_depth(p)[1] == 4).sum()))  # the frame seeing most floor
    depth, wall = box_room_depth(pose)
    v, u = np.nonzero(wall == 4)
    z = depth[v, u].astype(np.float64)
    seen = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1) @ pose[:3, :3].T + pose[:3, 3]
    assert len(seen) > 500 and planes.covers(seen, np.full(len(seen), floor)).mean() > 0.99
    assert not planes.covers(seen + [5.0, 0.0, 0.0], np.full(len(seen), floor)).any()  # x = 5-9 m
    far_from_wall = seen[:, 0] > 0.2
    assert not planes.covers(seen[far_from_wall], np.full(int(far_from_wall.sum()), wall_x0)).any()
    inside = seen[:3]
    # beyond the voxel codes' range: 2^21 voxels along y would carry into x, the floor's next voxel; not covered
    far = seen[:3] + [0.0, (1 << 21) * ScanPlaneConfig().voxel_m, 0.0]
    assert not planes.covers(far, np.full(3, floor)).any() and not planes.covers(inside + 1e30, np.full(3, floor)).any()
    with pytest.raises(InputError, match="points"):
        planes.covers(inside[:, :2], np.full(3, floor))
    with pytest.raises(InputError, match="ids"):
        planes.covers(inside, np.full(2, floor))
    with pytest.raises(InputError, match="finish"):
        ScanPlanes().covers(inside, np.full(3, floor))


def tangent_band_frame(pose: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy depth (160 x 120, :data:`K`, the model's noise) of a box's face y = 2 m (world z up, x in [0, 0.3], z in
    [-0.15, 0.15]) and, beyond its edge, a vertical cylinder of radius 0.2 m (z in [0, 0.15]) standing behind the
    face's plane and touching it along x = 0.56 (a torus beside a box, flush with its face), a far wall y = 4
    elsewhere. Labels: 1 on the face and on the cylinder's band within the face's noise threshold (as a frame's
    segmenter joins them), else 0; and the band's mask."""
    u, v = np.meshgrid(np.arange(160, dtype=np.float64), np.arange(120, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ pose[:3, :3].T
    o = pose[:3, 3]
    t = (2.0 - o[1]) / rays[..., 1]
    x, z = o[0] + t * rays[..., 0], o[2] + t * rays[..., 2]
    wall = (x >= 0.0) & (x <= 0.3) & (np.abs(z) <= 0.15)
    # the cylinder (x - 0.56)^2 + (y - 2.2)^2 = 0.04: the nearer root along each ray
    dx, dy = rays[..., 0], rays[..., 1]
    px, py = o[0] - 0.56, o[1] - 2.2
    a, b, c = dx * dx + dy * dy, px * dx + py * dy, px * px + py * py - 0.04
    disc = b * b - a * c
    t_cyl = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    z_cyl = o[2] + np.where(np.isfinite(t_cyl), t_cyl, 0) * rays[..., 2]
    cyl = ~wall & np.isfinite(t_cyl) & (z_cyl >= 0.0) & (z_cyl <= 0.15)
    depth = np.where(wall, t, np.where(cyl, t_cyl, (4.0 - o[1]) / rays[..., 1]))  # camera z = t
    depth = depth + rng.normal(0.0, 1.0, depth.shape) * depth_sigma(depth)
    world_y = o[1] + depth * dy
    band = cyl & (np.abs(world_y - 2.0) <= 3 * depth_sigma(depth) + 0.005)
    return depth.astype(np.float32), (wall | band).astype(np.int32), band


def test_a_curved_band_flush_with_a_plane_loses_its_voxels_to_the_patch_test():
    """A frame's segmenter joins the band of a curved surface that touches a face's plane to the face; the scan
    plane then holds the band's voxels and renders it in every view. The band curves alike in the earlier and the
    later views, so the patch test (``curved_patch_agreement``, 0.8 by default; 1 turns it off) takes the voxels
    where it is out of the noise (about half of it here: near the tangent line it is flat within the noise), and
    leaves the face alone."""
    assert ScanPlaneConfig().curved_patch_agreement == 0.8
    labelled = {}
    for agreement in (0.8, 1.0):
        rng = np.random.default_rng(0)
        planes = ScanPlanes(ScanPlaneConfig(search=False, curved_patch_agreement=agreement))
        frames = []
        for i, x in enumerate(np.linspace(-0.15, 0.15, 8)):
            pose = look_at(np.array([0.3 + x, 0.0, 0.0]), np.array([0.3 + x, 2.0, 0.0]))
            depth, labels, band = tangent_band_frame(pose, rng)
            planes.observe(i, labels, np.zeros((1, 4)), depth, K, pose)
            frames.append((depth, labels, band, pose))
        table, _ = planes.finish()
        assert len(table) == 1 and abs(abs(table.planes[0, 1]) - 1.0) < 1e-3
        depth, labels, band, pose = frames[3]
        normals = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), (*depth.shape, 3)).copy()  # all pass
        labelled[agreement] = planes.label_frame(depth, normals, K, pose)
    face = (labels == 1) & ~band
    assert band.sum() > 100 and face.sum() > 400
    np.testing.assert_array_equal(labelled[0.8][face], labelled[1.0][face])
    assert (labelled[1.0][band] > 0).mean() > 0.9 and (labelled[0.8][band] > 0).mean() < 0.6
