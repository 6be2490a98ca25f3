"""Every benchmark starts: its imports resolve and its flags parse (``--help``).

bench_soak.py once went months unrunnable after a helper it imports moved
(tests/sandbox_escapes.py); nothing ran it, so nothing noticed.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCHMARKS = sorted((Path(__file__).resolve().parents[2] / "benchmarks").glob("bench_*.py"))


def test_every_benchmark_starts():
    assert len(BENCHMARKS) >= 10
    procs = {b.name: subprocess.Popen([sys.executable, str(b), "--help"], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True) for b in BENCHMARKS}
    failed = {}
    for name, p in procs.items():
        out, err = p.communicate(timeout=120)
        if p.returncode != 0 or "usage" not in out.lower():
            failed[name] = (p.returncode, err.strip().splitlines()[-3:])
    assert not failed, failed
