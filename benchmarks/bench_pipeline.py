"""Pipeline scaling, scheduler overhead and worker memory, on synthetic 640 x 480 scans.

- frames/s of ``convert`` and of ``build-cnm`` (shard inputs) through :func:`pipelines.driver.run_shard_jobs`
  with 1 worker (in-process) and 2 dask worker processes, end to end (the LocalCluster start included);
- the scheduler's overhead per task: empty tasks through dask vs in-process;
- peak RSS of one worker process converting a short and a long scan (streamed: should not grow).
"""

from __future__ import annotations

import dataclasses
import resource
import tempfile
import time
from pathlib import Path

from cnmprep.cnm import CnmTask, build_cnm_shard
from cnmprep.convert import ScanTask, convert_scan
from cnmprep.synth import SynthConfig, generate_sequence, write_layout
from pipelines.cluster import make_local_cluster, run_on_dask
from pipelines.driver import run_shard_jobs
from pipelines.runner import _safe_call, run_scan_tasks

CONVERT_SCANS, CONVERT_FRAMES = 6, 40
CNM_SCANS, CNM_FRAMES = 4, 2
SHORT_FRAMES, LONG_FRAMES = 10, 80
EMPTY_TASKS = 400


def empty_job(task) -> dict:
    """A task doing nothing: measures what the runner and the scheduler cost per task."""
    return {"scan": task.scan, "status": "ok", "frames": 0}


@dataclasses.dataclass(frozen=True)
class EmptyTask:
    scan: str


def _write_scans(seq, raw: Path, count: int, frames: int, prefix: str) -> list[tuple[str, Path]]:
    """``count`` copies of the first ``frames`` frames of ``seq`` in the 7-Scenes layout: (scan, path)."""
    part = dataclasses.replace(seq, frames=seq.frames[:frames])
    out = []
    for i in range(count):
        name = f"{prefix}_seq-{i + 1:02d}"
        path = write_layout(part, raw, layout="7scenes", scan_name=name)
        out.append((name, path))
    return out


def _timed(fn, tasks, out: Path, workers: int) -> tuple[float, int]:
    """(seconds, frames) of one end-to-end run of ``tasks`` writing into ``out``."""
    tasks = [dataclasses.replace(t, out_dir=str(out)) for t in tasks]
    start = time.perf_counter()
    summary = run_shard_jobs(fn, tasks, out, workers=workers, overwrite=True)
    seconds = time.perf_counter() - start
    if not summary.ok:
        raise RuntimeError("; ".join(summary.lines()))
    return seconds, summary.frames


def _worker_peak_rss(task) -> tuple[float, float]:
    """(idle, peak) resident MB of a fresh single worker process that runs ``convert_scan(task)``."""
    from distributed import Client

    with make_local_cluster(1, dashboard=False) as cluster, Client(cluster) as client:
        client.run(lambda: __import__("cnmprep.convert"))
        idle = next(iter(client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss).values()))
        records = run_on_dask(_safe_call, convert_scan, [task], scheduler=cluster.scheduler_address, echo=None)
        if records[0]["status"] != "ok":
            raise RuntimeError(records[0].get("error"))
        peak = next(iter(client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss).values()))
    return idle / 1024, peak / 1024


def run(quick: bool = False) -> str:
    """The markdown tables. The in-process run is held to one thread (numpy, OpenCV, torch), like each
    dask worker process (the nanny sets OMP_NUM_THREADS=1), so the ratio compares one core with two."""
    import cv2
    import torch
    from threadpoolctl import threadpool_limits

    cv_threads, torch_threads = cv2.getNumThreads(), torch.get_num_threads()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            return _run(quick)
    finally:
        cv2.setNumThreads(cv_threads)
        torch.set_num_threads(torch_threads)


