"""Splits: scan lists, the CNMNet frame list reproduced as windows, the 7-Scenes protocol, malformed files."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.errors import DatasetError, InputError
from cnmprep.formats.splits import (
    SEVEN_SCENES_TEST_SEQUENCES,
    Split,
    load_split,
    read_split_file,
    restrict_split,
    seven_scenes_test_split,
)
from cnmprep.windows import FrameTable, WindowConfig, generate_windows


def moving_table(scan: str, ids) -> FrameTable:
    ids = np.asarray(list(ids), dtype=np.int64)
    poses = np.repeat(np.eye(4)[None], len(ids), axis=0)
    poses[:, 0, 3] = 0.01 * ids
    return FrameTable(scan=scan, shard=f"/s/{scan}.h5", frame_ids=ids, cam_to_world=poses,
                      pose_valid=np.ones(len(ids), bool), valid_depth=np.ones(len(ids)))


def test_scan_list_file(tmp_path):
    path = tmp_path / "mine.txt"
    path.write_text("# my scans\nscene0001_00\n\nscene0000_00\nscene0001_00\n")
    split = read_split_file(path)
    assert split.name == "mine" and split.scans == ("scene0001_00", "scene0000_00") and split.frames is None
    assert split.includes("scene0000_00") and not split.includes("scene0002_00")
    assert load_split(path).scans == split.scans


def test_frame_list_file(tmp_path):
    path = tmp_path / "frames.txt"
    path.write_text("b 20\na 10\nb 10\nb 20\n")
    split = read_split_file(path)
    assert split.scans == ("b", "a") and split.frames == {"b": (10, 20), "a": (10,)}


@pytest.mark.parametrize("text, message", [
    ("", "lists no scans"),
    ("# only a comment\n", "lists no scans"),
    ("scene0 10\nscene1\n", "line 2: expected 'scan frame'"),
    ("scene0\nscene1 10\n", "line 2: expected one scan name"),
    ("scene0 ten\n", "line 1: frame 'ten' is not an integer"),
    ("scene0 -10\n", "line 1: frame -10 is negative"),
    ("a b c\n", "line 1: expected 'scan' or 'scan frame', got 3 fields"),
])
def test_malformed_split_files_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "broken.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as info:
        read_split_file(path)
    assert str(path) in str(info.value)


def test_named_splits():
    assert load_split(None).scans is None and load_split(None).name == "all"
    split = load_split("7scenes-test")
    assert split.scans == SEVEN_SCENES_TEST_SEQUENCES and split.units == "position" and split.ref_step == 3
    scenes = [s.split("_")[0] for s in SEVEN_SCENES_TEST_SEQUENCES]
    assert len(SEVEN_SCENES_TEST_SEQUENCES) == 18
    assert {s: scenes.count(s) for s in set(scenes)} == {"chess": 2, "fire": 2, "heads": 1, "office": 4,
                                                        "pumpkin": 2, "redkitchen": 5, "stairs": 2}
    with pytest.raises(InputError, match="7scenes-test"):
        load_split("no-such-split")
    with pytest.raises(InputError, match="units"):
        Split(name="x", units="seconds")


def test_seven_scenes_protocol_on_named_tables():
    tables = [moving_table("redkitchen_seq-03", range(1000)), moving_table("stairs_seq-04", range(500)),
              moving_table("redkitchen_seq-01", range(1000))]  # a training sequence: not in the split
    windows, summary = generate_windows(tables, WindowConfig(), seven_scenes_test_split())
    assert [w.scan for w in windows] == ["redkitchen_seq-03", "stairs_seq-04"]
    assert windows[1].refs.tolist() == [i for i in range(10, 490) if i % 3 == 0]
    assert windows[1].sources[0].tolist() == [22, 2]
    assert summary.scans_not_in_split == 1 and len(summary.split_scans_without_shard) == 16


def test_official_scannet_lists(reference_dir):
    splits = {name: read_split_file(reference_dir / "splits" / f"scannetv2_{name}.txt")
              for name in ("train", "val", "test")}
    assert {k: len(v.scans) for k, v in splits.items()} == {"train": 1201, "val": 312, "test": 100}
    assert splits["train"].name == "scannetv2_train" and splits["val"].scans[0] == "scene0568_00"
    assert not set(splits["train"].scans) & set(splits["val"].scans)
    assert splits["test"].scans[0] == "scene0707_00"


def test_cnmnet_training_list_reproduced_as_windows(reference_dir):
    split = read_split_file(reference_dir / "splits" / "cnmnet_train_list.txt")
    assert len(split.scans) == 882 and sum(len(f) for f in split.frames.values()) == 52084
    assert all(f % 10 == 0 for frames in split.frames.values() for f in frames)
    first = split.scans[:3]
    assert first[0] == "scene0000_00" and split.frames["scene0000_00"][:2] == (40, 50)
    tables = [moving_table(s, range(max(split.frames[s]) + 11)) for s in first]
    lost = split.frames[first[1]][0]  # a lost-tracking pose in the second scan, and a missing frame in the third
    tables[1].cam_to_world[lost] = np.nan
    tables[1].pose_valid[lost] = False
    tables[2] = moving_table(first[2], [i for i in range(max(split.frames[first[2]]) + 11)
                                        if i != split.frames[first[2]][-1] + 10])
    windows, summary = generate_windows(tables, WindowConfig(), split)
    listed = sum(len(split.frames[s]) for s in first)
    assert listed == summary.counters["candidates"] == 674
    assert split.frames["scene0000_01"][:2] == (1040, 1050)  # pose 1040 is lost: windows 1040 and 1050 drop
    assert summary.counters["invalid_pose"] == 2
    assert summary.counters["missing_frames"] == 1
    assert summary.counters["kept"] == listed - summary.counters["invalid_pose"] - 1
    assert len(summary.split_scans_without_shard) == 882 - 3
    got = {(w.scan, r) for w in windows for r in w.refs.tolist()}
    assert got <= {(s, f) for s in first for f in split.frames[s]}
    for w in windows:
        np.testing.assert_array_equal(w.sources, np.stack([w.refs + 10, w.refs - 10], axis=1))


def test_restrict_split():
    every = restrict_split(load_split(None), ["b", "a", "b"])
    assert every.name == "scans" and every.scans == ("b", "a")
    seven = restrict_split(seven_scenes_test_split(), ["heads_seq-01", "heads_seq-02"])
    assert seven.name == "7scenes-test" and seven.scans == ("heads_seq-01",) and seven.units == "position"
    frames = restrict_split(Split(name="f", scans=("x", "y"), frames={"x": (10,), "y": (20,)}), ["y"])
    assert frames.frames == {"y": (20,)}
    with pytest.raises(InputError, match="at least one"):
        restrict_split(every, [])
