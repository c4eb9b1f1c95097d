"""ScanNet readers (.sens stream and export layout) on synthetic scans with known answers, and bad input."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from cnmprep.datasets import ScanNetReader
from cnmprep.datasets.imageio import depth_to_mm, write_u16_png
from cnmprep.datasets.scannet import read_sens_header, write_sens
from cnmprep.errors import DatasetError, InputError
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.resize import resample_color_to_depth
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

CFG = SynthConfig(seed=2, num_frames=5, width=160, height=120, color_width=324, color_height=242,
                  invalid_pose_frames=(2,))


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(CFG)


@pytest.fixture(scope="module")
def sens_path(seq, tmp_path_factory):
    return write_layout(seq, tmp_path_factory.mktemp("sens"), "scannet-sens")


@pytest.fixture(scope="module")
def export_path(seq, tmp_path_factory):
    return write_layout(seq, tmp_path_factory.mktemp("export"), "scannet", scan_name="scene0707_00")


def _expected_depth(frame):
    return depth_to_mm(frame.depth).astype(np.float32) / np.float32(1000.0)


def _f_text(x):
    return float(f"{x:f}")


def test_sens_round_trip_is_exact_where_lossless(seq, sens_path):
    reader = ScanNetReader(sens_path)
    assert reader.name == "scene0000_00" and len(reader) == 5
    frames = list(reader.frames())
    assert [f.frame_id for f in frames] == [0, 1, 2, 3, 4]
    for frame, truth in zip(frames, seq.frames):
        np.testing.assert_array_equal(frame.depth, _expected_depth(truth))  # mm ints: bit exact
        assert frame.depth.dtype == np.float32
        assert frame.color.shape == (242, 324, 3) and frame.color.dtype == np.uint8
        np.testing.assert_array_equal(frame.K_color, seq.K_color.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(frame.K_depth, [[146.25, 0, 79.625], [0, 146.25, 59.625], [0, 0, 1]])
        np.testing.assert_array_equal(frame.color_to_depth, np.eye(4))
        assert frame.timestamp == pytest.approx(truth.timestamp, abs=1e-6)
        if truth.frame_id == 2:
            assert not frame.pose_valid and np.all(np.isnan(frame.cam_to_world))
        else:  # poses are float32 in .sens: exact to that precision
            np.testing.assert_array_equal(frame.cam_to_world, truth.cam_to_world.astype(np.float32).astype(np.float64))
    rendered = seq.render_color_camera(1)
    assert np.mean(np.abs(frames[1].color.astype(int) - rendered.astype(int))) < 3  # JPEG q95


def test_sens_header_fields(sens_path):
    with open(sens_path, "rb") as fh:
        header = read_sens_header(fh, sens_path)
    assert header.version == 4 and header.num_frames == 5
    assert (header.color_width, header.color_height, header.depth_width, header.depth_height) == (324, 242, 160, 120)
    assert header.color_compression == 2 and header.depth_compression == 1 and header.depth_shift == 1000.0


def test_sens_invalid_pose_is_written_as_minus_inf(sens_path):
    with open(sens_path, "rb") as fh:
        header = read_sens_header(fh, sens_path)
        for _ in range(2):
            values = struct.unpack("<16fQQQQ", fh.read(96))
            fh.seek(values[18] + values[19], 1)
        pose = struct.unpack("<16f", fh.read(64))
    assert header.num_frames == 5 and all(v == -np.inf for v in pose)


def test_sens_every_skips_by_position(sens_path):
    assert [f.frame_id for f in ScanNetReader(sens_path).frames(every=2)] == [0, 2, 4]
    with pytest.raises(InputError, match="every"):
        next(ScanNetReader(sens_path).frames(every=0))


def test_sens_folder_reads_the_same_as_the_file(sens_path):
    folder_reader = ScanNetReader(sens_path.parent)
    assert folder_reader.name == "scene0000_00" and folder_reader.sens_path == sens_path
    assert ScanNetReader.detect(sens_path) and ScanNetReader.detect(sens_path.parent)


def test_export_layout_exact_to_the_written_precision(seq, export_path):
    reader = ScanNetReader(export_path)
    assert reader.name == "scene0707_00" and len(reader) == 5 and reader.sens_path is None
    frames = list(reader.frames())
    assert (export_path / "pose" / "2.txt").read_text().split() == ["-inf"] * 16
    for frame, truth in zip(frames, seq.frames):
        np.testing.assert_array_equal(frame.depth, _expected_depth(truth))
        np.testing.assert_array_equal(frame.K_depth, np.vectorize(_f_text)(seq.K))
        np.testing.assert_array_equal(frame.K_color, np.vectorize(_f_text)(seq.K_color))
        assert frame.color.shape == (242, 324, 3)
        if truth.pose_valid:
            np.testing.assert_array_equal(frame.cam_to_world, np.vectorize(_f_text)(truth.cam_to_world))
        else:
            assert np.all(np.isnan(frame.cam_to_world))
    assert [f.frame_id for f in reader.frames(every=3)] == [0, 3]


def test_export_frames_sorted_numerically(tmp_path):
    one = generate_sequence(SynthConfig(seed=1, num_frames=11, width=32, height=24, color_width=40, color_height=30))
    path = write_layout(one, tmp_path, "scannet")
    assert [f.frame_id for f in ScanNetReader(path).frames()] == list(range(11))  # 10 after 9, not after 1


def test_non_rigid_pose_becomes_invalid_not_an_error(seq, tmp_path):
    path = write_layout(seq, tmp_path, "scannet")
    (path / "pose" / "1.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    frames = list(ScanNetReader(path).frames())
    assert [f.pose_valid for f in frames] == [True, False, False, True, True]


# ------------------------------------------------------------------------------------------- bad input
def _corrupt_copy(src, tmp_path, edit):
    data = bytearray(src.read_bytes())
    edit(data)
    path = tmp_path / "scene0001_00.sens"
    path.write_bytes(bytes(data))
    return path


def _frame0_offsets(sens_path):
    with open(sens_path, "rb") as fh:
        header = read_sens_header(fh, sens_path)
        values = struct.unpack("<16fQQQQ", fh.read(96))
    color_start = header.frames_offset + 96
    return color_start, values[18], values[19]


def test_bad_version(sens_path, tmp_path):
    path = _corrupt_copy(sens_path, tmp_path, lambda d: d.__setitem__(slice(0, 4), struct.pack("<I", 3)))
    with pytest.raises(DatasetError, match=r"scene0001_00.sens: unsupported .sens version 3 \(expected 4\)"):
        list(ScanNetReader(path).frames())


def test_short_header(sens_path, tmp_path):
    path = _corrupt_copy(sens_path, tmp_path, lambda d: d.__delitem__(slice(100, None)))
    with pytest.raises(DatasetError, match="truncated .sens file: the calibration matrices"):
        len(ScanNetReader(path))


def test_short_frame(sens_path, tmp_path):
    color_start, color_bytes, depth_bytes = _frame0_offsets(sens_path)
    cut = color_start + color_bytes + depth_bytes + 96 + 10  # inside frame 1's colour
    path = _corrupt_copy(sens_path, tmp_path, lambda d: d.__delitem__(slice(cut, None)))
    frames = ScanNetReader(path).frames()
    assert next(frames).frame_id == 0
    with pytest.raises(DatasetError, match="scene0001_00.sens: truncated .sens file: frame 1 needs"):
        next(frames)


def test_corrupt_zlib_depth(sens_path, tmp_path):
    color_start, color_bytes, _ = _frame0_offsets(sens_path)
    start = color_start + color_bytes

    def scramble(d):
        d[start:start + 2] = b"\x00\x00"  # not a zlib header

    path = _corrupt_copy(sens_path, tmp_path, scramble)
    with pytest.raises(DatasetError, match="frame 0: corrupt zlib depth stream"):
        list(ScanNetReader(path).frames())


def test_colour_that_does_not_decode(sens_path, tmp_path):
    color_start, color_bytes, _ = _frame0_offsets(sens_path)

    def scramble(d):
        d[color_start:color_start + color_bytes] = b"\x00" * color_bytes

    path = _corrupt_copy(sens_path, tmp_path, scramble)
    with pytest.raises(DatasetError, match=r"\(frame 0\): colour image does not decode"):
        list(ScanNetReader(path).frames())


def test_empty_sens(tmp_path):
    path = tmp_path / "scene0002_00.sens"
    K = intrinsics_matrix(100, 100, 50, 40)
    assert write_sens(path, [], K_color=K, K_depth=K, color_size=(100, 80), depth_size=(100, 80)) == 0
    reader = ScanNetReader(path)
    assert len(reader) == 0
    with pytest.raises(DatasetError, match="empty sequence"):
        list(reader.frames())


def test_mismatched_frame_size_in_sens(tmp_path):
    path = tmp_path / "scene0003_00.sens"
    K = intrinsics_matrix(20, 20, 8, 6)
    jpegs = [cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes() for w, h in ((16, 12), (20, 12))]
    records = [(np.eye(4), jpeg, np.zeros((12, 16), np.uint16), 0, 0) for jpeg in jpegs]
    write_sens(path, records, K_color=K, K_depth=K, color_size=(16, 12), depth_size=(16, 12))
    frames = ScanNetReader(path).frames()
    assert next(frames).color.shape == (12, 16, 3)
    with pytest.raises(DatasetError, match=r"scene0003_00.sens: frame 1: colour is 20x12, header says 16x12"):
        next(frames)


def test_export_missing_pose_file(seq, tmp_path):
    path = write_layout(seq, tmp_path, "scannet")
    (path / "pose" / "3.txt").unlink()
    with pytest.raises(DatasetError, match=r"pose/3.txt: pose file is missing for frame 3"):
        list(ScanNetReader(path).frames())


def test_export_pose_not_4x4(seq, tmp_path):
    path = write_layout(seq, tmp_path, "scannet")
    (path / "pose" / "1.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"pose/1.txt: pose must be a 4x4 matrix, got shape 3x4"):
        list(ScanNetReader(path).frames())


def test_export_image_that_does_not_decode(seq, tmp_path):
    path = write_layout(seq, tmp_path, "scannet")
    (path / "depth" / "4.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=r"depth/4.png: depth image does not decode"):
        list(ScanNetReader(path).frames())


def test_export_mismatched_frame_size(seq, tmp_path):
    path = write_layout(seq, tmp_path, "scannet")
    write_u16_png(path / "depth" / "3.png", np.zeros((60, 80), np.uint16))
    with pytest.raises(DatasetError, match=r"depth/3.png: depth image is 80x60, but the scan's first frame is 160x120"):
        list(ScanNetReader(path).frames())


def test_export_empty_sequence(seq, tmp_path):
    path = write_layout(seq, tmp_path, "scannet")
    for jpg in (path / "color").glob("*.jpg"):
        jpg.unlink()
    with pytest.raises(DatasetError, match="empty sequence: no color/N.jpg frames"):
        list(ScanNetReader(path).frames())


# ----------------------------------------------------------------------------------- colour resampling
def test_resample_color_to_depth_shift_is_exact():
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    K_color = intrinsics_matrix(50.0, 50.0, 50.0, 30.0)
    K_depth = intrinsics_matrix(50.0, 50.0, 40.0, 30.0)  # same focal, principal point 10 px to the left
    out = resample_color_to_depth(color, K_color, K_depth, (70, 60))
    np.testing.assert_array_equal(out[:, :70], color[:, 10:80])


def test_resample_color_to_depth_scaled_camera_matches_a_linear_ramp():
    # colour camera at twice the resolution: p_c = K_c K_d^-1 p_d = (2 u + 0.5, 2 v + 0.5)
    K_depth = intrinsics_matrix(100.0, 100.0, 39.5, 29.5)
    K_color = intrinsics_matrix(200.0, 200.0, 79.5, 59.5)
    u, v = np.meshgrid(np.arange(160.0), np.arange(120.0))
    color = np.stack([u, v, u + v], axis=-1).clip(0, 255).astype(np.uint8)
    out = resample_color_to_depth(color, K_color, K_depth, (80, 60)).astype(float)
    ud, vd = np.meshgrid(np.arange(80.0), np.arange(60.0))
    inner = (slice(1, -1), slice(1, -1))
    np.testing.assert_allclose(out[..., 0][inner], (2 * ud + 0.5)[inner], atol=0.51)
    np.testing.assert_allclose(out[..., 1][inner], (2 * vd + 0.5)[inner], atol=0.51)


def test_resample_color_to_depth_rejects_bad_input():
    with pytest.raises(InputError, match="color"):
        resample_color_to_depth(np.zeros((4, 4)), np.eye(3), np.eye(3), (4, 4))
    with pytest.raises(InputError, match="size"):
        resample_color_to_depth(np.zeros((4, 4, 3), np.uint8), np.eye(3), np.eye(3), (0, 4))
