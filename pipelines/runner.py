"""Run per-scan tasks and collect their result records.

``workers == 1`` runs in this process (for debugging); otherwise the tasks go to dask (see
``pipelines/cluster.py``). Each task is independent and writes only its own shard; the driver (the caller)
receives every result through ``on_result`` as soon as it completes, so it can record progress in the
manifest and a killed driver can resume.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from cnmprep.progress import frames_callback
from pipelines.progress import progress_bar
from pipelines.tasks import safe_call

__all__ = ["run_scan_tasks"]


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
    :func:`cnmprep.progress.report_frames` calls, also from dask workers (events on
    :data:`cnmprep.progress.FRAMES_TOPIC`).
    """
    if scheduler is None and workers == 1:
        return _run_in_process(fn, tasks, desc=desc, on_result=on_result, total_frames=total_frames, quiet=quiet)
    from pipelines.cluster import run_on_dask  # dask is imported only when used

    return run_on_dask(fn, tasks, workers=workers, scheduler=scheduler, desc=desc,
                       on_result=on_result, total_frames=total_frames, quiet=quiet,
                       echo=None if quiet else echo)


def _run_in_process(fn: Callable[[Any], dict], tasks: Sequence[Any], *, desc: str,
                    on_result: Callable[[dict], None] | None, total_frames: int | None = None,
                    quiet: bool = False) -> list[dict]:
    """Run every task in this process, in order, with the scan and frame progress bars."""
    results = []
    scans_bar = progress_bar(len(tasks), desc, "scan", quiet=quiet)
    frames_bar = progress_bar(total_frames, "frames", "frame", position=1, quiet=quiet)
    reported = [0]

    def frames_done(count: int) -> None:
        reported[0] += count
        frames_bar.update(count)

    try:
        with frames_callback(frames_done):
            for task in tasks:
                reported[0] = 0
                record = safe_call(fn, task)
                frames_bar.update(max(0, int(record.get("frames", 0) or 0) - reported[0]))
                scans_bar.update(1)
                if on_result is not None:
                    on_result(record)
                results.append(record)
    finally:
        frames_bar.close()
        scans_bar.close()
    return results
