"""Run per-scan tasks on dask: a LocalCluster sized to the machine, or an existing cluster by address.

One task is one scan. Results stream back to the driver with ``as_completed``; the driver's ``on_result``
sees each record as soon as its scan finishes (so the manifest is current when the driver is killed).
A worker that dies mid-scan has its task rescheduled by the scheduler (``retries`` more times on errors
that escape the job); job functions write a temporary name and rename, so a rerun of a scan is safe.
A task that still cannot finish becomes a ``failed`` record and the other scans complete.

The same code drives a SLURM (dask-jobqueue) or Kubernetes cluster: start the scheduler and workers
there and pass its address (``--scheduler tcp://host:8786``); see ``docs/cluster.md``.
"""

from __future__ import annotations

import logging
import os
import uuid
from collections.abc import Callable, Sequence
from importlib.util import find_spec
from typing import Any

from distributed import LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin

from cnmprep.errors import InputError
from cnmprep.progress import FRAMES_TOPIC
from cnmprep.runtime import tune_allocator
from pipelines.progress import progress_bar
from pipelines.tasks import safe_call

__all__ = ["DEFAULT_RETRIES", "default_workers", "make_local_cluster", "run_on_dask", "single_threaded_libraries",
           "SingleThreadedWorkers"]

DEFAULT_RETRIES = 2


def default_workers() -> int:
    """Worker processes of a default LocalCluster: one per usable core."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def single_threaded_libraries() -> None:
    """Limit OpenCV to one thread in this process. dask's nanny already sets OMP_NUM_THREADS=1 (numpy's BLAS,
    torch) for its workers, but OpenCV keeps its own thread pool; one worker process = one core."""
    import cv2

    cv2.setNumThreads(1)


class SingleThreadedWorkers(WorkerPlugin):
    """Runs :func:`single_threaded_libraries` and :func:`cnmprep.runtime.tune_allocator` on every worker,
    including ones restarted by their nanny. The allocator setting also undoes dask's nanny setting
    ``MALLOC_TRIM_THRESHOLD_=65536`` in its workers' environment (which switches off glibc's dynamic mmap
    threshold; measured here: twice build-cnm's CPU time per frame): the variable is read when the process
    starts, so the workers set the thresholds with mallopt."""

    name = "cnmprep-single-threaded"

    def setup(self, worker) -> None:
        single_threaded_libraries()
        tune_allocator()


def make_local_cluster(workers: int | None = None, *, dashboard: bool = True, quiet: bool = True) -> LocalCluster:
    """A LocalCluster of ``workers`` processes (default one per core), one thread each, on loopback.

    The dashboard is served on a free port when bokeh is installed and ``dashboard`` is True.
    """
    if workers is not None and workers < 1:
        raise InputError(f"workers: expected >= 1 or None, got {workers}")
    serve = dashboard and find_spec("bokeh") is not None
    # ":0": a free port, so that several clusters on one machine never fight over 8787
    return LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
                        host="127.0.0.1", dashboard_address=":0", scheduler_kwargs={"dashboard": serve},
                        worker_dashboard_address=None, silence_logs=logging.ERROR if quiet else logging.WARNING)


def _task_name(task: Any, index: int) -> str:
    return str(getattr(task, "scan", None) or getattr(task, "name", None) or f"task-{index}")


def run_on_dask(fn: Callable[[Any], dict], tasks: Sequence[Any], *, workers: int | None = None,
                scheduler: str | None = None,
                desc: str = "scans", on_result: Callable[[dict], None] | None = None,
                retries: int = DEFAULT_RETRIES, echo: Callable[[str], None] | None = print,
                connect_timeout: float = 30.0, total_frames: int | None = None, quiet: bool = False) -> list[dict]:
    """Run ``fn(task)`` for every task on dask (through :func:`pipelines.tasks.safe_call`: an exception is a
    ``failed`` record) and return the records in task order.

    Args:
        fn, tasks: picklable job function and task descriptions (tasks need a ``scan`` attribute).
        workers: processes of the LocalCluster started here (None = one per core); ignored with ``scheduler``.
        scheduler: address of an existing scheduler, e.g. ``tcp://host:8786``; nothing is started then.
        desc: label of the progress bar over scans.
        on_result: called in the driver with each record as its task completes.
        retries: extra attempts of a task whose run raised outside the job (e.g. a lost worker).
        echo: receives the dashboard line (None = silent).
        connect_timeout: seconds to wait for ``scheduler`` before raising :class:`InputError`.
        total_frames: frames all tasks will report (the frame bar's total, for its ETA); None = unknown.
        quiet: no progress bars.

    Frame progress: the jobs' :func:`~cnmprep.progress.report_frames` calls log events on
    :data:`~cnmprep.progress.FRAMES_TOPIC` in the workers; the driver subscribes to the topic and feeds
    the frame bar (a finished task's remaining frames are added from its record).
    """
    from distributed import Client, as_completed

    if retries < 0:
        raise InputError(f"retries: expected >= 0, got {retries}")
    tasks = list(tasks)
    if not tasks:
        return []
    cluster = None
    if scheduler is None:
        cluster = make_local_cluster(workers)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=connect_timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"scheduler {scheduler}: cannot connect ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else 'no answer'})") from None
    records: list[dict | None] = [None] * len(tasks)
    try:
        client.register_plugin(SingleThreadedWorkers())  # also on an existing cluster's workers
        if echo is not None:
            info = client.scheduler_info()
            count = len(info.get("workers", {}))
            where = (f"a LocalCluster of {count} workers on {client.scheduler.address}" if cluster is not None
                     else f"the cluster at {scheduler} ({count} workers now)")
            served = "dashboard" in info.get("services", {}) and (cluster is None or find_spec("bokeh") is not None)
            # (for an existing cluster the link is printed as its scheduler reports it)
            echo(f"dask: {where}; " + (f"dashboard {client.dashboard_link}" if served
                                       else "dashboard not served (install bokeh to get one)"))
        scans_bar = progress_bar(len(tasks), desc, "scan", quiet=quiet)
        frames_bar = progress_bar(total_frames, "frames", "frame", position=1, quiet=quiet)
        reported: dict[str, int] = {}
        finished: set[str] = set()

        def on_frames(event: Any) -> None:
            msg = event[1] if isinstance(event, tuple) and len(event) == 2 else event
            key = msg.get("key") if isinstance(msg, dict) else None
            if key is None or key in finished:
                return
            reported[key] = reported.get(key, 0) + int(msg.get("frames", 0))
            frames_bar.update(int(msg.get("frames", 0)))

        client.subscribe_topic(FRAMES_TOPIC, on_frames)
        run_id = uuid.uuid4().hex[:8]
        futures = {}
        for i, task in enumerate(tasks):
            key = f"{desc}-{run_id}-{i}-{_task_name(task, i)}"
            futures[client.submit(safe_call, fn, task, key=key, retries=retries, pure=False)] = i
        try:
            for future in as_completed(futures):
                i = futures[future]
                try:
                    record = future.result()
                except Exception as exc:  # noqa: BLE001 - a lost task is a failed scan, never a lost run
                    record = {"scan": _task_name(tasks[i], i), "status": "failed",
                              "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                                       .rstrip(": "), "seconds": 0.0}
                finished.add(future.key)
                frames_bar.update(max(0, int(record.get("frames", 0) or 0) - reported.get(future.key, 0)))
                scans_bar.update(1)
                records[i] = record
                future.release()
                if on_result is not None:
                    on_result(record)
        finally:
            client.unsubscribe_topic(FRAMES_TOPIC)
            frames_bar.close()
            scans_bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [r for r in records if r is not None]
