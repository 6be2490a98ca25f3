"""Benchmark: what the student's trust checks cost (issue 18's budget: ≤ 20 % of a stage's
time for the student, ≤ 10 % more questions for the teacher).

Runs one student's three stages (``lookalike``, T = 1 and T = 10, in-process twin) twice per
T — checks off, then on — on the same machine in the same run, and prints per stage: the
stage's wall time with the checks off (the reference), with them on, the time spent judging
(``transfer`` event → ``judge`` event: the reference run on the previous student and the
three checks), that time as a share of the stage, and the questions the teacher answered in
each run (the checks ask none).

Run: ``.venv/bin/python benchmarks/bench_trust.py [--world quick|default] [--student 0]``.
Torch uses one thread, like the experiment's workers.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch


def _run(cfg, student: int, t: int, wd: str, trust: bool) -> tuple[list[dict], list[float]]:
    from owdl_mesh.experiment import units as exp_units
    from owdl_mesh.learning import learner as learner_mod

    judge_s: list[float] = []
    stamp: dict[str, float] = {}
    orig = learner_mod.ContinualLearner._emit

    def timed(self, name, stage, **data):
        if name == "transfer":
            stamp["t"] = time.perf_counter()
        elif name == "judge":
            judge_s.append(time.perf_counter() - stamp["t"])
        orig(self, name, stage, **data)

    learner_mod.ContinualLearner._emit = timed
    try:
        rows = exp_units.chain(cfg.replace(trust=cfg.trust.replace(enabled=trust)), student,
                              "lookalike", t, wd)
    finally:
        learner_mod.ContinualLearner._emit = orig
    return rows, judge_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", choices=("quick", "default"), default="quick")
    ap.add_argument("--student", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from owdl_mesh.experiment import ExperimentConfig
    from owdl_mesh.experiment import units as exp_units
    from owdl_mesh.world import WorldConfig

    wcfg = WorldConfig.quick() if args.world == "quick" else WorldConfig.default()
    cfg = ExperimentConfig(world=wcfg, workers=1, upper_bound=False, t_values=(1, 10))
    print(f"# bench_trust: {args.world} world, student {args.student}, lookalike, T' = "
          f"{cfg.questions:,}, load avg {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    head = ("T", "stage", "stage s, checks off", "stage s, on", "ratio", "judging s",
            "share of stage", "teacher questions off / on")
    lines = []
    with tempfile.TemporaryDirectory() as wd:
        exp_units.prepare(cfg, args.student, wd)
        for t in cfg.t_values:
            off, _ = _run(cfg, args.student, t, wd, trust=False)
            on, judged = _run(cfg, args.student, t, wd, trust=True)
            for a, b, j in zip(off, on, judged):
                lines.append((str(t), str(a["stage"]), f"{a['wall_s']:.2f}", f"{b['wall_s']:.2f}",
                              f"{b['wall_s'] / a['wall_s']:.2f}", f"{j:.2f}",
                              f"{100 * j / b['wall_s']:.1f} %",
                              f"{a['questions_used']:,} / {b['questions_used']:,}"))
    widths = [max(len(h), *(len(r[i]) for r in lines)) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    print("  ".join("-" * w for w in widths))
    for r in lines:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))


if __name__ == "__main__":
    main()
