"""Frame windows: source order, every filter with its counter, the output files, the CLI, real 7-Scenes data."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.make_windows import command
from cnmprep.errors import InputError
from cnmprep.formats.splits import Split, seven_scenes_test_split
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import pose_distance
from cnmprep.windows import (
    FrameTable,
    WindowConfig,
    generate_windows,
    pose_distances,
    read_frame_table,
    read_windows,
    settings_path,
    window_lines,
    window_records,
    windows_for_table,
    write_windows,
)


def translation_pose(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


def make_table(ids, scan: str = "scanA", xs=None, invalid=(), valid_depth=None) -> FrameTable:
    """Camera moving along x by 0.01 m per frame id (pose distance = 0.01 |id_a - id_b|) unless ``xs``."""
    ids = np.asarray(list(ids), dtype=np.int64)
    xs = 0.01 * ids if xs is None else np.asarray(xs, dtype=np.float64)
    poses = np.stack([translation_pose(x) for x in xs])
    pose_valid = np.ones(len(ids), dtype=bool)
    for fid in invalid:
        poses[ids == fid] = np.nan
        pose_valid[ids == fid] = False
    valid = np.ones(len(ids)) if valid_depth is None else np.asarray(valid_depth, dtype=np.float64)
    return FrameTable(scan=scan, shard=f"/data/shards/{scan}.h5", frame_ids=ids, cam_to_world=poses,
                      pose_valid=pose_valid, valid_depth=valid)


def window_list(windows) -> list[tuple[int, list[int]]]:
    return [(int(r), [int(s) for s in src]) for r, src in zip(windows.refs, windows.sources)]


# --- configuration and source order -----------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, offsets", [
    ({}, (10, -10)),
    ({"views": 5}, (10, -10, 20, -20)),
    ({"views": 7, "interval": 5}, (5, -5, 10, -10, 15, -15)),
    ({"reference": "last"}, (-10, -20)),
    ({"reference": "last", "views": 5, "interval": 3}, (-3, -6, -9, -12)),
])
def test_source_offsets_order(kwargs, offsets):
    assert WindowConfig(**kwargs).source_offsets() == offsets


@pytest.mark.parametrize("kwargs, message", [
    ({"views": 4}, "odd number of views"),
    ({"interval": 0}, "interval"),
    ({"reference": "first"}, "reference"),
    ({"min_valid_depth": 1.5}, "min_valid_depth"),
    ({"min_motion": 0.2, "max_motion": 0.1}, "max_motion"),
    ({"stride": 0}, "stride"),
])
def test_bad_config_raises_input_error(kwargs, message):
    with pytest.raises(InputError, match=message):
        WindowConfig(**kwargs)


def test_middle_reference_windows_and_missing_counter():
    result = windows_for_table(make_table(range(50)), WindowConfig())
    assert window_list(result) == [(r, [r + 10, r - 10]) for r in range(10, 40)]
    assert result.counters == {"candidates": 50, "missing_frames": 20, "invalid_pose": 0, "low_valid_depth": 0,
                               "too_little_motion": 0, "too_much_motion": 0, "kept": 30}
    np.testing.assert_allclose(result.motion, 0.1, atol=1e-12)


def test_last_reference_windows():
    result = windows_for_table(make_table(range(50)), WindowConfig(reference="last", views=3))
    assert window_list(result) == [(r, [r - 10, r - 20]) for r in range(20, 50)]


def test_five_views_and_stride():
    result = windows_for_table(make_table(range(100)), WindowConfig(views=5, stride=10))
    assert window_list(result) == [(r, [r + 10, r - 10, r + 20, r - 20]) for r in range(20, 80, 10)]
    assert result.counters["candidates"] == 10 and result.counters["missing_frames"] == 4


# --- filters -------------------------------------------------------------------------------------------

def test_invalid_pose_drops_every_window_touching_it():
    result = windows_for_table(make_table(range(50), invalid=(25,)), WindowConfig())
    refs = [r for r, _ in window_list(result)]
    assert 15 not in refs and 25 not in refs and 35 not in refs
    assert result.counters["invalid_pose"] == 3 and result.counters["kept"] == 27


def test_non_finite_pose_flagged_valid_is_still_invalid():
    table = make_table(range(50))
    table.cam_to_world[25] = -np.inf  # ScanNet's lost-tracking poses, with a wrong flag
    table = FrameTable(table.scan, table.shard, table.frame_ids, table.cam_to_world, np.ones(50, bool),
                       table.valid_depth)
    assert windows_for_table(table, WindowConfig()).counters["invalid_pose"] == 3
    table.cam_to_world[25] = 0.0  # finite but singular: unusable, counted, never a crash
    table = FrameTable(table.scan, table.shard, table.frame_ids, table.cam_to_world, np.ones(50, bool),
                       table.valid_depth)
    assert windows_for_table(table, WindowConfig()).counters["invalid_pose"] == 3


def test_frame_missing_from_the_shard():
    ids = [i for i in range(50) if i != 25]
    result = windows_for_table(make_table(ids), WindowConfig())
    assert result.counters["candidates"] == 49
    assert result.counters["missing_frames"] == 22  # 20 at the ends + refs 15 and 35 (source 25)
    assert result.counters["kept"] == 27


def test_low_valid_depth_reference():
    valid = np.ones(50)
    valid[12] = 0.3
    valid[40] = 0.3  # not a candidate reference with sources in range: already missing, counted once
    result = windows_for_table(make_table(range(50), valid_depth=valid), WindowConfig(min_valid_depth=0.5))
    assert result.counters["low_valid_depth"] == 1 and result.counters["missing_frames"] == 20
    assert 12 not in result.refs.tolist() and 22 in result.refs.tolist()  # only the reference's depth counts


def test_motion_filters_hand_computed():
    ids = np.arange(50)
    xs = np.where(ids <= 30, 0.01 * ids, 0.3 + 0.05 * (ids - 30))
    table = make_table(ids, xs=xs)
    # forward distance of ref r: 0.1 for r <= 20, 0.14 (r=21), 0.18 (r=22), then > 0.2
    result = windows_for_table(table, WindowConfig(max_motion=0.2))
    assert result.counters["too_much_motion"] == 17 and result.counters["kept"] == 13
    assert result.refs.tolist() == list(range(10, 23))
    result = windows_for_table(table, WindowConfig(min_motion=0.15))
    # backward distance of ref r: 0.1 up to r = 30, 0.14 (r=31), 0.18 (r=32), ...: only refs 32..39 pass
    assert result.counters["too_little_motion"] == 22 and result.refs.tolist() == list(range(32, 40))
    static = make_table(ids, xs=np.zeros(50))
    assert windows_for_table(static, WindowConfig(min_motion=0.01)).counters["too_little_motion"] == 30


def test_vectorised_pose_distance_matches_reference_implementation():
    rng = np.random.default_rng(3)
    poses = []
    for _ in range(12):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = q, rng.normal(size=3)
        poses.append(pose)
    poses = np.stack(poses)
    ref = np.array([0, 3, 7])
    src = np.array([[1, 2], [4, 11], [6, 0]])
    got = pose_distances(poses, ref, src)
    want = [[pose_distance(poses[s], poses[r]) for s in row] for r, row in zip(ref, src)]
    np.testing.assert_allclose(got, want, rtol=1e-12)


# --- splits applied to windows ---------------------------------------------------------------------------

def test_explicit_frame_list():
    split = Split(name="cnmnet", scans=("scanA",), frames={"scanA": (10, 20, 45, 100)})
    result = windows_for_table(make_table(range(50)), WindowConfig(), split)
    assert window_list(result) == [(10, [20, 0]), (20, [30, 10])]
    assert result.counters["candidates"] == 4 and result.counters["missing_frames"] == 2


def test_seven_scenes_protocol_by_list_position():
    ids = np.arange(0, 120, 2)  # 60 frames, ids = 2 * position
    result = windows_for_table(make_table(ids), WindowConfig(), seven_scenes_test_split())
    positions = list(range(12, 50, 3))
    assert window_list(result) == [(2 * i, [2 * (i + 10), 2 * (i - 10)]) for i in positions]
    assert result.counters["candidates"] == 20 and result.counters["missing_frames"] == 7
    full = windows_for_table(make_table(range(1000)), WindowConfig(), seven_scenes_test_split())
    assert len(full.refs) == len([i for i in range(10, 990) if i % 3 == 0]) == 326


def test_generate_windows_orders_scans_and_applies_split():
    tables = [make_table(range(30), scan=s) for s in ("scanC", "scanA", "scanB")]
    windows, summary = generate_windows(tables, WindowConfig(), Split(name="s", scans=("scanA", "scanC", "scanZ")))
    assert [w.scan for w in windows] == ["scanA", "scanC"]
    assert summary.scans == 2 and summary.scans_not_in_split == 1
    assert summary.split_scans_without_shard == ["scanZ"]
    assert summary.counters["kept"] == 20 and summary.counters["candidates"] == 60
    with pytest.raises(InputError, match="twice"):
        generate_windows([make_table(range(5)), make_table(range(5))], WindowConfig())


# --- output files ------------------------------------------------------------------------------------------

def test_fast_lines_equal_json_dumps_of_the_records():
    table = make_table(range(40), scan='scan "quoted" \u00e9', xs=np.linspace(0, 1.234567, 40))
    windows = windows_for_table(table, WindowConfig(views=5, interval=3))
    lines = list(window_lines(windows, "../a b/s.h5", "train"))
    records = list(window_records(windows, "../a b/s.h5", "train"))
    assert len(lines) == len(records) == 28
    assert lines == [json.dumps(r, separators=(",", ":")) for r in records]


def test_write_windows_jsonl_and_settings(tmp_path):
    shard_dir = tmp_path / "shards"
    tables = [FrameTable(**{**make_table(range(25), scan=s).__dict__, "shard": str(shard_dir / f"{s}.h5")})
              for s in ("b", "a")]
    windows, summary = generate_windows(tables, WindowConfig())
    out = tmp_path / "out" / "win.jsonl"
    side = write_windows(out, windows, summary, {"k": 1}, "all")
    assert side == settings_path(out) == tmp_path / "out" / "win.settings.json"
    header, *lines = out.read_text().splitlines()
    assert json.loads(header) == {"format": "cnmprep-windows", "format_version": 1, "split": "all", "selection": None}
    assert len(lines) == 10
    first = json.loads(lines[0])
    assert first == {"scan": "a", "shard": "../shards/a.h5", "ref": 10, "sources": [20, 0], "split": "all",
                     "ref_valid_depth": 1.0, "motion": [0.1, 0.1]}
    assert [json.loads(x)["scan"] for x in lines] == ["a"] * 5 + ["b"] * 5
    meta = json.loads(side.read_text())
    assert meta["windows"] == 10 and meta["complete"] and meta["settings"] == {"k": 1}
    assert meta["counters"]["missing_frames"] == 40 and meta["per_scan"]["a"]["kept"] == 5
    before = out.read_bytes()
    write_windows(out, windows, summary, {"k": 1}, "all")
    assert out.read_bytes() == before  # deterministic
    assert [w.ref for w in read_windows(out)][:5] == [10, 11, 12, 13, 14]
    if shutil.which("jq"):
        refs = subprocess.run(["jq", "-c", "select(.ref != null) | [.scan, .ref, .sources[0]]", str(out)], check=True,
                              capture_output=True, text=True).stdout.split()
        assert refs[0] == '["a",10,20]' and len(refs) == 10


# --- shards and the CLI --------------------------------------------------------------------------------------

H, W = 6, 8


def write_tiny_shard(path: Path, scan: str, ids, invalid=(), holes: dict | None = None) -> Path:
    """A shard of H x W frames: constant depth 2 m, ``holes[fid]`` zero pixels, camera moving 0.01 m/frame."""
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    with ShardWriter(path, scan=scan, dataset="synthetic", width=W, height=H, color_encoding="raw") as writer:
        for fid in ids:
            depth = np.full((H, W), 2.0, dtype=np.float32)
            depth.reshape(-1)[: (holes or {}).get(fid, 0)] = 0
            pose = np.full((4, 4), np.nan) if fid in invalid else translation_pose(0.01 * fid)
            writer.add_frame(frame_id=fid, depth=depth, K=K, cam_to_world=pose,
                             color=np.full((H, W, 3), fid % 255, dtype=np.uint8))
    return path


def test_read_frame_table_from_shard(tmp_path):
    path = write_tiny_shard(tmp_path / "s.h5", "s", range(5), invalid=(3,), holes={1: 12, 2: 48})
    table = read_frame_table(path)
    assert table.scan == "s" and table.frame_ids.tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(table.valid_depth, [1.0, 0.75, 0.0, 1.0, 1.0])
    assert table.pose_valid.tolist() == [True, True, True, False, True]


def test_cli_make_windows_resume_overwrite_and_failures(tmp_path):
    shards = tmp_path / "shards"
    write_tiny_shard(shards / "scanB.h5", "scanB", range(30), invalid=(15,))
    write_tiny_shard(shards / "scanA.h5", "scanA", range(0, 60, 2), holes={20: 40})
    out = tmp_path / "w.jsonl"
    runner = CliRunner()
    args = [str(shards), "-o", str(out), "--workers", "1", "--interval", "2", "--min-valid-depth", "0.5"]
    res = runner.invoke(command, args)
    assert res.exit_code == 0, res.output
    windows = read_windows(out)
    a = [(w.ref, list(w.sources)) for w in windows if w.scan == "scanA"]
    assert a == [(r, [r + 2, r - 2]) for r in range(2, 58, 2) if r != 20]
    b = [w.ref for w in windows if w.scan == "scanB"]
    assert b == [r for r in range(2, 28) if r not in (13, 15, 17)]
    meta = json.loads(settings_path(out).read_text())
    assert meta["counters"]["low_valid_depth"] == 1 and meta["counters"]["invalid_pose"] == 3
    assert meta["counters"]["missing_frames"] == 2 + 4  # the sequence ends of scanA and scanB
    assert meta["counters"]["kept"] == 27 + 23 == len(windows)
    assert "1 low valid depth" in res.output

    mtime = out.stat().st_mtime_ns
    res = runner.invoke(command, args)
    assert res.exit_code == 0 and "skip" in res.output and out.stat().st_mtime_ns == mtime
    res = runner.invoke(command, [*args[:-2], "--min-valid-depth", "0.9"])
    assert res.exit_code == 1 and "--overwrite" in res.output and out.stat().st_mtime_ns == mtime
    res = runner.invoke(command, [*args[:-2], "--min-valid-depth", "0.9", "--overwrite"])
    assert res.exit_code == 0, res.output

    (shards / "broken.h5").write_bytes(b"not an hdf5 file")
    res = runner.invoke(command, [*args, "--overwrite"])
    assert res.exit_code == 1 and "FAILED broken" in res.output
    meta = json.loads(settings_path(out).read_text())
    assert not meta["complete"] and "broken" in meta["failed"] and meta["windows"] == len(windows)


def test_cli_usage_errors(tmp_path):
    write_tiny_shard(tmp_path / "s.h5", "s", range(3))
    runner = CliRunner()
    assert runner.invoke(command, [str(tmp_path), "-o", str(tmp_path / "w.jsonl"), "--views", "4"]).exit_code == 2
    res = runner.invoke(command, [str(tmp_path), "-o", str(tmp_path / "w.jsonl"), "--split", "nosuch"])
    assert res.exit_code == 2 and "7scenes-test" in res.output
    bad = tmp_path / "bad.txt"
    bad.write_text("scan0 10\nscan1\n")
    res = runner.invoke(command, [str(tmp_path), "-o", str(tmp_path / "w.jsonl"), "--split", str(bad)])
    assert res.exit_code == 1 and "bad.txt: line 2" in res.output


# --- real data -------------------------------------------------------------------------------------------

def seven_scenes_shard(seq: Path, out: Path) -> Path:
    """A shard of the raw 7-Scenes frames (depth mm, 0 and 65535 invalid; default intrinsics 585/320/240)."""
    K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    with ShardWriter(out, scan="redkitchen_seq-01", dataset="7scenes", width=640, height=480,
                     source=str(seq)) as writer:
        for pose_file in sorted(seq.glob("frame-*.pose.txt")):
            stem = pose_file.name[: -len(".pose.txt")]
            raw = cv2.imread(str(seq / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED)
            depth = np.where(raw == 65535, 0, raw).astype(np.float32) / 1000.0
            with open(seq / f"{stem}.color.png", "rb") as fh:
                bgr = cv2.imdecode(np.frombuffer(fh.read(), np.uint8), cv2.IMREAD_COLOR)
            writer.add_frame(frame_id=int(stem.split("-")[1]), depth=depth, K=K,
                             cam_to_world=np.loadtxt(pose_file), color_jpeg=cv2.imencode(".jpg", bgr)[1].tobytes())
    return out


@pytest.mark.real_data
def test_real_seven_scenes_windows_are_refs_160_to_189(sevenscenes_seq, tmp_path):
    shard = seven_scenes_shard(sevenscenes_seq, tmp_path / "shards" / "redkitchen_seq-01.h5")
    out = tmp_path / "windows.jsonl"
    res = CliRunner().invoke(command, [str(shard.parent), "-o", str(out), "--workers", "1", "--interval", "10",
                                       "--views", "3"])
    assert res.exit_code == 0, res.output
    windows = read_windows(out)
    assert [(w.ref, list(w.sources)) for w in windows] == [(r, [r + 10, r - 10]) for r in range(160, 190)]
    assert {w.shard for w in windows} == {(out.parent / "shards/redkitchen_seq-01.h5").resolve()}
    meta = json.loads(settings_path(out).read_text())
    assert meta["counters"] == {"candidates": 50, "missing_frames": 20, "invalid_pose": 0, "low_valid_depth": 0,
                                "too_little_motion": 0, "too_much_motion": 0, "kept": 30}
    table = read_frame_table(shard)
    assert 0.8 < table.valid_depth.min() and table.valid_depth.max() < 1.0  # about 10 % holes
    protocol = windows_for_table(table, WindowConfig(), seven_scenes_test_split())
    assert protocol.refs.tolist() == list(range(162, 190, 3))  # positions 12..39 step 3


def test_cli_seven_scenes_protocol_and_scan_list(tmp_path):
    shards = tmp_path / "shards"
    write_tiny_shard(shards / "chess_seq-03.h5", "chess_seq-03", range(40))
    write_tiny_shard(shards / "chess_seq-01.h5", "chess_seq-01", range(40))  # a training sequence
    out = tmp_path / "test.jsonl"
    res = CliRunner().invoke(command, [str(shards), "-o", str(out), "--workers", "1", "--split", "7scenes-test"])
    assert res.exit_code == 0, res.output
    assert [(w.scan, w.ref, list(w.sources), w.split) for w in read_windows(out)] == [
        ("chess_seq-03", i, [i + 10, i - 10], "7scenes-test") for i in range(12, 30, 3)]
    assert "1 not in the split, 17 in the split without a shard" in res.output
    scans = tmp_path / "train_scans.txt"
    scans.write_text("chess_seq-01\n")
    res = CliRunner().invoke(command, [str(shards), "-o", str(tmp_path / "train.jsonl"), "--workers", "1",
                                       "--split", str(scans), "--stride", "5"])
    assert res.exit_code == 0, res.output
    assert [(w.scan, w.ref, w.split) for w in read_windows(tmp_path / "train.jsonl")] == [
        ("chess_seq-01", r, "train_scans") for r in (10, 15, 20, 25)]
    res = CliRunner().invoke(command, [str(shards), "-o", str(tmp_path / "one.jsonl"), "--workers", "1",
                                       "--scans", "chess_seq-03", "--stride", "10"])
    assert res.exit_code == 0, res.output
    assert [(w.scan, w.ref, w.split) for w in read_windows(tmp_path / "one.jsonl")] == [
        ("chess_seq-03", r, "scans") for r in (10, 20)]


def test_cli_make_windows_recomputes_when_the_shards_changed(tmp_path):
    """A re-run skips only an output made from the same shard files: a shard added, or one written again (here
    with frame 10's pose lost), makes it recompute, so the windows never name a frame that is no longer usable."""
    shards = tmp_path / "shards"
    write_tiny_shard(shards / "scanA.h5", "scanA", range(30))
    out = tmp_path / "w.jsonl"
    args = [str(shards), "-o", str(out), "--workers", "1", "--interval", "2"]
    runner = CliRunner()
    assert runner.invoke(command, args).exit_code == 0
    assert "skip" in runner.invoke(command, args).output
    write_tiny_shard(shards / "scanB.h5", "scanB", range(30))
    res = runner.invoke(command, args)
    assert res.exit_code == 0 and "skip" not in res.output, res.output
    assert sorted({w.scan for w in read_windows(out)}) == ["scanA", "scanB"]
    (shards / "scanA.h5").unlink()
    write_tiny_shard(shards / "scanA.h5", "scanA", range(30), invalid=(10,))
    res = runner.invoke(command, args)
    assert res.exit_code == 0 and "skip" not in res.output, res.output
    assert all(10 not in (w.ref, *w.sources) for w in read_windows(out) if w.scan == "scanA")
    assert "skip" in runner.invoke(command, args).output
