"""release_memory gives a fragmented heap's free pages back to the OS (issue 7's peak RSS)."""

from __future__ import annotations

import ctypes.util
from pathlib import Path

import numpy as np
import pytest

from gwcnn_repro.memory import release_memory

# Blocks below glibc's default mmap threshold (128 KiB) come from the heap.
BLOCK = 100 * 1024
N_BLOCKS = 2000  # ~200 MB
# Of the ~195 MB freed, at least this much must go back: whole free pages inside the heap are
# released by malloc_trim (glibc >= 2.8); a generous margin for what glibc keeps.
MIN_RETURNED_MIB = 100


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not Path("/proc/self/status").exists() or not ctypes.util.find_library("c"),
                    reason="needs Linux /proc and a C library")
def test_trim_returns_freed_heap_pages():
    blocks = [np.ones(BLOCK // 8) for _ in range(N_BLOCKS)]  # touched, so resident
    keep = blocks[-1]  # the heap's top stays in use: free() alone cannot shrink the heap
    del blocks
    before = _rss_mib()
    assert release_memory() is True
    after = _rss_mib()
    assert before - after >= MIN_RETURNED_MIB, (before, after)
    assert keep.sum() == BLOCK // 8
