"""Run per-scan tasks and collect their result records.

``workers == 1`` runs in this process (for debugging); otherwise the tasks go to dask (see
``pipelines/cluster.py``). Each task is independent and writes only its own shard; the driver (the caller)
receives every result through ``on_result`` as soon as it completes, so it can record progress in the
manifest and a killed driver can resume.
"""

from __future__ import annotations

import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

#: dask event topic on which workers report finished frames (see :func:`report_frames`).
FRAMES_TOPIC = "cnmprep-frames"
_frames_callback: Callable[[int], None] | None = None


def report_frames(count: int = 1) -> None:
    """Tell the running pipeline that the current task finished ``count`` more frames (drives the frame
    progress bar). Job functions may call it; outside a run it does nothing.

    In-process (``workers == 1``) it calls the runner's callback; inside a dask worker it logs an event
    ``{"key": task key, "frames": count}`` on :data:`FRAMES_TOPIC`, which the driver subscribes to.
    """
    if _frames_callback is not None:
        _frames_callback(count)
        return
    if "distributed" not in sys.modules:  # not in a dask worker, and importing dask here would be slow
        return
    from distributed import get_worker

    try:
        worker = get_worker()
        key = worker.get_current_task()
    except ValueError:  # not running inside a worker
        return
    worker.log_event(FRAMES_TOPIC, {"key": str(key), "frames": int(count)})


def _progress_bar(total: int | None, desc: str, unit: str, position: int = 0):
    """A tqdm bar on the terminal (disabled when stderr is not a terminal)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, position=position, disable=None, leave=True,
                dynamic_ncols=True)


def _safe_call(fn: Callable[[Any], dict], task: Any) -> dict:
    """Run one task; an exception becomes a ``failed`` record instead of stopping the run."""
    start = time.perf_counter()
    try:
        result = fn(task)
    except Exception as exc:  # noqa: BLE001 - a failing scan must never stop the other scans
        name = getattr(task, "scan", None) or getattr(task, "name", None) or str(task)
        if isinstance(exc, OSError):  # a full disk, a read-only folder: the path and the cause
            from cnmprep.cli.errors import describe_os_error

            error = describe_os_error(exc)
        else:
            error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        result = {"scan": name, "status": "failed", "error": error, "traceback": traceback.format_exc()}
    result.setdefault("seconds", time.perf_counter() - start)
    return result


def run_scan_tasks(fn: Callable[[Any], dict], tasks: Sequence[Any], *, workers: int | None = 1,
                   scheduler: str | None = None, desc: str = "scans",
                   on_result: Callable[[dict], None] | None = None) -> list[dict]:
    """Run ``fn(task)`` for every task and return the result records in task order.

    Args:
        fn: picklable top-level function returning a dict with at least ``scan`` and ``status``.
        tasks: picklable task descriptions.
        workers: local worker processes; 1 = in-process. None = one per core.
        scheduler: address of an existing dask scheduler; overrides ``workers``.
        on_result: called in the driver with each record as it completes.
    """
    if scheduler is None and workers == 1:
        return _run_in_process(fn, tasks, desc=desc, on_result=on_result)
    from pipelines.cluster import run_on_dask  # dask is imported only when used

    return run_on_dask(_safe_call, fn, tasks, workers=workers, scheduler=scheduler, desc=desc,
                       on_result=on_result)


def _run_in_process(fn: Callable[[Any], dict], tasks: Sequence[Any], *, desc: str,
                    on_result: Callable[[dict], None] | None) -> list[dict]:
    """Run every task in this process, in order, with the scan and frame progress bars."""
    global _frames_callback
    results = []
    scans_bar = _progress_bar(len(tasks), desc, "scan")
    frames_bar = _progress_bar(None, "frames", "frame", position=1)
    reported = [0]

    def frames_done(count: int) -> None:
        reported[0] += count
        frames_bar.update(count)

    previous, _frames_callback = _frames_callback, frames_done
    try:
        for task in tasks:
            reported[0] = 0
            record = _safe_call(fn, task)
            frames_bar.update(max(0, int(record.get("frames", 0) or 0) - reported[0]))
            scans_bar.update(1)
            if on_result is not None:
                on_result(record)
            results.append(record)
    finally:
        _frames_callback = previous
        frames_bar.close()
        scans_bar.close()
    return results
