"""Give freed heap memory back to the operating system between training steps.

Measured (issue 7): a Siamese step on 2 × 8 SHREC'11 shapes at n = 1000 frees ~600 MiB of
temporaries at its backward, but glibc keeps them in the process's heap (the freed blocks are
fragmented, and after large frees glibc raises its mmap threshold, so later tensors of a few MB
come from the heap too). The resident set then stayed ~1 GB between steps and the peak grew with
every step: 1177 -> 1393 MiB over 5 steps, 2725 MiB over the 60 steps of a 480-shape epoch pair.
``malloc_trim(0)`` after each step returns those pages (RSS 1 GB -> 368 MiB after every step
here) for a few ms, against a step of several seconds.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        return ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
        return None


def release_memory() -> bool:
    """Return the heap's free pages to the OS (glibc ``malloc_trim(0)``).

    Returns:
        True if glibc's ``malloc_trim`` ran, False where it does not exist (then a no-op).
    """
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
