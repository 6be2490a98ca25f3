"""Executor benchmark: the same sweep on the local process pool and on Ray, in one run.

Prints one table: wall time of ``run_experiment`` with ``executor = "local"`` (the spawn pool
of ``workers``) and with ``executor = "ray"`` (a Ray instance on this machine with
``workers`` CPUs, started and shut down inside the call, as ``owdl experiment --executor
ray`` does), their ratio (target ≤ 1.15×), and whether the rows are identical (every field
but the per-unit wall times). Run::

    .venv/bin/python benchmarks/bench_executor.py              # the --quick sweep (minutes)
    .venv/bin/python benchmarks/bench_executor.py --world tiny --students 0,1 --schemes rr,entropy

The world is loaded (built if missing) before timing, so neither figure pays for it.
``--rounds N`` alternates the two executors N times (local first) and reports the medians.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time


def _strip(res):
    return ([{k: v for k, v in r.items() if k != "wall_s"} for r in res.rows],
            [{k: v for k, v in p.items() if k != "wall_s"} for p in res.prepared])


def main() -> None:
    from owdl_mesh.experiment import ExperimentConfig, run_experiment
    from owdl_mesh.world import WorldConfig, load_world

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", choices=("quick", "tiny"), default="quick")
    ap.add_argument("--students", default=None, help="e.g. 0,1 (default: the quick sweep's)")
    ap.add_argument("--schemes", default=None, help="e.g. rr,entropy (default: the quick sweep's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()

    changes: dict = {"workers": args.workers, "world": getattr(WorldConfig, args.world)()}
    if args.students:
        changes["students"] = tuple(int(s) for s in args.students.split(","))
    if args.schemes:
        changes["schemes"] = tuple(args.schemes.split(","))
    cfg = ExperimentConfig.quick(**changes)
    load_world(cfg.world, cache_dir=cfg.cache_dir, progress=False)

    times: dict[str, list[float]] = {"local": [], "ray": []}
    rows: dict[str, object] = {}
    for _ in range(args.rounds):
        for executor in ("local", "ray"):
            t0 = time.perf_counter()
            res = run_experiment(cfg.replace(executor=executor))
            times[executor].append(time.perf_counter() - t0)
            rows[executor] = _strip(res)
    local, ray = statistics.median(times["local"]), statistics.median(times["ray"])
    n_chains = len(cfg.students) * len(cfg.schemes) * len(cfg.t_values)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"owdl_mesh executor benchmark — {args.world} world, {len(cfg.students)} students, "
          f"{n_chains} chains + {len(cfg.students)} prepare units, {args.workers} workers, "
          f"{os.cpu_count()} cores, {args.rounds} round(s), load average {load:.1f} at the end")
    print(f"{'executor':<44} {'wall s':>9} {'ratio':>7}")
    print(f"{'local process pool (reference)':<44} {local:>9.1f} {1.0:>6.2f}×")
    print(f"{'Ray, local instance started in the call':<44} {ray:>9.1f} {ray / local:>6.2f}×")
    if args.rounds > 1:
        print("rounds (s): " + "; ".join(f"{k} " + ", ".join(f"{t:.1f}" for t in v) for k, v in times.items()))
    print(f"rows identical: {'yes' if rows['local'] == rows['ray'] else 'NO'}")


if __name__ == "__main__":
    main()
