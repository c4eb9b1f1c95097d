"""How a per-scan job reports progress, without knowing who runs it (the orchestration layer listens).

A job calls :func:`report_frames` after each finished frame. In-process, the runner of ``pipelines``
installs a callback with :func:`frames_callback`; inside a dask worker the count goes out as a worker event
on :data:`FRAMES_TOPIC`, which the driver subscribes to. Outside a run it does nothing.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

__all__ = ["FRAMES_TOPIC", "frames_callback", "report_frames"]

FRAMES_TOPIC = "cnmprep-frames"
"""dask event topic on which workers report finished frames: events ``{"key": task key, "frames": count}``."""

_callback: Callable[[int], None] | None = None


def report_frames(count: int = 1) -> None:
    """Tell the running pipeline that the current task finished ``count`` more frames (drives the frame
    progress bar). Outside a run it does nothing."""
    if _callback is not None:
        _callback(count)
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


@contextlib.contextmanager
def frames_callback(callback: Callable[[int], None]) -> Iterator[None]:
    """Within the block, :func:`report_frames` in this process calls ``callback(count)``."""
    global _callback
    previous, _callback = _callback, callback
    try:
        yield
    finally:
        _callback = previous
