"""Per-scan conversion: exact intrinsics, depth resizing that never mixes surfaces, colour resampled into
the depth camera, consistency checks, atomic shards. Readers here are small in-test ScanReaders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import cnmprep.convert as convert_module
from cnmprep.convert import (
    ConvertConfig,
    ScanTask,
    convert_scan,
    plan_convert_tasks,
    plan_sources,
    prepare_frames,
    read_split_file,
)
from cnmprep.datasets.base import Frame, ScanReader
from cnmprep.errors import DatasetError, InputError
from cnmprep.formats.reader import open_shard
from cnmprep.formats.verify import verify_shard
from cnmprep.geometry.camera import backproject, intrinsics_matrix
from cnmprep.resize import resample_color_to_depth, resize_color, resize_depth


class ListReader(ScanReader):
    """A scan whose frames are given as a list (or made by a function, to fail mid-way)."""

    dataset = "fake"

    def __init__(self, path, frames, name=None):
        super().__init__(path)
        self._frames = frames
        self._name = name or Path(path).name

    @classmethod
    def detect(cls, path):
        return True

    @classmethod
    def discover(cls, root):
        return [root]

    @property
    def name(self):
        return self._name

    def __len__(self):
        return len(self._frames)

    def frames(self, every=1):
        for i, f in enumerate(self._frames):
            if i % every == 0:
                yield f() if callable(f) else f


K_D = intrinsics_matrix(58.5, 58.5, 32.0, 24.0)  # 7-Scenes intrinsics at a tenth of 640x480


def _frame(i, w=64, h=48, K=K_D, source=None, pose=None):
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (1000 + 10 * xx + yy + i).astype(np.float32) / np.float32(1000)  # whole millimetres, as readers give
    color = np.stack([xx * 3, yy * 5, np.full_like(xx, 7 * i)], -1).astype(np.uint8)
    if pose is None:
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
    return Frame(frame_id=10 * i, color=color, depth=depth, K_color=K, K_depth=K, cam_to_world=pose,
                 timestamp=0.5 * i, source=source or f"/scans/a/frame-{i:06d}")


@pytest.fixture
def fake_scans(monkeypatch):
    """Map source paths to readers: convert's scan discovery returns ``scans[src]``."""
    scans: dict[str, list[ScanReader]] = {}

    def find(src, dataset, split_names):
        readers = scans.get(str(src))
        if readers is None:
            raise DatasetError(src, "matches no dataset layout")
        return [r for r in readers if split_names is None or r.name in split_names]

    monkeypatch.setattr(convert_module, "_find_scans", find)
    return scans


# --- configuration and planning ---------------------------------------------------------------------------

def test_config_checks_and_dict():
    assert ConvertConfig(size=(320, 256)).to_dict() == {"size": [320, 256], "every": 1, "color_encoding": "auto",
                                                       "jpeg_quality": 95, "depth_resize": "nearest",
                                                       "intrinsics": None, "allow_missing": False,
                                                       "max_translation": 1000.0, "small_color": "error"}
    with pytest.raises(InputError, match=r"size: expected None or \(width, height\) of positive ints, got \(0, 4\)"):
        ConvertConfig(size=(0, 4))
    with pytest.raises(InputError, match="every: expected an int >= 1, got 0"):
        ConvertConfig(every=0)
    with pytest.raises(InputError, match="color_encoding: expected one of"):
        ConvertConfig(color_encoding="webp")
    with pytest.raises(InputError, match="jpeg_quality"):
        ConvertConfig(jpeg_quality=101)
    with pytest.raises(InputError, match="depth_resize"):
        ConvertConfig(depth_resize="cubic")


def test_split_file(tmp_path):
    f = tmp_path / "split.txt"
    f.write_text("# train\nscene0001_00\n\nscene0002_00 10\nscene0002_00 20  # frames\n")
    assert read_split_file(f) == ["scene0001_00", "scene0002_00"]
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match="empty.txt: split file lists no scan names"):
        read_split_file(tmp_path / "empty.txt")


