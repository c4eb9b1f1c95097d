"""make-windows --select pose: DeepVideoMVS keyframes and sources ordered by pose distance, on known trajectories."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.main import cli
from cnmprep.errors import InputError
from cnmprep.formats.splits import all_scans, load_split
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import pose_distance
from cnmprep.windows import FrameTable, WindowConfig, read_windows, select_keyframes, windows_for_table


def translation_pose(x: float, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[0, 3] = x
    return pose


def table_of(xs, yaws=None, invalid=(), scan="scanA") -> FrameTable:
    yaws = np.zeros(len(xs)) if yaws is None else yaws
    poses = np.stack([translation_pose(x, a) for x, a in zip(xs, yaws)])
    valid = np.ones(len(xs), dtype=bool)
    for i in invalid:
        poses[i] = np.nan
        valid[i] = False
    return FrameTable(scan=scan, shard=f"/s/{scan}.h5", frame_ids=np.arange(len(xs), dtype=np.int64) * 10,
                      cam_to_world=poses, pose_valid=valid, valid_depth=np.ones(len(xs)))


def test_pose_distance_literal_values_and_batches():
    assert pose_distance(translation_pose(0.0), translation_pose(0.3)) == pytest.approx(0.3, abs=1e-15)
    # rotation only: r = sqrt(2 (1 - (1 + 2 cos a) / 3)) = sqrt(4 (1 - cos a) / 3); 60 degrees -> sqrt(2/3)
    assert pose_distance(np.eye(4), translation_pose(0.0, np.pi / 3)) == pytest.approx(np.sqrt(2 / 3), abs=1e-12)
    batch = np.stack([translation_pose(x) for x in (0.1, 0.2, 0.4)])
    np.testing.assert_allclose(pose_distance(np.eye(4), batch), [0.1, 0.2, 0.4], atol=1e-15)
    lost = np.full((4, 4), np.nan)
    assert np.isnan(pose_distance(lost, np.eye(4)))
    with pytest.raises(InputError, match=r"expected \(\.\.\., 4, 4\)"):
        pose_distance(np.eye(3), np.eye(4))


def test_keyframes_on_a_known_trajectory():
    # steps of 0.04 m: distance to the last keyframe reaches 0.12 >= 0.1 every third frame
    xs = 0.04 * np.arange(20)
    keys = select_keyframes(table_of(xs).cam_to_world, np.ones(20, bool), 0.1)
    assert keys.tolist() == [0, 3, 6, 9, 12, 15, 18]
    # exactly at the threshold counts (>=): steps of 0.05 -> every second frame (0.1 may land a rounding below)
    xs = np.array([0.0, 0.05, 0.1, 0.15, 0.2, 0.25])
    keys = select_keyframes(table_of(xs).cam_to_world, np.ones(6, bool), 0.0999999)
    assert keys.tolist() == [0, 2, 4]
    # an invalid pose is never a keyframe, and a stationary stretch gives none
    xs = np.array([0.0, 0.0, 0.0, 0.0, 0.2, 0.2, 0.45])
    t = table_of(xs, invalid=(4,))
    assert select_keyframes(t.cam_to_world, t.pose_valid, 0.1).tolist() == [0, 5, 6]
    # long look-ahead (more than 64 frames without a keyframe)
    xs = np.concatenate([np.zeros(200), [1.0]])
    assert select_keyframes(table_of(xs).cam_to_world, np.ones(201, bool), 0.1).tolist() == [0, 200]
    # rotations count too: 10 degrees per frame, r = sqrt(4 (1 - cos(k 10 deg)) / 3)
    yaws = np.deg2rad(10.0) * np.arange(6)
    keys = select_keyframes(table_of(np.zeros(6), yaws).cam_to_world, np.ones(6, bool), 0.15)
    assert keys.tolist() == [0, 2, 4]  # r(10 deg) = 0.1007 < 0.15 <= r(20 deg) = 0.2005


def test_pose_windows_sources_ordered_by_distance():
    # irregular spacing so that the nearer neighbouring keyframe alternates sides
    xs = np.array([0.0, 0.1, 0.35, 0.5, 0.9, 1.05, 1.4])
    t = table_of(xs)
    config = WindowConfig(select="pose", keyframe_distance=0.1, views=3)
    w = windows_for_table(t, config, all_scans())
    # every frame is a keyframe; references 1..5 (ids 10..50) have a keyframe on both sides
    assert w.refs.tolist() == [10, 20, 30, 40, 50]
    assert w.sources.tolist() == [[0, 20], [30, 10], [20, 40], [50, 30], [40, 60]]
    np.testing.assert_allclose(w.motion, [[0.1, 0.25], [0.15, 0.25], [0.15, 0.4], [0.15, 0.4], [0.15, 0.35]],
                               atol=1e-12)
    assert w.counters["candidates"] == 7 and w.counters["missing_frames"] == 2 and w.counters["kept"] == 5
    last = windows_for_table(t, WindowConfig(select="pose", keyframe_distance=0.1, views=4, reference="last"))
    assert last.refs.tolist() == [30, 40, 50, 60]
    assert last.sources.tolist()[0] == [20, 10, 0]  # 0.15, 0.4, 0.5 from x = 0.5
    filtered = windows_for_table(t, WindowConfig(select="pose", keyframe_distance=0.1, max_motion=0.3))
    assert filtered.refs.tolist() == [10, 20] and filtered.counters["too_much_motion"] == 3
    with pytest.raises(InputError, match="--select pose chooses its own references"):
        windows_for_table(t, config, load_split("7scenes-test"))
    with pytest.raises(InputError, match="select: expected one of"):
        WindowConfig(select="random")
    with pytest.raises(InputError, match="keyframe_distance"):
        WindowConfig(select="pose", keyframe_distance=0.0)


def test_cli_records_the_rule_in_the_header(tmp_path):
    shards = tmp_path / "shards"
    xs = 0.0625 * np.arange(12)  # exact binary fractions: keyframes 0, 2, ..., 10 at distance 0.125, exact ties
    with ShardWriter(shards / "scanA.h5", scan="scanA", dataset="synthetic", width=8, height=6,
                     color_encoding="raw") as writer:
        for i, x in enumerate(xs):
            writer.add_frame(frame_id=i, depth=np.ones((6, 8)), K=np.eye(3), cam_to_world=translation_pose(x),
                             color=np.zeros((6, 8, 3), np.uint8))
    out = tmp_path / "pose.jsonl"
    result = CliRunner().invoke(cli, ["make-windows", str(shards), "-o", str(out), "--select", "pose",
                                      "--keyframe-distance", "0.1", "--workers", "1"])
    assert result.exit_code == 0, result.output
    header = json.loads(out.read_text().splitlines()[0])
    assert header["selection"]["select"] == "pose" and header["selection"]["keyframe_distance"] == 0.1
    assert "ref" not in header
    windows = read_windows(out)
    assert [w.ref for w in windows] == [2, 4, 6, 8]
    assert [list(w.sources) for w in windows] == [[4, 0], [6, 2], [8, 4], [10, 6]]  # ties keep after-then-before
    side = json.loads(out.with_name("pose.settings.json").read_text())
    assert side["settings"]["window"]["select"] == "pose"
    interval = tmp_path / "interval.jsonl"
    assert CliRunner().invoke(cli, ["make-windows", str(shards), "-o", str(interval), "--workers", "1"]).exit_code == 0
    assert json.loads(interval.read_text().splitlines()[0])["selection"] == {
        "select": "interval", "interval": 10, "reference": "middle", "views": 3, "source_offsets": [10, -10]}
