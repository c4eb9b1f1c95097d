"""Process-wide settings the command-line tools apply at start-up (not on import of the library).

glibc returns freed blocks above its mmap threshold (128 KiB, raised dynamically up to 32 MiB) and the
heap top above its trim threshold to the kernel. The per-frame geometry allocates and frees many
frame-sized arrays (1.2 MB for 640x480 float32): with the default thresholds many of them are mmap'ed,
page-faulted and unmapped anew on every call, and an environment with ``MALLOC_TRIM_THRESHOLD_`` set (dask's
nanny sets 65536 for its workers) switches the dynamic threshold off altogether. Measured on this project's
plane segmentation at 640x480: 20-30 % of the time per frame; on build-cnm's normals in dask workers: twice
the CPU time. :func:`tune_allocator` keeps up to :data:`MALLOC_THRESHOLD_BYTES` of freed memory in the
process instead.
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["MALLOC_THRESHOLD_BYTES", "tune_allocator"]

MALLOC_THRESHOLD_BYTES = 256 << 20
"""glibc trim and mmap thresholds set by :func:`tune_allocator` (bytes)."""

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters of glibc's <malloc.h>


def tune_allocator() -> bool:
    """Set glibc's trim and mmap thresholds to :data:`MALLOC_THRESHOLD_BYTES` in this process.

    Returns True when applied, False where there is no glibc ``mallopt`` (other C libraries, macOS,
    Windows): a no-op there.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_TRIM_THRESHOLD, MALLOC_THRESHOLD_BYTES)) and bool(
        mallopt(_M_MMAP_THRESHOLD, MALLOC_THRESHOLD_BYTES))
