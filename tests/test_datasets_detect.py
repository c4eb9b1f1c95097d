"""Dataset detection and scan discovery: roots, single scans, .sens files, splits, wrong --dataset."""

from __future__ import annotations

import pytest

from cnmprep.datasets import (
    READERS,
    ScanNetReader,
    SevenScenesReader,
    SimpleReconReader,
    Sun3dReader,
    TumReader,
    detect_dataset,
    find_scans,
    reader_for,
)
from cnmprep.errors import DatasetError, InputError
from cnmprep.synth import SynthConfig, generate_sequence, write_layout


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    seq = generate_sequence(SynthConfig(seed=0, num_frames=2, width=32, height=24, color_width=40, color_height=30))
    base = tmp_path_factory.mktemp("mixed")
    write_layout(seq, base / "scannet" / "scans", "scannet-sens", scan_name="scene0001_00")
    write_layout(seq, base / "scannet" / "scans", "scannet-sens", scan_name="scene0002_01")
    write_layout(seq, base / "scannet" / "exports", "scannet", scan_name="scene0003_00")
    write_layout(seq, base / "7scenes", "7scenes", scan_name="chess_seq-01")
    write_layout(seq, base / "7scenes", "7scenes", scan_name="chess_seq-02", split="test")
    write_layout(seq, base / "sun3d" / "harvard", "sun3d", scan_name="hv_c5_1")
    (base / "notes").mkdir()
    (base / "notes" / "readme.txt").write_text("nothing to see")
    return base


def test_readers_table():
    assert READERS == {"scannet": ScanNetReader, "7scenes": SevenScenesReader, "sun3d": Sun3dReader,
                       "tum": TumReader, "simplerecon": SimpleReconReader}


def test_root_with_every_dataset(root):
    scans = find_scans(root)
    assert [(r.dataset, r.name) for r in scans] == [
        ("7scenes", "chess_seq-01"), ("7scenes", "chess_seq-02"), ("scannet", "scene0001_00"),
        ("scannet", "scene0002_01"), ("scannet", "scene0003_00"), ("sun3d", "hv_c5_1")]
    assert scans[2].path == root / "scannet" / "scans" / "scene0001_00" / "scene0001_00.sens"
    assert scans[4].path == root / "scannet" / "exports" / "scene0003_00"


def test_root_restricted_to_one_dataset_and_a_split(root):
    assert [r.name for r in find_scans(root, dataset="scannet")] == ["scene0001_00", "scene0002_01", "scene0003_00"]
    assert [r.name for r in find_scans(root, split_names=["scene0002_01", "chess_seq-02", "absent"])] == [
        "chess_seq-02", "scene0002_01"]
    assert [r.name for r in find_scans(root / "7scenes", split=["chess_seq-01\n"])] == ["chess_seq-01"]
    with pytest.raises(DatasetError, match=r"none of its 6 scans is in the split \(1 names\)"):
        find_scans(root, split_names=["scene9999_00"])


def test_single_scans(root):
    sens = root / "scannet" / "scans" / "scene0001_00" / "scene0001_00.sens"
    for path, kind, name in ((sens, ScanNetReader, "scene0001_00"),
                             (sens.parent, ScanNetReader, "scene0001_00"),
                             (root / "scannet" / "exports" / "scene0003_00", ScanNetReader, "scene0003_00"),
                             (root / "7scenes" / "chess" / "seq-02", SevenScenesReader, "chess_seq-02"),
                             (root / "sun3d" / "harvard" / "hv_c5_1", Sun3dReader, "hv_c5_1")):
        (reader,) = find_scans(path)
        assert type(reader) is kind and reader.name == name
        assert type(reader_for(path)) is kind
    assert detect_dataset(sens) == "scannet" and detect_dataset(root) is None


def test_a_scene_folder_of_7scenes_is_a_root(root):
    assert [r.name for r in find_scans(root / "7scenes" / "chess")] == ["chess_seq-01", "chess_seq-02"]


def test_wrong_dataset(root):
    seq_dir = root / "7scenes" / "chess" / "seq-01"
    with pytest.raises(DatasetError, match=r"seq-01: is not a scannet scan \(--dataset scannet\); it looks like "
                                           r"7scenes"):
        find_scans(seq_dir, dataset="scannet")
    with pytest.raises(DatasetError, match=r"7scenes: holds no sun3d scans \(--dataset sun3d\); it holds 7scenes"):
        find_scans(root / "7scenes", dataset="sun3d")
    with pytest.raises(InputError, match="dataset must be 'auto' or one of"):
        find_scans(root, dataset="nyu")


def test_path_matching_no_layout(root, tmp_path):
    with pytest.raises(DatasetError, match=r"notes: matches no known dataset layout and holds no scans"):
        find_scans(root / "notes")
    with pytest.raises(DatasetError, match=r"readme.txt: matches no known dataset layout"):
        find_scans(root / "notes" / "readme.txt")
    with pytest.raises(DatasetError, match=r"absent: does not exist"):
        find_scans(tmp_path / "absent")
