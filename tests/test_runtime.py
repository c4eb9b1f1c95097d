"""cnmprep.runtime: the allocator setting the command-line tools apply at start-up."""

from __future__ import annotations

import ctypes.util
import platform
import subprocess
import sys

import pytest

from cnmprep.runtime import tune_allocator

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc" and ctypes.util.find_library("c")


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's; elsewhere tune_allocator is a documented no-op")
def test_tune_allocator_keeps_freed_frame_sized_arrays_in_the_process():
    # In a fresh interpreter: after tuning, freeing 64 MB of 1.2 MB arrays must not hand the memory
    # back to the kernel (resident set stays), while the untuned default gives it back.
    code = """
import sys, numpy as np
from cnmprep.runtime import tune_allocator
if sys.argv[1] == "tuned":
    assert tune_allocator()
def rss():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1])
blocks = [np.ones(300_000, np.float32) for _ in range(54)]
before = rss()
del blocks
print(before - rss())
"""
    released = {mode: int(subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True,
                                         check=True).stdout) for mode in ("tuned", "default")}
    page_mb = 4096 / 2 ** 20
    assert released["tuned"] * page_mb < 8
    assert released["default"] * page_mb > 40


def test_tune_allocator_returns_a_bool():
    assert tune_allocator() in (True, False)
