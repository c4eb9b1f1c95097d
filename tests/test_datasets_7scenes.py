"""7-Scenes reader: synthetic sequences with known answers, the real RedKitchen frames, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.datasets import SevenScenesReader, sevenscenes_split
from cnmprep.datasets.imageio import depth_from_mm, depth_to_mm, read_u16_png, write_color, write_u16_png
from cnmprep.errors import DatasetError
from cnmprep.synth import SynthConfig, generate_sequence, write_layout
from cnmprep.synth.layouts import sevenscenes_number

CFG = SynthConfig(seed=6, num_frames=4, width=160, height=120, invalid_pose_frames=(1,))


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(CFG)


@pytest.fixture
def seq_dir(seq, tmp_path):
    return write_layout(seq, tmp_path, "7scenes", scan_name="kitchen_seq-02")


def test_synthetic_sequence_reads_back_exactly(seq, seq_dir):
    reader = SevenScenesReader(seq_dir)
    assert seq_dir.name == "seq-02" and seq_dir.parent.name == "kitchen"
    assert reader.name == "kitchen_seq-02" and len(reader) == 4
    frames = list(reader.frames())
    for frame, truth in zip(frames, seq.frames):
        assert frame.frame_id == truth.frame_id
        np.testing.assert_array_equal(frame.color, truth.color)  # PNG: lossless
        np.testing.assert_array_equal(frame.depth, depth_to_mm(truth.depth).astype(np.float32) / np.float32(1000))
        np.testing.assert_array_equal(frame.K_depth, [[146.25, 0, 79.625], [0, 146.25, 59.625], [0, 0, 1]])
        np.testing.assert_array_equal(frame.K_color, frame.K_depth)
        if truth.pose_valid:
            np.testing.assert_array_equal(frame.cam_to_world, np.vectorize(lambda x: float(sevenscenes_number(x)))(
                truth.cam_to_world))
        else:
            assert np.all(np.isnan(frame.cam_to_world))
    assert [f.frame_id for f in reader.frames(every=2)] == [0, 2]


def test_both_invalid_depth_codes_are_written_and_read_as_zero(seq, seq_dir):
    raw = read_u16_png(seq_dir / "frame-000000.depth.png")
    assert np.any(raw == 65535) and np.any(raw == 0)
    depth = next(SevenScenesReader(seq_dir).frames()).depth
    np.testing.assert_array_equal(depth == 0, (raw == 0) | (raw == 65535))


def test_pose_text_format_matches_the_dataset(seq_dir):
    text = (seq_dir / "frame-000000.pose.txt").read_bytes().decode()
    lines = text.split("\r\n")
    assert len(lines) == 5 and lines[-1] == ""
    assert lines[3].split("\t")[:4] == [f"{'0.0000000e+000':>16}"] * 3 + [f"{'1.0000000e+000':>16}"]
    assert sevenscenes_number(0.70352107) == "7.0352107e-001"
    assert sevenscenes_number(-3.4388667e-12) == "-3.4388667e-012"


def test_split_files(seq, tmp_path):
    write_layout(seq, tmp_path, "7scenes", scan_name="kitchen_seq-03", split="test")
    write_layout(seq, tmp_path, "7scenes", scan_name="kitchen_seq-01")
    write_layout(seq, tmp_path, "7scenes", scan_name="kitchen_seq-02", split="train")
    assert (tmp_path / "kitchen" / "TrainSplit.txt").read_text() == "sequence1\nsequence2\n"
    assert sevenscenes_split(tmp_path / "kitchen") == {"train": ["kitchen_seq-01", "kitchen_seq-02"],
                                                       "test": ["kitchen_seq-03"]}
    (tmp_path / "kitchen" / "TestSplit.txt").write_text("sequence3\nseq 4\n")
    with pytest.raises(DatasetError, match=r"TestSplit.txt: line 2: expected 'sequenceN', got 'seq 4'"):
        sevenscenes_split(tmp_path / "kitchen")
    with pytest.raises(DatasetError, match="TrainSplit.txt: 7-Scenes split file is missing"):
        sevenscenes_split(tmp_path)


def test_discover_finds_sequences_of_a_root_and_of_a_scene(seq, tmp_path):
    write_layout(seq, tmp_path, "7scenes", scan_name="kitchen_seq-01")
    write_layout(seq, tmp_path, "7scenes", scan_name="office_seq-04")
    assert SevenScenesReader.discover(tmp_path) == [tmp_path / "kitchen" / "seq-01", tmp_path / "office" / "seq-04"]
    assert SevenScenesReader.discover(tmp_path / "office") == [tmp_path / "office" / "seq-04"]
    assert SevenScenesReader.detect(tmp_path / "office" / "seq-04") and not SevenScenesReader.detect(tmp_path)


# ------------------------------------------------------------------------------------------ real data
def test_real_redkitchen_frames(sevenscenes_seq):
    reader = SevenScenesReader(sevenscenes_seq)
    assert reader.name == "redkitchen_seq-01" and len(reader) == 50
    frames = list(reader.frames())
    assert [f.frame_id for f in frames] == list(range(150, 200))
    first = frames[0]
    assert first.color.shape == (480, 640, 3) and first.depth.shape == (480, 640)
    np.testing.assert_array_equal(first.K_depth, [[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    np.testing.assert_array_equal(first.cam_to_world[0], [7.0352107e-001, 3.1905547e-001, -6.3492483e-001,
                                                          -9.1287065e-001])
    np.testing.assert_array_equal(first.cam_to_world[3], [0, 0, 0, 1])
    assert all(f.pose_valid for f in frames)
    raw = read_u16_png(sevenscenes_seq / "frame-000150.depth.png")
    assert first.depth[240, 320] == np.float32(raw[240, 320]) / np.float32(1000)
    zero_fraction = np.mean([np.mean(f.depth == 0) for f in frames])
    assert 0.05 < zero_fraction < 0.15
    raw163 = read_u16_png(sevenscenes_seq / "frame-000163.depth.png")  # a frame with 65535 codes
    assert np.any(raw163 == 65535)
    assert np.all(frames[13].depth[raw163 == 65535] == 0) and max(f.depth.max() for f in frames) < 10.0
    assert 0.15 < np.linalg.norm(frames[-1].cam_to_world[:3, 3] - first.cam_to_world[:3, 3]) < 0.35


# ------------------------------------------------------------------------------------------ bad input
def test_missing_pose_file(seq_dir):
    (seq_dir / "frame-000002.pose.txt").unlink()
    with pytest.raises(DatasetError, match=r"frame-000002.pose.txt: pose file is missing for frame 2"):
        list(SevenScenesReader(seq_dir).frames())


def test_pose_not_4x4(seq_dir):
    (seq_dir / "frame-000003.pose.txt").write_text("1\t0\t0\n0\t1\t0\n0\t0\t1\n")
    with pytest.raises(DatasetError, match=r"frame-000003.pose.txt: pose must be a 4x4 matrix, got shape 3x3"):
        list(SevenScenesReader(seq_dir).frames())


def test_pose_with_text_garbage(seq_dir):
    (seq_dir / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 x\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"frame-000000.pose.txt: contains a value that is not a number"):
        list(SevenScenesReader(seq_dir).frames())


def test_colour_that_does_not_decode(seq_dir):
    (seq_dir / "frame-000001.color.png").write_bytes(b"\x89PNG truncated")
    with pytest.raises(DatasetError, match=r"frame-000001.color.png: colour image does not decode"):
        list(SevenScenesReader(seq_dir).frames())


def test_depth_that_is_not_16_bit(seq_dir):
    write_color(seq_dir / "frame-000001.depth.png", np.zeros((120, 160, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"frame-000001.depth.png: depth image must be single-channel uint16"):
        list(SevenScenesReader(seq_dir).frames())


def test_mismatched_frame_size(seq_dir):
    write_color(seq_dir / "frame-000002.color.png", np.zeros((60, 80, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"frame-000002.color.png: colour image is 80x60, but the scan's first "
                                           r"frame is 160x120"):
        list(SevenScenesReader(seq_dir).frames())


def test_missing_depth_image(seq_dir):
    (seq_dir / "frame-000003.depth.png").unlink()
    with pytest.raises(DatasetError, match=r"frame-000003.depth.png: depth image is missing"):
        list(SevenScenesReader(seq_dir).frames())


def test_empty_sequence(tmp_path):
    empty = tmp_path / "stairs" / "seq-01"
    empty.mkdir(parents=True)
    reader = SevenScenesReader(empty)
    assert SevenScenesReader.detect(empty) and len(reader) == 0
    with pytest.raises(DatasetError, match=r"seq-01: empty sequence: no frame-XXXXXX.color.png files"):
        list(reader.frames())


def test_depth_png_written_by_another_tool_decodes(tmp_path):
    # 65535 and 0 both invalid, other values in mm
    raw = np.array([[0, 1, 65535], [1500, 65534, 2]], np.uint16)
    write_u16_png(tmp_path / "d.png", raw)
    np.testing.assert_array_equal(depth_from_mm(read_u16_png(tmp_path / "d.png"), (0, 65535)),
                                  np.array([[0, 0.001, 0], [1.5, 65.534, 0.002]], np.float32))