def _run(quick: bool) -> str:
    repeats = 1 if quick else 2
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        seq = generate_sequence(SynthConfig(seed=7, num_frames=LONG_FRAMES, width=640, height=480))
        convert_tasks = [ScanTask(source=str(p), dataset="7scenes", scan=n, out_dir=str(tmp / "shards"))
                         for n, p in _write_scans(seq, tmp / "raw", CONVERT_SCANS, CONVERT_FRAMES, "office")]
        rows = []
        for label, fn, tasks in (("convert", convert_scan, convert_tasks),):
            rates = {}
            for workers in (1, 2):
                best = min(_timed(fn, tasks, tmp / f"out{workers}", workers) for _ in range(repeats))
                rates[workers] = best
            rows.append((label, len(tasks), rates))

        cnm_inputs = [ScanTask(source=str(p), dataset="7scenes", scan=n, out_dir=str(tmp / "cnm-in"))
                      for n, p in _write_scans(seq, tmp / "raw-cnm", CNM_SCANS, CNM_FRAMES, "chess")]
        run_shard_jobs(convert_scan, cnm_inputs, tmp / "cnm-in", workers=1)
        cnm_tasks = [CnmTask(source=str(tmp / "cnm-in" / f"{t.scan}.h5"), scan=t.scan, out_dir="", dataset="7scenes")
                     for t in cnm_inputs]
        rates = {}
        for workers in (1, 2):
            rates[workers] = _timed(build_cnm_shard, cnm_tasks, tmp / f"cnm{workers}", workers)  # ~10 s per frame
        rows.append(("build-cnm", len(cnm_tasks), rates))

        empty = [EmptyTask(f"t{i}") for i in range(EMPTY_TASKS)]
        start = time.perf_counter()
        run_scan_tasks(empty_job, empty, workers=1)
        in_process = (time.perf_counter() - start) / EMPTY_TASKS
        with make_local_cluster(2, dashboard=False) as cluster:
            overheads = []
            for _ in range(repeats):
                start = time.perf_counter()
                run_on_dask(_safe_call, empty_job, empty[:20], scheduler=cluster.scheduler_address, echo=None)
                small = time.perf_counter() - start
                start = time.perf_counter()
                run_on_dask(_safe_call, empty_job, empty, scheduler=cluster.scheduler_address, echo=None)
                overheads.append((time.perf_counter() - start - small) / (EMPTY_TASKS - 20))
        per_task = min(overheads)

        (_, short_path), = _write_scans(seq, tmp / "raw-short", 1, SHORT_FRAMES, "stairs")
        (_, long_path), = _write_scans(seq, tmp / "raw-long", 1, LONG_FRAMES, "pumpkin")
        short = ScanTask(source=str(short_path), dataset="7scenes", scan="short", out_dir=str(tmp / "mem"))
        long = ScanTask(source=str(long_path), dataset="7scenes", scan="long", out_dir=str(tmp / "mem"))
        idle_s, peak_s = _worker_peak_rss(short)
        idle_l, peak_l = _worker_peak_rss(long)

    lines = [f"### Pipeline on synthetic 640x480 scans (2 CPU cores shared with other jobs; best of {repeats})", "",
             "| job | scans x frames | 1 worker s | 1 worker frames/s | 2 workers s | 2 workers frames/s | ratio |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, n, rates in rows:
        (s1, f1), (s2, f2) = rates[1], rates[2]
        lines.append(f"| {label} | {n} x {f1 // n} | {s1:.1f} | {f1 / s1:.2f} | {s2:.1f} | {f2 / s2:.2f} | "
                     f"{(f2 / s2) / (f1 / s1):.2f}x |")
    lines += ["", "| scheduler overhead per task (empty tasks) | ms |", "| --- | ---: |",
              f"| in-process runner | {in_process * 1e3:.3f} |",
              f"| dask LocalCluster, 2 workers (marginal, {EMPTY_TASKS} tasks) | {per_task * 1e3:.2f} |",
              f"| ratio | {per_task / in_process:.0f}x |",
              "", "| worker peak RSS, convert | frames | idle MB | peak MB |", "| --- | ---: | ---: | ---: |",
              f"| short scan | {SHORT_FRAMES} | {idle_s:.0f} | {peak_s:.0f} |",
              f"| long scan | {LONG_FRAMES} | {idle_l:.0f} | {peak_l:.0f} |",
              f"| long / short peak | {LONG_FRAMES // SHORT_FRAMES}x frames | | {peak_l / peak_s:.2f}x |"]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
