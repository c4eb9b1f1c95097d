"""Pipeline scaling, scheduler overhead and worker memory, on synthetic 640 x 480 scans.

- frames/s of ``convert`` and of ``build-cnm`` (shard inputs) through :func:`pipelines.driver.run_shard_jobs`
  in-process (1 worker) and on a started 2-worker LocalCluster (its start-up time reported apart);
- the scheduler's overhead per task: empty tasks through dask vs in-process;
- peak RSS of one worker process converting a short and a long scan (streamed: should not grow).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from cnmprep.cnm import CnmTask, build_cnm_shard
from cnmprep.convert import ScanTask, convert_scan
from cnmprep.synth import SynthConfig, generate_sequence, write_layout
from pipelines.cluster import make_local_cluster, run_on_dask, single_threaded_libraries
from pipelines.driver import run_shard_jobs
from pipelines.runner import run_scan_tasks

CONVERT_SCANS, CONVERT_FRAMES = 6, 40
CNM_SCANS, CNM_FRAMES = 4, 6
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


def _timed(fn, tasks, out: Path, workers: int, scheduler: str | None = None) -> tuple[float, int]:
    """(seconds, frames) of one run of ``tasks`` writing into ``out`` through the driver."""
    tasks = [dataclasses.replace(t, out_dir=str(out)) for t in tasks]
    start = time.perf_counter()
    summary = run_shard_jobs(fn, tasks, out, workers=workers, scheduler=scheduler, overwrite=True)
    seconds = time.perf_counter() - start
    if not summary.ok:
        raise RuntimeError("; ".join(summary.lines()))
    return seconds, summary.frames


def convert_with_peak_rss(task: ScanTask) -> dict:
    """``convert_scan`` while a thread samples this process's resident memory every 5 ms.

    Adds ``start_rss_mb`` and ``peak_rss_mb`` to the record (current RSS, not ``ru_maxrss``, which a
    spawned worker inherits from its parent).
    """
    import threading

    import psutil

    proc = psutil.Process()
    start_rss = proc.memory_info().rss
    peak = [start_rss]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            stop.wait(0.005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        record = convert_scan(task)
    finally:
        stop.set()
        sampler.join()
    return record | {"start_rss_mb": start_rss / 1e6, "peak_rss_mb": peak[0] / 1e6}


def cpu_burn(iterations: int) -> float:
    """A pure-Python CPU-bound loop; returns its CPU seconds."""
    start = time.process_time()
    total = 0
    for i in range(iterations):
        total += i * i
    return time.process_time() - start


def cpu_ceiling(iterations: int = 10_000_000) -> float:
    """How much faster two processes run two equal CPU-bound loops than one process runs both, right now:
    the most any 2-worker run can gain on this machine at this moment (2.0 on two idle cores)."""
    import multiprocessing

    start = time.perf_counter()
    cpu_burn(iterations)
    cpu_burn(iterations)
    serial = time.perf_counter() - start
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(cpu_burn, [1000, 1000])  # start both processes before timing
        start = time.perf_counter()
        pool.map(cpu_burn, [iterations, iterations], chunksize=1)
        parallel = time.perf_counter() - start
    return serial / parallel


def _warm(client) -> None:
    """Import the job modules in every worker, as a long run would have done after its first task."""
    client.run(lambda: __import__("cnmprep.cnm") and __import__("cnmprep.convert") and None)


def run(quick: bool = False) -> str:
    """The markdown tables. The in-process run is held to one thread (numpy, OpenCV, torch), like each
    dask worker process (the nanny sets OMP_NUM_THREADS=1), so the ratio compares one core with two."""
    from benchmarks import one_core

    with one_core():
        return _run(quick)


def _run(quick: bool) -> str:
    from distributed import Client

    repeats = 1 if quick else 2
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        seq = generate_sequence(SynthConfig(seed=7, num_frames=LONG_FRAMES, width=640, height=480))
        convert_tasks = [ScanTask(source=str(p), dataset="7scenes", scan=n, out_dir="")
                         for n, p in _write_scans(seq, tmp / "raw", CONVERT_SCANS, CONVERT_FRAMES, "office")]
        cnm_inputs = [ScanTask(source=str(p), dataset="7scenes", scan=n, out_dir=str(tmp / "cnm-in"))
                      for n, p in _write_scans(seq, tmp / "raw-cnm", CNM_SCANS, CNM_FRAMES, "chess")]
        run_shard_jobs(convert_scan, cnm_inputs, tmp / "cnm-in", workers=1)
        cnm_tasks = [CnmTask(source=str(tmp / "cnm-in" / f"{t.scan}.h5"), scan=t.scan, out_dir="",
                             dataset="7scenes") for t in cnm_inputs]

        # "1 worker" means one core: the in-process run gets the same single-threaded libraries as a worker
        torch_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        single_threaded_libraries()
        ceiling_before = cpu_ceiling()
        start = time.perf_counter()
        cluster = make_local_cluster(2, dashboard=False)
        client = Client(cluster)
        _warm(client)
        cold_start = time.perf_counter() - start
        empty = [EmptyTask(f"t{i}") for i in range(EMPTY_TASKS)]
        try:
            rows = []
            for label, fn, tasks, reps in (("convert", convert_scan, convert_tasks, repeats),
                                           ("build-cnm", build_cnm_shard, cnm_tasks, 1)):  # ~10 s per frame
                one = min(_timed(fn, tasks, tmp / f"{label}-1", 1) for _ in range(reps))
                two = min(_timed(fn, tasks, tmp / f"{label}-2", 2, cluster.scheduler_address) for _ in range(reps))
                rows.append((label, len(tasks), one, two))

            start = time.perf_counter()
            run_scan_tasks(empty_job, empty, workers=1)
            in_process = (time.perf_counter() - start) / EMPTY_TASKS
            run_on_dask(empty_job, empty[:10], scheduler=cluster.scheduler_address, echo=None)
            per_task = []
            for _ in range(repeats):
                start = time.perf_counter()
                run_on_dask(empty_job, empty, scheduler=cluster.scheduler_address, echo=None)
                per_task.append((time.perf_counter() - start) / EMPTY_TASKS)
        finally:
            client.close()
            cluster.close()

        ceiling_after = cpu_ceiling()
        torch.set_num_threads(torch_threads)
        memory = {}
        with make_local_cluster(1, dashboard=False) as mem_cluster, Client(mem_cluster) as mem_client:
            _warm(mem_client)
            for frames in (SHORT_FRAMES, LONG_FRAMES):
                (name, path), = _write_scans(seq, tmp / f"raw-mem{frames}", 1, frames, "pumpkin")
                task = ScanTask(source=str(path), dataset="7scenes", scan=f"mem{frames}", out_dir=str(tmp / "mem"))
                record, = run_on_dask(convert_with_peak_rss, [task],
                                      scheduler=mem_cluster.scheduler_address, echo=None)
                if record["status"] != "ok":
                    raise RuntimeError(record.get("error"))
                memory[frames] = (record["start_rss_mb"], record["peak_rss_mb"])

    lines = [f"### Pipeline on synthetic 640x480 scans (2 CPU cores shared with other jobs; best of {repeats})", "",
             "| job | scans x frames | 1 worker (in-process) s | frames/s | 2 dask workers s | frames/s | ratio |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, n, (s1, f1), (s2, f2) in rows:
        lines.append(f"| {label} | {n} x {f1 // n} | {s1:.1f} | {f1 / s1:.2f} | {s2:.1f} | {f2 / s2:.2f} | "
                     f"{(f2 / s2) / (f1 / s1):.2f}x |")
    lines.append(f"| CPU ceiling: pure-Python loop, 2 processes vs 1 (before / after the runs) | | | | | | "
                 f"{ceiling_before:.2f}x / {ceiling_after:.2f}x |")
    lines += ["", f"Two-worker runs on a started LocalCluster whose workers had imported the job modules; "
                  f"starting it and importing them took {cold_start:.1f} s (paid once per run). The CPU ceiling "
                  f"row is the best any 2-worker ratio can be on this machine at that moment (2.0 on two idle "
                  f"cores).",
              "", "| scheduler overhead per task (empty tasks) | ms |", "| --- | ---: |",
              f"| in-process runner | {in_process * 1e3:.3f} |",
              f"| dask LocalCluster, 2 workers ({EMPTY_TASKS} tasks per run, client connection included) | "
              f"{min(per_task) * 1e3:.2f} |",
              f"| ratio | {min(per_task) / in_process:.0f}x |",
              "", "| convert in one worker process | frames | RSS at start MB | peak RSS MB | growth MB |",
              "| --- | ---: | ---: | ---: | ---: |"]
    for frames, (start_mb, peak_mb) in memory.items():
        lines.append(f"| {'short' if frames == SHORT_FRAMES else 'long'} scan | {frames} | {start_mb:.0f} | "
                     f"{peak_mb:.0f} | {peak_mb - start_mb:.0f} |")
    short_peak, long_peak = memory[SHORT_FRAMES][1], memory[LONG_FRAMES][1]
    lines.append(f"| long / short peak | {LONG_FRAMES // SHORT_FRAMES}x frames | | {long_peak / short_peak:.2f}x | |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
