"""TUM RGB-D reader: association, depth scale, quaternion convention, intrinsics, real frame, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.main import cli
from cnmprep.datasets import TumReader, detect_dataset, find_scans
from cnmprep.datasets.imageio import read_u16_png
from cnmprep.datasets.tum import TUM_INTRINSICS, associate, sensor_of, tum_pose
from cnmprep.errors import DatasetError, InputError
from cnmprep.formats.reader import open_shard
from cnmprep.geometry.camera import quaternion_to_rotation, rotation_to_quaternion
from cnmprep.synth import SynthConfig, generate_sequence, write_layout
from cnmprep.synth.layouts import tum_config_intrinsics, tum_timestamps

NAME = "rgbd_dataset_freiburg2_desk"
CFG = SynthConfig(seed=4, num_frames=6, width=160, height=120, invalid_pose_frames=(4,),
                  **tum_config_intrinsics(NAME, (160, 120)))


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(CFG)


@pytest.fixture
def seq_dir(seq, tmp_path):
    return write_layout(seq, tmp_path, "tum", scan_name=NAME)


def test_quaternion_convention_literal_values():
    # 90 degrees about z: (qx, qy, qz, qw) = (0, 0, sin 45, cos 45) maps x to y
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_rotation(np.array([0.0, 0.0, s, s])),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    # 180 degrees about x: (1, 0, 0, 0)
    np.testing.assert_array_equal(quaternion_to_rotation(np.array([1.0, 0.0, 0.0, 0.0])), np.diag([1.0, -1.0, -1.0]))
    # w last: (0, 0, 0, 1) is the identity, and a quaternion off unit by rounding is normalised
    np.testing.assert_array_equal(quaternion_to_rotation(np.array([0.0, 0.0, 0.0, 1.0])), np.eye(3))
    np.testing.assert_allclose(quaternion_to_rotation(np.array([0.0, 0.0, 0.0, 1.001])), np.eye(3), atol=1e-12)
    # a TUM groundtruth line (fr1/xyz, first pose): tx ty tz qx qy qz qw
    pose = tum_pose(np.array([1.3405, 0.6266, 1.6575, 0.6574, 0.6126, -0.2949, -0.3248]))
    np.testing.assert_allclose(pose[:3, 3], [1.3405, 0.6266, 1.6575])
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-3)
    np.testing.assert_allclose(pose[2, 0], 2 * (0.6574 * -0.2949 - 0.6126 * -0.3248) / 0.99998, rtol=1e-3)
    rng = np.random.default_rng(0)
    for _ in range(20):  # round trip through every branch of the conversion
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(rotation_to_quaternion(quaternion_to_rotation(q)), q, atol=1e-12)
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0, 0, 1], [0.0, 0.0, 0.0, 2.0]):
        with pytest.raises(InputError, match="unit quaternion"):
            quaternion_to_rotation(np.array(bad, dtype=np.float64))
    assert tum_pose(np.array([1e30, 0, 0, 0, 0, 0, 1.0])) is None  # absurd translation
    assert tum_pose(np.array([0, 0, 0, 0, 0, 0, 3.0])) is None  # not a unit quaternion


def test_association_nearest_first_each_once():
    a = [0.00, 0.033, 0.066, 0.100]
    b = [0.005, 0.030, 0.031, 0.2]
    # 0.033 takes 0.031 (closest), 0.000 takes 0.005; 0.066 is 0.035 from 0.031: beyond 0.02
    assert associate(a, b, 0.02) == [(0, 0), (1, 2)]
    assert associate(a, b, 0.5) == [(0, 0), (1, 2), (2, 1), (3, 3)]
    with pytest.raises(InputError):
        associate(a, b, -1)


def test_sensor_from_name():
    assert sensor_of("rgbd_dataset_freiburg1_xyz") == "freiburg1"
    assert sensor_of("fr3_long_office") == "freiburg3"
    assert sensor_of("rgbd_dataset_freiburg2_pioneer_360") == "freiburg2"
    assert sensor_of("my_sequence") is None and sensor_of("fr12") is None


def test_synthetic_sequence_exact(seq, seq_dir):
    assert detect_dataset(seq_dir) == "tum"
    reader = TumReader(seq_dir)
    assert reader.name == NAME and len(reader) == 5  # the middle colour image has no depth partner
    frames = list(reader.frames())
    rgb, _, _ = tum_timestamps(seq)
    assert [f.frame_id for f in frames] == [0, 1, 2, 4, 5]
    assert reader.unmatched == {"rgb": 1, "depth": 1, "pose": 0, "bad_pose": 1}  # frame 4's pose line is nan
    K = tum_config_intrinsics(NAME, (160, 120))
    fx, fy, cx, cy = TUM_INTRINSICS["freiburg2"]
    assert K["fx"] == pytest.approx(fx / 4) and K["cy"] == pytest.approx((cy + 0.5) / 4 - 0.5)
    for frame in frames:
        i = frame.frame_id
        truth = seq.frames[i]
        expected = (np.rint(truth.depth.astype(np.float64) * 5000).astype(np.uint16).astype(np.float32)
                    / np.float32(5000))
        np.testing.assert_array_equal(frame.depth, expected)  # value / 5000 m
        np.testing.assert_allclose(frame.K_depth, seq.K, atol=1e-12)
        assert frame.timestamp == pytest.approx(rgb[i], abs=1e-6)
        assert frame.color_jpeg is None  # PNG colour: lossless source
        np.testing.assert_array_equal(frame.color, truth.color)
        if truth.pose_valid:
            np.testing.assert_allclose(frame.cam_to_world, truth.cam_to_world, atol=1e-12)
        else:
            assert np.all(np.isnan(frame.cam_to_world))
    assert [f.frame_id for f in reader.frames(every=2)] == [0, 2, 5]


def test_real_tum_frame_depth_scale(tum_frame, tmp_path):
    seq_dir = tmp_path / "rgbd_dataset_freiburg1_real"
    (seq_dir / "rgb").mkdir(parents=True)
    (seq_dir / "depth").mkdir()
    (seq_dir / "rgb" / "1.000000.png").symlink_to(tum_frame / "TUM_color.png")
    (seq_dir / "depth" / "1.010000.png").symlink_to(tum_frame / "TUM_depth.png")
    (seq_dir / "rgb.txt").write_text("# color images\n1.000000 rgb/1.000000.png\n")
    (seq_dir / "depth.txt").write_text("# depth maps\n1.010000 depth/1.010000.png\n")
    (seq_dir / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n1.0040 0.1 0.2 0.3 0 0 0 1\n")
    (frame,) = TumReader(seq_dir).frames()
    raw = read_u16_png(tum_frame / "TUM_depth.png")
    np.testing.assert_array_equal(frame.depth, raw.astype(np.float32) / np.float32(5000))
    assert frame.depth[240, 320] == np.float32(10920 / 5000) and frame.depth[100, 100] == np.float32(2.241)
    valid = frame.depth[frame.depth > 0]
    assert 0.807 < valid.size / frame.depth.size < 0.809 and valid.max() == np.float32(46655 / 5000)
    assert float(np.median(valid)) == pytest.approx(2.415, abs=1e-3)
    np.testing.assert_allclose(frame.K_depth, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    np.testing.assert_array_equal(frame.cam_to_world[:3, 3], [0.1, 0.2, 0.3])
    assert frame.color.shape == (480, 640, 3)


def test_intrinsics_override_and_unknown_sensor(seq, tmp_path):
    path = write_layout(seq, tmp_path, "tum", scan_name=NAME)
    renamed = path.rename(tmp_path / "my_sequence")
    with pytest.raises(DatasetError, match="tells no sensor.*--intrinsics"):
        next(TumReader(renamed).frames())
    reader = TumReader(renamed, intrinsics=(100.0, 101.0, 80.0, 60.0))
    np.testing.assert_array_equal(next(reader.frames()).K_depth, [[100, 0, 80], [0, 101, 60], [0, 0, 1]])
    with pytest.raises(DatasetError, match="do not fit"):
        next(TumReader(renamed, intrinsics=(100.0, 100.0, 500.0, 60.0)).frames())
    for bad in ((np.nan, 1, 1, 1), (0, 1, 1, 1), (1, 2, 3)):
        with pytest.raises(InputError, match="intrinsics"):
            TumReader(renamed, intrinsics=bad)


def test_bad_files_named(seq, seq_dir):
    (seq_dir / "groundtruth.txt").write_text("1.0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"groundtruth.txt: line 1: expected 8 numbers"):
        next(TumReader(seq_dir).frames())
    (seq_dir / "groundtruth.txt").unlink()
    with pytest.raises(DatasetError, match="groundtruth.txt: pose file is missing"):
        next(TumReader(seq_dir).frames())
    (seq_dir / "rgb.txt").write_text("# x\n1.0 ../../etc/passwd\n")
    with pytest.raises(DatasetError, match="must be relative, inside the sequence"):
        TumReader(seq_dir).associations()
    (seq_dir / "rgb.txt").write_text("nan rgb/a.png\n")
    with pytest.raises(DatasetError, match="rgb.txt: line 1: timestamp 'nan' is not a finite number"):
        len(TumReader(seq_dir))


def test_convert_cli_reports_unmatched_and_takes_intrinsics(seq, tmp_path):
    raw = tmp_path / "raw"
    write_layout(seq, raw, "tum", scan_name=NAME)
    out = tmp_path / "shards"
    result = CliRunner().invoke(cli, ["convert", str(raw), "-o", str(out), "--dataset", "tum", "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert "1 colour without depth, 1 depth without colour, 0 frames without a pose, 1 with an absurd pose" in \
        result.output
    with open_shard(out / f"{NAME}.h5") as shard:
        assert len(shard) == 5 and shard.color_encoding == "png"  # lossless source stored losslessly
        assert shard.pose_valid.tolist() == [True, True, True, False, True]
        np.testing.assert_array_equal(shard[0]["color"], seq.frames[0].color)
    (reader,) = find_scans(raw)
    assert isinstance(reader, TumReader)
    result = CliRunner().invoke(cli, ["convert", str(raw), "-o", str(tmp_path / "o2"), "--intrinsics", "1,2,3",
                                      "--workers", "1"])
    assert result.exit_code == 2 and "FX,FY,CX,CY" in result.output
    seven = tmp_path / "seven"
    write_layout(generate_sequence(SynthConfig(seed=1, num_frames=2, width=64, height=48)), seven, "7scenes")
    result = CliRunner().invoke(cli, ["convert", str(seven), "-o", str(tmp_path / "o3"), "--intrinsics",
                                      "50,50,32,24", "--workers", "1"])
    assert result.exit_code == 1 and "--intrinsics applies to TUM RGB-D sequences only" in result.output
