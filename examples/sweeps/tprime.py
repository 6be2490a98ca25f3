"""Top-1 against T′, the questions a questioner may ask per transfer (docs/results.md, "T′").

Runs ``owdl experiment`` once per T′ (each into ``OUT/q<T′>/``; a T′ whose
``results.json`` is already there is read, not run again), then prints the final stage's
top-1 (mean ± std over students) per T′ and T, and draws ``OUT/top1_vs_tprime.png``.

    python examples/sweeps/tprime.py --out results/tprime                      # the docs' sweep
    python examples/sweeps/tprime.py --world-seed 1 --eval-session validation --out results/tprime-v1
    python examples/sweeps/tprime.py --out results/tprime --format json        # for scripts

Every other setting is the experiment's default (6 students, 3 stages, MLP teachers); the
upper bound is skipped (it does not depend on T′: take it from one ordinary run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path
from typing import Any


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def sweep(args: argparse.Namespace) -> list[dict[str, Any]]:
    """One row per (T′, T): the final stage's mean and std top-1 over the students."""
    from owdl_mesh.experiment import ExperimentConfig, run_experiment
    from owdl_mesh.world import WorldConfig

    base = ExperimentConfig(world=getattr(WorldConfig, args.world)())
    rows = []
    for q in args.questions:
        out = args.out / f"q{q}"
        path = out / "results.json"
        if not path.exists():
            cfg = base.replace(world=dataclasses.replace(base.world, seed=args.world_seed), questions=q,
                               schemes=(args.scheme,), t_values=args.t, students=args.students,
                               eval_session=args.eval_session, upper_bound=False)
            print(f"T′ = {q:,}: running into {out}", file=sys.stderr)
            res = run_experiment(cfg, progress=not args.no_progress)
            res.write_json(path)
            res.write_csv(out / "results.csv")
        doc = json.loads(path.read_text())
        last = doc["config"]["stages"]
        for t in doc["config"]["t_values"]:
            v = [r["top1"] for r in doc["rows"]
                 if r["T"] == t and r["stage"] == last and r["scheme"] == args.scheme]
            rows.append({"questions": q, "T": t, "top1_mean": statistics.mean(v),
                         "top1_std": statistics.pstdev(v), "n": len(v)})
    return rows


def draw(rows: list[dict[str, Any]], path: Path, title: str) -> Path:
    """top-1 (mean ± std) against T′ (log axis), one line per T."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for t in sorted({r["T"] for r in rows}):
        rs = sorted((r for r in rows if r["T"] == t), key=lambda r: r["questions"])
        ax.errorbar([r["questions"] for r in rs], [100 * r["top1_mean"] for r in rs],
                    yerr=[100 * r["top1_std"] for r in rs], marker="o", capsize=3, label=f"T = {t}")
    qs = sorted({r["questions"] for r in rows})
    ax.set_xscale("log")
    ax.set_xticks(qs, [f"{q:,}" for q in qs])
    ax.set_xlabel("T′ (questions per transfer)")
    ax.set_ylabel("final-stage top-1 %")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main() -> None:
    """Parse the flags, sweep, print the table and draw the plot."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--questions", type=_ints, default=(500, 1000, 2000, 5000, 10000), help="T′ values")
    ap.add_argument("--t", type=_ints, default=(1, 10), help="T values")
    ap.add_argument("--students", type=_ints, default=(0, 1, 2, 3, 4, 5))
    ap.add_argument("--scheme", default="lookalike", help="the questioner swept")
    ap.add_argument("--world", choices=("default", "quick", "tiny"), default="default",
                    help="world preset (tiny: a smoke run of the script itself)")
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--eval-session", default="test", help="test (report) or validation (tune)")
    ap.add_argument("--out", type=Path, default=Path("results/tprime"))
    ap.add_argument("--format", choices=("text", "json"), default="text")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    rows = sweep(args)
    png = draw(rows, args.out / "top1_vs_tprime.png",
               f"{args.scheme}, world {args.world_seed}, {args.eval_session} session")
    if args.format == "json":
        print(json.dumps({"rows": rows, "plot": str(png)}, indent=2))
        return
    print(f"{'T′':>7}  {'T':>3}  top-1 %")
    for r in rows:
        print(f"{r['questions']:>7,}  {r['T']:>3}  {100 * r['top1_mean']:.1f} ± {100 * r['top1_std']:.1f}")
    print(f"plot: {png}")


if __name__ == "__main__":
    main()
