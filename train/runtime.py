"""Process-wide settings that make CPU training faster without changing any result."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

# mallopt(3) parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value (64-bit)
TRIM_THRESHOLD = 1 << 30


@functools.cache
def tune_allocator() -> bool:
    """Keep freed activation buffers in the heap instead of returning them to the OS (glibc).

    A CQL update allocates and frees tens of MB of activations. By default glibc serves blocks
    over its dynamic mmap threshold with fresh ``mmap`` pages and gives them back on ``free``, so
    every update page-faults its activations in again. With a fixed 32 MiB mmap threshold, a
    1 GiB trim threshold and one arena (the ensemble's worker threads would otherwise each grow
    and trim their own), the same memory is reused from the second update on. Results are
    unchanged; only where blocks live differs.
    Returns whether the settings were applied (False off glibc, e.g. macOS or musl).
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    settings = ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_ARENA_MAX, 1))
    return all(mallopt(param, value) == 1 for param, value in settings)
