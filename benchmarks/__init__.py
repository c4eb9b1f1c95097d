"""Benchmarks: each ``bench_*.py`` module measures a real code path against its baseline in the same run."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def one_core() -> Iterator[None]:
    """Hold torch, OpenCV and the BLAS / OpenMP pools (threadpoolctl, a dependency of the dev tools) to one
    thread for the block, as "1 core" in the tables means; the previous settings come back afterwards."""
    import cv2
    import torch
    from threadpoolctl import threadpool_limits

    cv_threads, torch_threads = cv2.getNumThreads(), torch.get_num_threads()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        cv2.setNumThreads(cv_threads)
        torch.set_num_threads(torch_threads)
