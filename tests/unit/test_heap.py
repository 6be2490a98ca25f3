"""A serving peer's heap (issue 12's soak): freed big buffers go back to the system.

glibc raises its mmap threshold each time a large block is freed, so after one big request
every later multi-MiB buffer comes from the heap and stays mapped once freed, pinned by
small allocations that live on. `tune_heap` pins the threshold. Each case runs in a fresh
interpreter (the setting is process-wide).
"""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

PATTERN = r'''
import gc, random, sys
if sys.argv[1] == "1":
    from owdl_mesh.mesh.heap import tune_heap
    assert tune_heap()
def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
big = bytearray(8 << 20); del big        # one large request raises glibc's threshold
rng = random.Random(0)
keep, live = [], []
r0 = rss()
for i in range(400):
    live.append(bytes(rng.randint(1, 6) << 20))  # requests of 1-6 MiB, a few in flight
    keep.append(bytes(rng.randint(64, 4096)))     # small things that live on
    if len(live) > 3:
        live.pop(rng.randrange(len(live)))
live.clear()
gc.collect()
print(rss() - r0)
'''


def _growth(tuned: bool) -> float:
    r = subprocess.run([sys.executable, "-c", PATTERN, "1" if tuned else "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return float(r.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc's allocator and /proc are what this is about")
def test_tune_heap_returns_freed_big_buffers_to_the_system():
    untuned, tuned = _growth(False), _growth(True)
    assert tuned < 5, (tuned, untuned)
    assert untuned > tuned + 10, (tuned, untuned)  # what the setting is there for (25 MB here)
