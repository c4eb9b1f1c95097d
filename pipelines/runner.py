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


def _progress_bar(total: int | None, desc: str, unit: str, position: int = 0, quiet: bool = False):
    """A tqdm bar on the terminal: count, rate and, with a ``total``, the ETA. Disabled when stderr is not a
    terminal (tqdm's ``disable=None``) and with ``quiet``."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, position=position, disable=True if quiet else None,
                leave=True, dynamic_ncols=True, smoothing=0.1)


def progress_shown(quiet: bool = False) -> bool:
    """Whether the progress bars are drawn: stderr is a terminal and not ``quiet``."""
    return not quiet and sys.stderr.isatty()


def progress_echo(echo: Callable[[str], None]) -> Callable[[str], None]:
    """``echo`` for lines printed while progress bars may be drawn: above the bars (tqdm.write) when they are."""
    if not progress_shown():
        return echo

    def write(line: str) -> None:
        from tqdm import tqdm

        tqdm.write(line)

    return write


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
                   on_result: Callable[[dict], None] | None = None, total_frames: int | None = None,
                   quiet: bool = False, echo: Callable[[str], None] | None = print) -> list[dict]:
    """Run ``fn(task)`` for every task and return the result records in task order.

    Args:
        fn: picklable top-level function returning a dict with at least ``scan`` and ``status``.
        tasks: picklable task descriptions.
        workers: local worker processes; 1 = in-process. None = one per core.
        scheduler: address of an existing dask scheduler; overrides ``workers``.
        on_result: called in the driver with each record as it completes.
        total_frames: frames all tasks will report (the frame bar's total, for its ETA); None = unknown.
        quiet: no progress bars and no dask line.
        echo: receives the dask line (where the cluster and its dashboard are).

    Progress: on a terminal, a bar over scans and a bar over frames (count, rate, ETA), fed by the jobs'
    :func:`report_frames` calls, also from dask workers (events on :data:`FRAMES_TOPIC`).
    """
    if scheduler is None and workers == 1:
        return _run_in_process(fn, tasks, desc=desc, on_result=on_result, total_frames=total_frames, quiet=quiet)
    from pipelines.cluster import run_on_dask  # dask is imported only when used

    return run_on_dask(_safe_call, fn, tasks, workers=workers, scheduler=scheduler, desc=desc,
                       on_result=on_result, total_frames=total_frames, quiet=quiet,
                       echo=None if quiet else echo)


def _run_in_process(fn: Callable[[Any], dict], tasks: Sequence[Any], *, desc: str,
                    on_result: Callable[[dict], None] | None, total_frames: int | None = None,
                    quiet: bool = False) -> list[dict]:
    """Run every task in this process, in order, with the scan and frame progress bars."""
    global _frames_callback
    results = []
    scans_bar = _progress_bar(len(tasks), desc, "scan", quiet=quiet)
    frames_bar = _progress_bar(total_frames, "frames", "frame", position=1, quiet=quiet)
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