def test_plan_tasks(tmp_path, fake_scans):
    fake_scans["/root"] = [ListReader("/root/a", []), ListReader("/root/b", [])]
    fake_scans["/other"] = [ListReader("/other/a", [])]
    cfg = ConvertConfig()
    tasks = plan_convert_tasks(["/root"], "auto", None, tmp_path, cfg)
    assert [(t.scan, t.source, t.dataset, t.out_dir) for t in tasks] == [
        ("a", "/root/a", "fake", str(tmp_path)), ("b", "/root/b", "fake", str(tmp_path))]
    split = tmp_path / "split.txt"
    split.write_text("b\n")
    assert [t.scan for t in plan_convert_tasks(["/root"], "auto", split, tmp_path, cfg)] == ["b"]
    tasks, failures = plan_sources(["/root", "/missing", "/other"], "auto", None, tmp_path, cfg)
    assert [t.scan for t in tasks] == ["a", "b"]
    assert failures == {"/missing": "/missing: matches no dataset layout",
                        "/other": "/other/a: scan name 'a' is also the name of /root/a; two scans cannot write "
                                  "one shard"}
    with pytest.raises(DatasetError, match="/missing: matches no dataset layout"):
        plan_convert_tasks(["/root", "/missing"], "auto", None, tmp_path, cfg)
    fake_scans["/void"] = []
    with pytest.raises(DatasetError, match="/void: no 7scenes scans found"):
        plan_convert_tasks(["/void"], "7scenes", None, tmp_path, cfg)
    with pytest.raises(InputError, match="dataset: expected one of"):
        plan_convert_tasks(["/root"], "kitti", None, tmp_path, cfg)


# --- resizing ---------------------------------------------------------------------------------------------

def test_intrinsics_scaled_exactly():
    reader = ListReader("/scans/a", [_frame(0)])
    (frame,) = prepare_frames(reader, ConvertConfig(size=(32, 24)))
    # fx' = sx fx, cx' = sx (cx + 0.5) - 0.5 with sx = 0.5
    np.testing.assert_array_equal(frame.K, [[29.25, 0, 15.75], [0, 29.25, 11.75], [0, 0, 1]])
    (frame,) = prepare_frames(reader, ConvertConfig(size=(40, 36)))  # sx = 0.625, sy = 0.75
    np.testing.assert_array_equal(frame.K, [[36.5625, 0, 19.8125], [0, 43.875, 17.875], [0, 0, 1]])
    assert frame.depth.shape == (36, 40) and frame.color.shape == (36, 40, 3)
    (frame,) = prepare_frames(reader, ConvertConfig())
    np.testing.assert_array_equal(frame.K, K_D)
    np.testing.assert_array_equal(frame.depth, _frame(0).depth)  # native size: bit-exact
    np.testing.assert_array_equal(frame.color, _frame(0).color)


def _slanted_plane_depth(K, w, h):
    """Depth of the plane z = 2 + 0.5 x (camera frame): z = 2 / (1 - 0.5 (u - cx) / fx)."""
    u = np.arange(w, dtype=np.float64)[None, :]
    return np.broadcast_to(2.0 / (1.0 - 0.5 * (u - K[0, 2]) / K[0, 0]), (h, w)).astype(np.float32)


@pytest.mark.parametrize("size", [(320, 256), (160, 120), (800, 600)])
def test_resized_depth_with_scaled_intrinsics_stays_on_the_plane(size):
    K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
    depth = _slanted_plane_depth(K, 640, 480)
    reader = ListReader("/p", [Frame(0, np.zeros((480, 640, 3), np.uint8), depth, K, K, np.eye(4))])
    (frame,) = prepare_frames(reader, ConvertConfig(size=size, depth_resize="edge_aware"))
    points = backproject(frame.depth, frame.K)
    residual = (points[..., 2] - (2.0 + 0.5 * points[..., 0]))[1:-1, 1:-1]  # border: no data beyond it
    assert np.abs(residual).max() < 2e-4  # metres; bilinear on a smooth surface, exact camera
    naive = frame.K.copy()
    naive[0, 2] = K[0, 2] * size[0] / 640  # the common off-by-half-a-pixel principal point
    points = backproject(frame.depth, naive)
    assert np.abs(points[..., 2] - (2.0 + 0.5 * points[..., 0]))[1:-1, 1:-1].max() > 5 * np.abs(residual).max()


def test_nearest_depth_samples_the_pixel_under_each_centre():
    depth = np.arange(1, 9, dtype=np.float32)[None, :].repeat(2, 0)  # columns 1..8 m
    np.testing.assert_array_equal(resize_depth(depth, (4, 2))[0], [2, 4, 6, 8])  # centres at 0.5, 2.5, ...
    np.testing.assert_array_equal(resize_depth(depth, (3, 2))[0], [2, 5, 7])  # centres at 0.83, 3.5, 6.17
    np.testing.assert_array_equal(resize_depth(depth, (16, 2))[0], np.repeat(np.arange(1, 9), 2))
    with pytest.raises(InputError, match="method: expected one of"):
        resize_depth(depth, (4, 2), "linear")
    with pytest.raises(InputError, match=r"size: expected \(width, height\)"):
        resize_depth(depth, (4.0, 2))


