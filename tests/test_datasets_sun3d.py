"""SUN3D reader: bit-rotated depth, newest extrinsics, nearest-timestamp matching, real frame, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.datasets import Sun3dReader
from cnmprep.datasets.imageio import depth_to_mm, read_u16_png, sun3d_depth_decode, sun3d_depth_encode, write_u16_png
from cnmprep.datasets.sun3d import newest_extrinsics
from cnmprep.errors import DatasetError
from cnmprep.synth import SynthConfig, generate_sequence, write_layout
from cnmprep.synth.layouts import SUN3D_NEW_EXTRINSICS, sun3d_timestamps

CFG = SynthConfig(seed=8, num_frames=5, width=160, height=120, invalid_pose_frames=(4,))


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(CFG)


@pytest.fixture
def seq_dir(seq, tmp_path):
    return write_layout(seq, tmp_path, "sun3d", scan_name="hotel_umd_maryland")


def _mm_metres(frame):
    return depth_to_mm(frame.depth).astype(np.float32) / np.float32(1000)


def test_bit_rotation_round_trip_and_formula():
    mm = np.array([[0, 1, 1000, 8191, 8192, 65535]], np.uint16)
    encoded = sun3d_depth_encode(mm)
    np.testing.assert_array_equal(encoded, [[0, 8, 8000, 65528, 1, 65535]])
    v = encoded.astype(np.uint32)
    formula = (((v >> 3) | (v << 13)) & 0xFFFF) / 1000  # GUIDE's decoding
    np.testing.assert_array_equal(sun3d_depth_decode(encoded), formula.astype(np.float32))


def test_synthetic_sequence_with_nearest_timestamp_matching(seq, seq_dir):
    reader = Sun3dReader(seq_dir)
    assert reader.name == "hotel_umd_maryland" and len(reader) == 5
    assert len(list((seq_dir / "depth").glob("*.png"))) == 5  # one dropped, one extra before the first image
    frames = list(reader.frames())
    images, _ = sun3d_timestamps(seq)
    assert [f.frame_id for f in frames] == [0, 1, 2, 3, 4]
    for i, frame in enumerate(frames):
        shown = 1 if i == 2 else i  # frame 2's depth is missing: the nearest in time is frame 1's
        np.testing.assert_array_equal(frame.depth, _mm_metres(seq.frames[shown]))
        np.testing.assert_array_equal(frame.K_depth, seq.K)  # %.17g text: exact
        assert frame.timestamp == images[i] * 1e-6
        assert frame.color.shape == (120, 160, 3)
        if seq.frames[i].pose_valid:  # the newest extrinsics file, exact
            np.testing.assert_array_equal(frame.cam_to_world, seq.frames[i].cam_to_world)
        else:
            assert np.all(np.isnan(frame.cam_to_world))
    assert [f.frame_id for f in reader.frames(every=2)] == [0, 2, 4]


def test_newest_extrinsics_file_wins(seq_dir):
    assert newest_extrinsics(seq_dir).name == SUN3D_NEW_EXTRINSICS
    older = sorted((seq_dir / "extrinsics").glob("*.txt"))[0]
    assert older.name < SUN3D_NEW_EXTRINSICS and older.read_text() != newest_extrinsics(seq_dir).read_text()


def test_discover_and_detect(seq, tmp_path):
    write_layout(seq, tmp_path / "place_a", "sun3d", scan_name="seq_one")
    write_layout(seq, tmp_path / "place_b", "sun3d", scan_name="seq_two")
    assert Sun3dReader.discover(tmp_path) == [tmp_path / "place_a" / "seq_one", tmp_path / "place_b" / "seq_two"]
    assert Sun3dReader.detect(tmp_path / "place_a" / "seq_one") and not Sun3dReader.detect(tmp_path / "place_a")


def test_real_sun3d_depth_decodes_to_the_known_range(sun3d_frame):
    depth = sun3d_depth_decode(read_u16_png(sun3d_frame / "SUN_depth.png"))
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert depth[depth > 0].min() == pytest.approx(1.057, abs=1e-6)
    assert depth.max() == pytest.approx(9.870, abs=1e-6)
    assert 0.7 < np.mean(depth > 0) < 0.9


def test_missing_extrinsics(seq_dir):
    for f in (seq_dir / "extrinsics").glob("*.txt"):
        f.unlink()
    with pytest.raises(DatasetError, match=r"extrinsics: pose file is missing: no extrinsics/\*.txt"):
        list(Sun3dReader(seq_dir).frames())


def test_extrinsics_not_3x4_blocks(seq_dir):
    (seq_dir / "extrinsics" / SUN3D_NEW_EXTRINSICS).write_text("1 0 0 0\n0 1 0 0\n")
    with pytest.raises(DatasetError, match=r"pose must be 3x4 blocks, got 2 rows"):
        list(Sun3dReader(seq_dir).frames())


def test_fewer_poses_than_images(seq_dir):
    (seq_dir / "extrinsics" / SUN3D_NEW_EXTRINSICS).write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"has 1 poses for 5 images"):
        list(Sun3dReader(seq_dir).frames())


def test_image_that_does_not_decode(seq_dir):
    victim = sorted((seq_dir / "image").glob("*.jpg"))[1]
    victim.write_bytes(b"\xff\xd8 broken")
    with pytest.raises(DatasetError, match=rf"{victim.name}: colour image does not decode"):
        list(Sun3dReader(seq_dir).frames())


def test_missing_intrinsics(seq_dir):
    (seq_dir / "intrinsics.txt").unlink()
    with pytest.raises(DatasetError, match=r"intrinsics.txt: file is missing"):
        list(Sun3dReader(seq_dir).frames())


def test_empty_sequence(seq_dir):
    for f in (seq_dir / "image").glob("*.jpg"):
        f.unlink()
    with pytest.raises(DatasetError, match=r"image: empty sequence"):
        list(Sun3dReader(seq_dir).frames())


def test_mismatched_frame_size(seq_dir):
    victim = sorted((seq_dir / "depth").glob("*.png"))[3]
    write_u16_png(victim, np.zeros((60, 80), np.uint16))
    with pytest.raises(DatasetError, match=rf"{victim.name}: depth image is 80x60, but the scan's first frame is "
                                           r"160x120"):
        list(Sun3dReader(seq_dir).frames())
