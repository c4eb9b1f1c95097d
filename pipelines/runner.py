"""Run per-scan tasks and collect their result records.

``workers == 1`` runs in this process (for debugging); otherwise the tasks go to dask (see
``pipelines/cluster.py``). Each task is independent and writes only its own shard; the driver (the caller)
receives every result through ``on_result`` as soon as it completes, so it can record progress in the
manifest and a killed driver can resume.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any


def _safe_call(fn: Callable[[Any], dict], task: Any) -> dict:
    """Run one task; an exception becomes a ``failed`` record instead of stopping the run."""
    start = time.perf_counter()
    try:
        result = fn(task)
    except Exception as exc:  # noqa: BLE001 - a failing scan must never stop the other scans
        name = getattr(task, "scan", None) or getattr(task, "name", None) or str(task)
        result = {"scan": name, "status": "failed", "error": str(exc).splitlines()[0] if str(exc) else
                  type(exc).__name__, "traceback": traceback.format_exc()}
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
        results = []
        for task in tasks:
            record = _safe_call(fn, task)
            if on_result is not None:
                on_result(record)
            results.append(record)
        return results
    from pipelines.cluster import run_on_dask  # dask is imported only when used

    return run_on_dask(_safe_call, fn, tasks, workers=workers, scheduler=scheduler, desc=desc,
                       on_result=on_result)
