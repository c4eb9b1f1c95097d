"""The pipeline: in-process and dask runs give the same records and the same shard data; progress reporting."""

from __future__ import annotations

import os
import re
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import pipelines.cluster
import pipelines.runner
from cnmprep.errors import InputError
from cnmprep.formats.manifest import load_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.formats.verify import verify_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.progress import report_frames
from cnmprep.windows import WindowConfig, iter_window_records
from pipelines.cluster import run_on_dask
from pipelines.driver import run_shard_jobs
from pipelines.runner import run_scan_tasks
from pipelines.windows import make_windows

TESTS_DIR = Path(__file__).resolve().parent
H, W = 12, 16


@dataclass(frozen=True)
class SynthShardTask:
    """One synthetic scan: ``frames`` frames written to ``<out_dir>/<scan>.h5``.

    ``fail``: raise after the first frame. ``kill_marker``: the first attempt (marker file absent) creates
    the marker and kills its own process mid-scan; ``kill_always``: every attempt does. ``frame_delay``: seconds
    of sleep per frame.
    """

    scan: str
    out_dir: str
    frames: int = 6
    source: str = "synthetic"
    fail: bool = False
    kill_marker: str | None = None
    kill_always: bool = False
    frame_delay: float = 0.0


def synthetic_frame(scan: str, i: int) -> dict:
    """Deterministic frame ``i`` of ``scan``: random colour and depth (some holes), camera along x."""
    rng = np.random.default_rng([zlib.crc32(scan.encode()), i])
    depth = rng.uniform(0.5, 4.0, size=(H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0
    pose = np.eye(4)
    pose[0, 3] = 0.02 * i
    return {"depth": depth, "color": rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8), "pose": pose}


def write_synthetic_shard(task: SynthShardTask) -> dict:
    """Job function: write the task's shard atomically and return its record."""
    start = time.perf_counter()
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    with ShardWriter(Path(task.out_dir) / f"{task.scan}.h5", scan=task.scan, dataset="synthetic", width=W,
                     height=H, source=task.source, color_encoding="raw") as writer:
        for i in range(task.frames):
            frame = synthetic_frame(task.scan, i)
            writer.add_frame(frame_id=i, depth=frame["depth"], K=K, cam_to_world=frame["pose"],
                             color=frame["color"])
            report_frames(1)
            if task.frame_delay:
                time.sleep(task.frame_delay)
            if task.fail:
                raise RuntimeError(f"{task.scan}: synthetic failure at frame {i}")
            if task.kill_always and i == task.frames // 2:
                os._exit(17)
            if task.kill_marker is not None and i == task.frames // 2 and not os.path.exists(task.kill_marker):
                Path(task.kill_marker).write_text(str(os.getpid()))
                os._exit(17)  # the worker process dies mid-scan, its temporary shard left behind
    return {"scan": task.scan, "status": "ok", "frames": task.frames, "invalid_poses": 0,
            "seconds": time.perf_counter() - start}


@pytest.fixture
def worker_import_path(monkeypatch):
    """Let dask worker processes import this test module (they unpickle its job function by name)."""
    existing = os.environ.get("PYTHONPATH")
    monkeypatch.setenv("PYTHONPATH", str(TESTS_DIR) + (os.pathsep + existing if existing else ""))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


class RecordingBar:
    """Stands in for the tqdm bars: records every update."""

    instances: list[RecordingBar] = []

    def __init__(self, total, desc, unit, position=0, quiet=False):
        self.total, self.desc, self.unit, self.updates, self.quiet = total, desc, unit, [], quiet
        RecordingBar.instances.append(self)

    def update(self, n: int) -> None:
        self.updates.append(n)

    def close(self) -> None:
        pass


@pytest.fixture
def recording_bars(monkeypatch):
    RecordingBar.instances = []
    monkeypatch.setattr(pipelines.runner, "progress_bar", RecordingBar)
    monkeypatch.setattr(pipelines.cluster, "progress_bar", RecordingBar)
    return RecordingBar.instances


def shard_arrays(path: Path) -> dict[str, np.ndarray]:
    shard = open_shard(path)
    frames = [shard.read(i) for i in range(len(shard))]
    out = {"frame_id": shard.frame_ids, "K": shard.K, "cam_to_world": shard.cam_to_world,
           "depth": np.stack([f["depth"] for f in frames]), "color": np.stack([f["color"] for f in frames])}
    shard.close()
    return out


def test_in_process_failed_scan_and_frame_progress(tmp_path, recording_bars):
    tasks = [SynthShardTask("a", str(tmp_path), frames=3), SynthShardTask("bad", str(tmp_path), fail=True),
             SynthShardTask("c", str(tmp_path), frames=4)]
    seen = []
    records = run_scan_tasks(write_synthetic_shard, tasks, workers=1, on_result=lambda r: seen.append(r["scan"]))
    assert [r["scan"] for r in records] == seen == ["a", "bad", "c"]
    assert [r["status"] for r in records] == ["ok", "failed", "ok"]
    assert records[1]["error"] == "bad: synthetic failure at frame 0"
    assert not (tmp_path / "bad.h5").exists() and not list(tmp_path.glob(".*.tmp"))
    scans_bar, frames_bar = recording_bars
    assert scans_bar.total == 3 and sum(scans_bar.updates) == 3
    assert sum(frames_bar.updates) == 3 + 1 + 4  # live reports, including the failed scan's one frame


def test_frame_totals_across_scans_through_a_local_cluster(tmp_path, worker_import_path, recording_bars, capsys):
    """Frames reported in dask workers reach the driver's frame bar, whose total (for the ETA) covers all
    scans; --quiet's path draws no bars and prints nothing but errors."""
    tasks = [SynthShardTask(f"s{i}", str(tmp_path / "a"), frames=4 + i, frame_delay=0.05) for i in range(3)]
    lines = []
    summary = run_shard_jobs(write_synthetic_shard, tasks, tmp_path / "a", workers=2, echo=lines.append,
                             frame_count=lambda task: task.frames)
    assert summary.ok and summary.frames == 4 + 5 + 6
    scans_bar, frames_bar = recording_bars[-2:]
    assert scans_bar.total == 3 and frames_bar.total == 15 and not frames_bar.quiet
    assert sum(frames_bar.updates) == 15
    assert frames_bar.updates.count(1) >= 3, "frames reported by the workers did not reach the driver"
    assert sorted(line.split(":")[0] for line in lines if not line.startswith("dask")) == ["ok s0", "ok s1", "ok s2"]

    quiet_tasks = [SynthShardTask("q0", str(tmp_path / "b"), frames=3),
                   SynthShardTask("bad", str(tmp_path / "b"), fail=True)]
    lines = []
    summary = run_shard_jobs(write_synthetic_shard, quiet_tasks, tmp_path / "b", workers=2, echo=lines.append,
                             quiet=True, frame_count=lambda task: None)
    assert summary.count("ok") == 1 and summary.count("failed") == 1
    assert lines == ["error bad: bad: synthetic failure at frame 0"]
    assert all(bar.quiet for bar in recording_bars[-2:]) and recording_bars[-1].total is None
    assert "dask:" not in capsys.readouterr().out


def test_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(InputError, match="scheduler tcp://127.0.0.1:9: cannot connect"):
        run_on_dask(write_synthetic_shard, [SynthShardTask("a", "/nonexistent")],
                    scheduler="tcp://127.0.0.1:9", connect_timeout=1.0, echo=None)


def test_report_frames_outside_a_run_is_a_no_op():
    report_frames(5)  # neither a callback nor a dask worker: nothing happens, nothing raises


def test_two_workers_give_the_same_shards_and_windows_as_one(tmp_path, worker_import_path, recording_bars,
                                                             capsys):
    scans = [f"scan{i}" for i in range(4)]
    outs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        tasks = [SynthShardTask(s, str(out), frames=5 + i, frame_delay=0.05 * (workers == 2))
                 for i, s in enumerate(scans)]
        summary = run_shard_jobs(write_synthetic_shard, tasks, out, workers=workers)
        assert summary.ok and summary.count("ok") == 4 and summary.frames == 5 + 6 + 7 + 8
        assert sorted(load_manifest(out)["shards"]) == scans
        outs[workers] = out
    for scan in scans:
        assert not verify_shard(outs[2] / f"{scan}.h5")
        one, two = shard_arrays(outs[1] / f"{scan}.h5"), shard_arrays(outs[2] / f"{scan}.h5")
        for name in one:
            np.testing.assert_array_equal(one[name], two[name], err_msg=f"{scan}/{name}")
    dask_frames_bar = recording_bars[-1]
    assert dask_frames_bar.unit == "frame" and sum(dask_frames_bar.updates) == 26
    assert dask_frames_bar.updates.count(1) >= 4, "frames reported by the workers did not reach the driver"
    printed = capsys.readouterr().out
    assert "dask: a LocalCluster of 2 workers on tcp://127.0.0.1:" in printed
    assert re.search(r"dashboard http://127\.0\.0\.1:\d+/status", printed), printed  # bokeh is a dependency

    config = WindowConfig(interval=2)
    windows = {}
    for workers in (1, 2):
        summary = make_windows(outs[2], tmp_path / f"windows{workers}.jsonl", config, workers=workers)
        assert summary.counters["kept"] == sum(n - 4 for n in (5, 6, 7, 8))
        windows[workers] = [record for _, record in iter_window_records(tmp_path / f"windows{workers}.jsonl")]
    assert windows[1] == windows[2]
    assert windows[1][0] == {"scan": "scan0", "shard": "w2/scan0.h5", "ref": 2, "sources": [4, 0], "split": "all",
                             "ref_valid_depth": windows[1][0]["ref_valid_depth"], "motion": [0.04, 0.04]}


def test_local_cluster_serves_the_dashboard():
    import urllib.request

    from distributed import Client

    from pipelines.cluster import make_local_cluster

    with make_local_cluster(1) as cluster, Client(cluster) as client:
        link = client.dashboard_link
        assert link.startswith("http://127.0.0.1:") and link.endswith("/status")
        with urllib.request.urlopen(link, timeout=30) as response:
            assert response.status == 200 and b"<html" in response.read(2000).lower()