@pytest.mark.parametrize("method", ["nearest", "edge_aware"])
@pytest.mark.parametrize("size", [(32, 24), (21, 17), (100, 75), (64, 48)])
def test_resize_never_mixes_foreground_background_or_holes(method, size):
    rng = np.random.default_rng(1)
    fg, bg = np.float32(1.25), np.float32(3.5)
    depth = np.full((48, 64), bg, np.float32)
    depth[10:31, 5:37] = fg  # odd-sized box: its edges fall between output pixels
    depth[rng.random(depth.shape) < 0.15] = 0.0  # holes
    depth[0, 0] = np.nan
    out = resize_depth(depth, size, method)
    assert out.shape == (size[1], size[0]) and out.dtype == np.float32
    valid = out[out > 0]
    assert valid.size > 0.5 * out.size
    near_fg, near_bg = np.abs(valid - fg) < 1e-5, np.abs(valid - bg) < 1e-5
    assert np.all(near_fg | near_bg), f"values between surfaces: {np.unique(valid[~(near_fg | near_bg)])}"
    assert near_fg.any() and near_bg.any()


def test_edge_aware_interpolates_inside_smooth_surfaces():
    K = intrinsics_matrix(58.5, 58.5, 32.0, 24.0)
    depth = _slanted_plane_depth(K, 64, 48)
    near = resize_depth(depth, (32, 24), "nearest")
    smooth = resize_depth(depth, (32, 24), "edge_aware")
    assert set(np.unique(near)) <= set(np.unique(depth))
    assert not np.isin(smooth[:, 1:-1], depth).all()  # values between source pixels on the smooth plane


def test_resize_color_ramp_follows_pixel_centres():
    ramp = np.tile(np.arange(0, 256, dtype=np.uint8)[None, :, None], (4, 1, 3))
    half = resize_color(ramp, (128, 2))
    # pixel u' covers source columns 2u', 2u'+1: mean 2u' + 0.5
    assert np.abs(half[0, :, 0].astype(float) - (2 * np.arange(128) + 0.5)).max() <= 0.5
    assert resize_color(ramp, (256, 4)) is ramp
    assert resize_color(ramp, (512, 8)).shape == (8, 512, 3)
    with pytest.raises(InputError, match="expected 3 channels"):
        resize_color(np.zeros((4, 4, 4), np.uint8), (2, 2))


