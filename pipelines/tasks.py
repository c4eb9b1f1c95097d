"""One task's run, the same in-process and on dask: an exception becomes a ``failed`` record."""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from typing import Any

from cnmprep.errors import describe_os_error

__all__ = ["safe_call"]


def safe_call(fn: Callable[[Any], dict], task: Any) -> dict:
    """Run ``fn(task)``; an exception becomes a ``failed`` record (``scan``, ``error`` one line, ``traceback``)
    instead of stopping the run. ``seconds`` is added when the record lacks it."""
    start = time.perf_counter()
    try:
        result = fn(task)
    except Exception as exc:  # noqa: BLE001 - a failing scan must never stop the other scans
        name = getattr(task, "scan", None) or getattr(task, "name", None) or str(task)
        if isinstance(exc, OSError):  # a full disk, a read-only folder: the path and the cause
            error = describe_os_error(exc)
        else:
            error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        result = {"scan": name, "status": "failed", "error": error, "traceback": traceback.format_exc()}
    result.setdefault("seconds", time.perf_counter() - start)
    return result
