"""The heap of a long-serving process (a teacher, a serving student).

glibc grows its threshold for giving an allocation its own mapping each time such a
mapping is freed, so after a few large request buffers it keeps big freed blocks on the
heap for good; :func:`tune_heap` pins the threshold so they go back to the system.
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["tune_heap", "MMAP_THRESHOLD"]


#: Allocations at least this large get their own mapping, returned to the system on free.
MMAP_THRESHOLD = 128 * 1024


def tune_heap() -> bool:
    """Pin glibc's mmap threshold for a long-serving process; returns whether it applied.

    glibc raises its threshold for giving an allocation its own mapping each time such a
    block is freed (up to 32 MiB); after a few large requests (a teacher decodes payloads
    up to 8 MiB, and answers and sample sets of every size, on ~25 threads) every later big
    buffer comes from the thread arenas and stays mapped once freed, so RSS climbs with the
    work done. Setting ``M_MMAP_THRESHOLD`` once fixes it at 128 KiB (glibc's default) and
    turns the adjustment off: measured with the soak's fuzzer for 90 s in one process, RSS
    grew +24 MB without it and +3 MB with it (benchmarks/bench_soak.py). Process-wide, so the peer commands
    call it at start; a library user decides for their own process. No-op elsewhere than
    glibc.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, MMAP_THRESHOLD))  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False