def _pattern(K, w, h):
    """Colour as a smooth function of the viewing ray: the same for any camera at the same centre."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    a, b = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    return np.stack([128 + 100 * np.sin(4 * a), 128 + 100 * np.cos(5 * b), 128 + 60 * np.sin(3 * (a + b))],
                    -1).round().astype(np.uint8)


def test_colour_of_another_camera_is_resampled_into_the_depth_camera():
    # colour 324x242 of a wider camera with another principal point than the 160x120 depth camera
    K_c = intrinsics_matrix(250.0, 252.0, 150.3, 125.8)
    K_d = intrinsics_matrix(144.4, 144.4, 79.6, 59.8)
    color = _pattern(K_c, 324, 242)
    depth = np.ones((120, 160), np.float32)
    reader = ListReader("/scannet/scene", [Frame(0, color, depth, K_c, K_d, np.eye(4))])
    (frame,) = prepare_frames(reader, ConvertConfig())
    np.testing.assert_array_equal(frame.K, K_d)
    expected = _pattern(K_d, 160, 120)
    err = np.abs(frame.color.astype(int) - expected)[2:-2, 2:-2]
    assert err.mean() < 1.5 and err.max() <= 8
    (frame,) = prepare_frames(reader, ConvertConfig(size=(80, 64)))
    err = np.abs(frame.color.astype(int) - _pattern(frame.K, 80, 64))[2:-2, 2:-2]
    assert err.mean() < 2.0
    naive = resize_color(color, (160, 120))  # plain resizing ignores the different camera
    assert np.abs(naive.astype(int) - expected)[2:-2, 2:-2].mean() > 5 * 1.5


def test_resample_rotation_between_cameras():
    K = intrinsics_matrix(60.0, 60.0, 31.5, 23.5)
    color = _pattern(K, 64, 48)
    assert resample_color_to_depth(color, K, K, (64, 48)) is color
    rot = np.eye(4)
    c, s = np.cos(0.05), np.sin(0.05)
    rot[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    turned = resample_color_to_depth(color, K, K, (64, 48), rot)
    assert np.abs(turned.astype(int) - color).mean() > 5


# --- frame checks -----------------------------------------------------------------------------------------

def test_frames_of_mismatched_size_name_the_file():
    reader = ListReader("/scans/a", [_frame(0), _frame(1, w=60, source="/scans/a/frame-000001.depth.png")])
    frames = prepare_frames(reader, ConvertConfig(size=(32, 24)))
    next(frames)
    with pytest.raises(DatasetError, match=r"^/scans/a/frame-000001.depth.png: depth is 60x48, the scan's "
                                           r"first frame 64x48"):
        next(frames)
    bad_color = _frame(1)
    bad_color.color = bad_color.color[:, :50]
    with pytest.raises(DatasetError, match="frame-000001: frame 10: colour 50x48 is smaller than depth 64x48"):
        list(prepare_frames(ListReader("/scans/a", [_frame(0), bad_color]), ConvertConfig()))


def test_malformed_pose_and_images_name_the_file():
    with pytest.raises(DatasetError, match=r"frame-000000: pose has shape \(3, 4\), expected 4x4"):
        list(prepare_frames(ListReader("/a", [_frame(0, pose=np.eye(4)[:3])]), ConvertConfig()))
    gray = _frame(0)
    gray.color = gray.color[..., 0]
    with pytest.raises(DatasetError, match=r"colour has shape \(48, 64\) uint8, expected \(H, W, 3\) uint8"):
        list(prepare_frames(ListReader("/a", [gray]), ConvertConfig()))
    flat = _frame(0)
    flat.depth = flat.depth.ravel()
    with pytest.raises(DatasetError, match=r"depth has shape \(3072,\), expected \(H, W\)"):
        list(prepare_frames(ListReader("/a", [flat]), ConvertConfig()))


def test_invalid_poses_become_nan_and_every_subsamples():
    lost = np.full((4, 4), -np.inf)
    reader = ListReader("/a", [_frame(0), _frame(1, pose=lost), _frame(2), _frame(3, pose=lost)])
    frames = list(prepare_frames(reader, ConvertConfig()))
    assert [np.isnan(f.cam_to_world).all() for f in frames] == [False, True, False, True]
    assert [f.frame_id for f in prepare_frames(reader, ConvertConfig(every=2))] == [0, 20]
    assert [f.timestamp for f in frames] == [0.0, 0.5, 1.0, 1.5]


# --- convert_scan -----------------------------------------------------------------------------------------

def _task(tmp_path, scan="a", **cfg):
    return ScanTask(source=f"/scans/{scan}", dataset="fake", scan=scan, out_dir=str(tmp_path),
                    config=ConvertConfig(**cfg))


@pytest.mark.parametrize("encoding", ["jpeg", "raw"])
def test_convert_scan_writes_a_verified_shard(tmp_path, fake_scans, encoding):
    lost = np.full((4, 4), np.nan)
    fake_scans["/scans/a"] = [ListReader("/scans/a", [_frame(i, pose=lost if i == 2 else None) for i in range(5)])]
    record = convert_scan(_task(tmp_path, size=(32, 24), color_encoding=encoding))
    assert {k: record[k] for k in ("scan", "status", "frames", "invalid_poses")} == {
        "scan": "a", "status": "ok", "frames": 5, "invalid_poses": 1}
    path = tmp_path / "a.h5"
    assert record["file"] == str(path) and record["seconds"] > 0
    assert verify_shard(path) == []
    with open_shard(path) as shard:
        assert (shard.scan, shard.dataset, shard.source, len(shard)) == ("a", "fake", "/scans/a", 5)
        assert (shard.width, shard.height, shard.color_encoding) == (32, 24, encoding)
        assert shard.config["size"] == [32, 24] and shard.config["native_size"] == [64, 48]
        assert shard.config["source_frames"] == 5
        assert shard.pose_valid.tolist() == [True, True, False, True, True]
        np.testing.assert_array_equal(shard.K[0], [[29.25, 0, 15.75], [0, 29.25, 11.75], [0, 0, 1]])
        expected = resize_depth(_frame(3).depth, (32, 24))
        np.testing.assert_array_equal(shard[3]["depth"], expected)  # nearest keeps millimetres: bit-exact
        assert shard[3]["pose"][0, 3] == pytest.approx(0.3)
    assert [p.name for p in tmp_path.iterdir()] == ["a.h5"]


def test_convert_scan_empty_sequence(tmp_path, fake_scans):
    fake_scans["/scans/a"] = [ListReader("/scans/a", [])]
    with pytest.raises(DatasetError, match=r"^/scans/a: no frames to convert \(empty sequence\)$"):
        convert_scan(_task(tmp_path))
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_scan_leaves_no_partial_shard_and_keeps_the_old_one(tmp_path, fake_scans):
    def broken():
        raise DatasetError("/scans/a/frame-000002.color.png", "PNG does not decode")

    fake_scans["/scans/a"] = [ListReader("/scans/a", [_frame(0), _frame(1)])]
    convert_scan(_task(tmp_path))
    before = (tmp_path / "a.h5").read_bytes()
    fake_scans["/scans/a"] = [ListReader("/scans/a", [_frame(0), _frame(1), broken])]
    with pytest.raises(DatasetError, match="frame-000002.color.png: PNG does not decode"):
        convert_scan(_task(tmp_path))
    assert [p.name for p in tmp_path.iterdir()] == ["a.h5"]
    assert (tmp_path / "a.h5").read_bytes() == before


def test_convert_scan_removes_stale_temporary_files(tmp_path, fake_scans):
    import socket

    stale = tmp_path / f".a.h5.{socket.gethostname()}.999999999.tmp"  # a pid that cannot exist
    stale.write_bytes(b"half a shard")
    fake_scans["/scans/a"] = [ListReader("/scans/a", [_frame(0)])]
    convert_scan(_task(tmp_path))
    assert [p.name for p in tmp_path.iterdir()] == ["a.h5"]


def test_convert_scan_checks_its_task():
    with pytest.raises(InputError, match="task: expected a ScanTask, got dict"):
        convert_scan({"scan": "a"})


# --- real 7-Scenes frames ---------------------------------------------------------------------------------

@pytest.mark.real_data
def test_real_sevenscenes_frames_convert_exactly(sevenscenes_seq, tmp_path):
    import cv2

    (task,) = plan_convert_tasks([sevenscenes_seq], "auto", None, tmp_path, ConvertConfig(every=7))
    assert (task.scan, task.dataset) == ("redkitchen_seq-01", "7scenes")
    record = convert_scan(task)
    assert record["frames"] == 8 and record["invalid_poses"] == 0  # frames 150, 157, ..., 199
    with open_shard(tmp_path / "redkitchen_seq-01.h5") as shard:
        assert shard.frame_ids.tolist() == list(range(150, 200, 7))
        assert (shard.width, shard.height) == (640, 480)
        np.testing.assert_array_equal(shard.K[0], [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
        for i in (0, 5):
            fid = int(shard.frame_ids[i])
            raw = cv2.imread(str(sevenscenes_seq / f"frame-{fid:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
            mm = np.where(raw == 65535, 0, raw)
            frame = shard[i]
            np.testing.assert_array_equal(frame["depth"], mm.astype(np.float32) / np.float32(1000))
            pose = np.loadtxt(sevenscenes_seq / f"frame-{fid:06d}.pose.txt")
            np.testing.assert_array_equal(frame["pose"], pose)
            rgb = cv2.cvtColor(cv2.imread(str(sevenscenes_seq / f"frame-{fid:06d}.color.png")), cv2.COLOR_BGR2RGB)
            assert np.abs(frame["color"].astype(int) - rgb).mean() < 3  # JPEG q95
    (task,) = plan_convert_tasks([sevenscenes_seq], "7scenes", None, tmp_path / "small",
                                 ConvertConfig(size=(320, 256), every=25))
    convert_scan(task)
    with open_shard(tmp_path / "small" / "redkitchen_seq-01.h5") as shard:
        # sx = 0.5, sy = 256 / 480: fx = 292.5, cx = 0.5 * 320.5 - 0.5, cy = 240.5 * 256 / 480 - 0.5
        np.testing.assert_allclose(shard.K[0], [[292.5, 0, 159.75], [0, 312.0, 127.7666666666667], [0, 0, 1]],
                                   rtol=0, atol=1e-12)
        depth = shard[1]["depth"]
        raw = cv2.imread(str(sevenscenes_seq / "frame-000175.depth.png"), cv2.IMREAD_UNCHANGED)
        values = set(np.unique(np.where(raw == 65535, 0, raw)).tolist())
        assert set(np.unique(np.rint(depth * 1000)).astype(int).tolist()) <= values  # only measured values
