"""Faults on a real LocalCluster of 2 worker processes on loopback: a failing scan, a worker killed
mid-scan, a driver killed and restarted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import dask
import test_pipeline
from test_pipeline import TESTS_DIR, SynthShardTask, write_synthetic_shard

from cnmprep.formats.manifest import load_manifest
from cnmprep.formats.verify import verify_shard
from pipelines.cluster import run_on_dask
from pipelines.driver import run_shard_jobs

worker_import_path = test_pipeline.worker_import_path  # the fixture, shared with test_pipeline.py


def test_failing_scan_is_reported_and_the_rest_complete(tmp_path, worker_import_path):
    tasks = [SynthShardTask(f"scan{i}", str(tmp_path), frames=4, fail=(i == 1)) for i in range(4)]
    lines = []
    summary = run_shard_jobs(write_synthetic_shard, tasks, tmp_path, workers=2, echo=lines.append)
    assert [r["status"] for r in summary.records] == ["ok", "failed", "ok", "ok"]
    assert "FAILED scan1: scan1: synthetic failure at frame 0" in summary.lines()
    manifest = load_manifest(tmp_path)
    assert sorted(manifest["shards"]) == ["scan0", "scan2", "scan3"]
    assert manifest["failures"] == {"scan1": "scan1: synthetic failure at frame 0"}
    assert not (tmp_path / "scan1.h5").exists()
    for scan in ("scan0", "scan2", "scan3"):
        assert not verify_shard(tmp_path / f"{scan}.h5")


def test_worker_killed_mid_scan_is_retried(tmp_path, worker_import_path):
    marker = tmp_path / "killed-once"
    out = tmp_path / "shards"
    tasks = [SynthShardTask("victim", str(out), frames=6, kill_marker=str(marker)),
             SynthShardTask("other", str(out), frames=3)]
    summary = run_shard_jobs(write_synthetic_shard, tasks, out, workers=2)
    assert marker.exists(), "the first attempt did not kill its worker"
    assert [r["status"] for r in summary.records] == ["ok", "ok"]
    assert not verify_shard(out / "victim.h5")
    assert load_manifest(out)["shards"]["victim"]["frames"] == 6


def test_scan_that_keeps_killing_its_worker_is_failed_and_the_rest_complete(tmp_path, worker_import_path):
    tasks = [SynthShardTask("a", str(tmp_path), frames=3), SynthShardTask("deadly", str(tmp_path), kill_always=True),
             SynthShardTask("b", str(tmp_path), frames=3)]
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):  # give up after the first lost worker
        records = run_on_dask(write_synthetic_shard, tasks, workers=2, retries=0, echo=None)
    assert [r["scan"] for r in records] == ["a", "deadly", "b"]
    assert [r["status"] for r in records] == ["ok", "failed", "ok"]
    assert records[1]["error"].startswith("KilledWorker")
    assert not (tmp_path / "deadly.h5").exists() and not verify_shard(tmp_path / "b.h5")


DRIVER = """
import sys
sys.path.insert(0, {tests!r})
from test_pipeline import SynthShardTask, write_synthetic_shard
from pipelines.cluster import run_on_dask
from pipelines.driver import run_shard_jobs
tasks = [SynthShardTask(f"scan{{i}}", {out!r}, frames=4, frame_delay={delay}) for i in range(6)]
run_shard_jobs(write_synthetic_shard, tasks, {out!r}, workers=2)
"""


def test_killed_driver_resumes_keeping_complete_shards(tmp_path):
    out = tmp_path / "shards"
    script = DRIVER.format(tests=str(TESTS_DIR), out=str(out), delay=0.4)
    env = {**os.environ, "PYTHONPATH": str(TESTS_DIR), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    done: dict = {}
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            manifest_path = out / "manifest.json"
            if manifest_path.exists():
                done = json.loads(manifest_path.read_text())["shards"]
                if done:
                    break
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the driver and its cluster, all at once
        proc.wait(timeout=30)
    assert done, f"no shard finished before the deadline: {proc.stderr.read().decode()[-2000:]}"
    # the manifest as the kill left it: the second worker may have finished its scan after the read above
    done = json.loads((out / "manifest.json").read_text())["shards"]
    assert len(done) < 6, "the driver finished before it was killed"
    kept = {scan: (out / f"{scan}.h5").stat().st_mtime_ns for scan in done}

    summary = run_shard_jobs(write_synthetic_shard, [SynthShardTask(f"scan{i}", str(out), frames=4)
                                                     for i in range(6)], out, workers=1)
    status = {r["scan"]: r["status"] for r in summary.records}
    assert all(status[scan] == "skipped" for scan in kept)
    assert all(s == "ok" for scan, s in status.items() if scan not in kept)
    assert {scan: (out / f"{scan}.h5").stat().st_mtime_ns for scan in kept} == kept
    manifest = load_manifest(out)
    assert sorted(manifest["shards"]) == [f"scan{i}" for i in range(6)]
    for i in range(6):
        assert not verify_shard(out / f"scan{i}.h5", expected_sha256=manifest["shards"][f"scan{i}"]["sha256"])
