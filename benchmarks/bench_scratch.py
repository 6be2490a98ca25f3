"""The MLP's inference scratch: one model's answer time with and without it, under glibc's
default heap and under the peers' pinned mmap threshold.

A serving peer pins glibc's mmap threshold at 128 KiB (``tune_heap``), so there every
fresh buffer larger than that is a new mapping, faulted in page by page. ``MLPLocalizer``
answers in a process-wide :class:`~owdl_mesh.localizers.mlp.Scratch` so that a warm call
allocates nothing large. This benchmark times ``model.answer(x, "probs")`` for the paper's
MLP (100 → 4096 → 100, one torch thread) with the scratch, and with it turned off (the
module's ``SCRATCH`` swapped for one that is never free, so every call takes the fresh-
buffer path the code had before). The two are alternated within each round, best of
rounds. The heap setting is process-wide, so each heap mode runs in a child process of
its own. Page faults per call (``ru_minflt``) come with each figure.

Reference (same run): the same call without the scratch.

Run: ``.venv/bin/python benchmarks/bench_scratch.py [--rounds 5] [--calls 20] [--format json]``
(``--child default|pinned`` is the child mode, started by the benchmark.)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

BATCHES = (1, 64, 1024, 4096)


class _NeverFree:
    """A scratch that is always taken: every call works in fresh buffers."""

    max_bytes = 0

    def borrow(self) -> bool:
        return False


def _child(mode: str, rounds: int, calls: int) -> None:
    import torch

    torch.set_num_threads(1)
    if mode == "pinned":
        from owdl_mesh.mesh.heap import tune_heap

        if not tune_heap():
            print(json.dumps({"error": "tune_heap did not apply (not glibc?)"}))
            return
    from owdl_mesh.localizers import mlp
    from owdl_mesh.perception.rrf import random_rr

    model = mlp.MLPLocalizer(100, 100, 4096, seed=0)
    rng = np.random.default_rng(0)
    scratch, never = mlp.SCRATCH, _NeverFree()
    out = []
    for n in BATCHES:
        x = random_rr(rng, n, 100, 10).astype(np.float32)
        reps = calls if n > 1 else calls * 50
        best = {"with": float("inf"), "without": float("inf")}
        faults = {"with": 0.0, "without": 0.0}
        for _ in range(rounds):
            for name, s in (("with", scratch), ("without", never)):
                mlp.SCRATCH = s  # type: ignore[assignment]
                model.answer(x, "probs")  # warm: the scratch is sized here
                f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                t0 = time.perf_counter()
                for _ in range(reps):
                    model.answer(x, "probs")
                dt = (time.perf_counter() - t0) / reps
                df = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / reps
                if dt < best[name]:
                    best[name], faults[name] = dt, df
        mlp.SCRATCH = scratch
        out.append({"heap": mode, "batch": n, "with_ms": best["with"] * 1e3,
                    "without_ms": best["without"] * 1e3, "with_faults": faults["with"],
                    "without_faults": faults["without"]})
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=20, help="calls per timing (×50 at batch 1)")
    ap.add_argument("--format", choices=("text", "json"), default="text")
    ap.add_argument("--child", choices=("default", "pinned"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.child, a.rounds, a.calls)
        return
    load0 = os.getloadavg()[0]
    rows = []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for mode in ("default", "pinned"):
        r = subprocess.run([sys.executable, __file__, "--child", mode, "--rounds", str(a.rounds),
                            "--calls", str(a.calls)], capture_output=True, text=True, env=env,
                           check=True)
        got = json.loads(r.stdout.strip().splitlines()[-1])
        if isinstance(got, dict):
            raise SystemExit(f"bench_scratch: {got['error']}")
        rows += got
    if a.format == "json":
        print(json.dumps({"load": [load0, os.getloadavg()[0]], "rows": rows}))
        return
    print(f"bench_scratch: MLP 100→4096→100, model.answer(x, 'probs'), 1 torch thread, best of "
          f"{a.rounds} rounds, with and without the scratch alternated; load average "
          f"{load0:.1f} → {os.getloadavg()[0]:.1f}")
    print(f"{'heap':8s} {'batch':>5s} {'with, ms':>10s} {'without, ms':>12s} {'ratio':>6s} "
          f"{'faults/call with':>17s} {'without':>8s}")
    for r in rows:
        print(f"{r['heap']:8s} {r['batch']:5d} {r['with_ms']:10.3f} {r['without_ms']:12.3f} "
              f"{r['with_ms'] / r['without_ms']:6.2f} {r['with_faults']:17.0f} "
              f"{r['without_faults']:8.0f}")


if __name__ == "__main__":
    main()
