"""Benchmark: the learning side and the in-process teacher (the reference for mesh and sandbox).

Prints one table — our figure, a same-run reference, the ratio:

- questions/s the MLP teacher (N=100 → 4096 → 100) answers in-process through
  ``MLPLocalizer.answer(x, "probs")`` with batches of 1 and 1024, against a bare
  ``torch.no_grad`` forward of the same network (the ratio is our validation/softmax cost);
- a transfer through :class:`LocalTeacher` + :class:`InProcessRunner` (rr, T′ = 10,000),
  against the same number of bare ``answer`` calls;
- one distillation stage (``ContinualLearner.stage``: transfer + self-replay + balance +
  KD + evaluate), against ``distil`` alone on the same pseudo-dataset size;
- ``owdl experiment --quick`` end to end (``--with-quick``), and the full default
  experiment, estimated from measured work units (one ``prepare``, one ``chain`` per scheme)
  × the number of units / workers — reported as an estimate, against the 30-minute aim.

Run: ``.venv/bin/python benchmarks/bench_learning.py [--with-quick] [--world quick|default]``.
Torch uses one thread per process here, like the experiment's workers.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch


def _rate(fn, n_rows: int, min_s: float = 1.0) -> float:
    fn()  # warm
    t0, reps = time.perf_counter(), 0
    while time.perf_counter() - t0 < min_s:
        fn()
        reps += 1
    return reps * n_rows / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--with-quick", action="store_true", help="also time `owdl experiment --quick` end to end")
    ap.add_argument("--teacher-only", action="store_true",
                    help="only the in-process teacher rows (seconds; no world needed)")
    ap.add_argument("--world", choices=("quick", "default"), default="quick",
                    help="world for the stage and full-run estimate (default: quick; 'default' needs it built)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from owdl_mesh.experiment import ExperimentConfig, run_experiment
    from owdl_mesh.experiment import units as exp_units
    from owdl_mesh.learning.kd import distil
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.perception.rrf import random_rr
    from owdl_mesh.service import LocalTeacher
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import load_questioner
    from owdl_mesh.transfer.record import TeacherModel
    from owdl_mesh.world import WorldConfig

    rows: list[tuple[str, str, str, str, str]] = []
    rng = np.random.default_rng(0)
    m = MLPLocalizer(seed=0)
    for bs in (1, 1024):
        x = random_rr(rng, bs)
        xt = torch.from_numpy(x)
        ours = _rate(lambda: m.answer(x, "probs"), bs)

        def bare():
            with torch.no_grad():
                torch.softmax(m.net(xt), dim=1)

        ref = _rate(bare, bs)
        rows.append((f"MLP teacher answers/s, batch {bs}", f"{ours:,.0f}", "bare torch forward",
                     f"{ref:,.0f}", f"{ours / ref:.2f}"))

    teacher = LocalTeacher("bench", TeacherModel(m), Budget(max_questions=10_000, max_per_class=100, max_total=10_000))
    prog = load_questioner("rr")
    t0 = time.perf_counter()
    res = teacher.transfer(prog, Budget(max_questions=10_000, max_per_class=100, max_total=10_000))
    tr = time.perf_counter() - t0
    xq = random_rr(rng, 10_000)
    t0 = time.perf_counter()
    for i in range(0, 10_000, 4096):
        m.answer(xq[i:i + 4096], "probs")
    ref = time.perf_counter() - t0
    assert res.ok
    rows.append(("transfer rr, T'=10,000, in-process (s)", f"{tr:.3f}", "bare answer() of 10,000",
                 f"{ref:.3f}", f"{tr / ref:.2f}"))

    # The full run's settings (hidden 4096, T' = 10,000) on the chosen world: a stage's cost
    # is set by the pseudo-dataset size (100 self-replay samples per known class + T per
    # teacher class, balanced), which does not depend on the world's views per class.
    if args.teacher_only:
        _print(rows)
        return
    wcfg = WorldConfig.quick() if args.world == "quick" else WorldConfig.default()
    cfg = ExperimentConfig(world=wcfg, workers=1)
    with tempfile.TemporaryDirectory() as wd:
        t0 = time.perf_counter()
        exp_units.prepare(cfg, 0, wd)
        t_prep = time.perf_counter() - t0
        chain_t = {}
        for scheme in cfg.schemes:
            t0 = time.perf_counter()
            out = exp_units.chain(cfg, 0, scheme, 10, wd)
            chain_t[scheme] = time.perf_counter() - t0
        stage_s = np.mean([r["wall_s"] for r in out])
        size = out[-1]["train_size"]
    data_x = random_rr(rng, size)
    from owdl_mesh.learning.kd import PseudoDataset

    data = PseudoDataset(data_x, rng.integers(0, 40, size), np.full((size, 100), 0.01, np.float32),
                         np.ones(size, bool), np.zeros(size, np.uint8))
    t0 = time.perf_counter()
    distil(data, cfg.learning, n_inputs=100, n_classes=100, seed=0)
    t_distil = time.perf_counter() - t0
    rows.append((f"one stage, T=10 ({cfg.schemes[-1]}, {args.world} world) (s)", f"{stage_s:.2f}",
                 f"distil() alone, {size} samples", f"{t_distil:.2f}", f"{stage_s / t_distil:.2f}"))

    full = ExperimentConfig()
    n_chain = len(full.students) * len(full.schemes) * len(full.t_values)
    mean_chain = float(np.mean(list(chain_t.values())))
    # prepare trains on views_per_class samples per class: scale it to the default world's 100
    prep_scale = WorldConfig.default().views_per_class / wcfg.views_per_class
    est = (len(full.students) * t_prep * prep_scale + n_chain * mean_chain) / full.workers
    rows.append((f"full default run, estimated from {args.world}-world units (s)", f"{est:,.0f}",
                 "aim (30 min)", "1,800", f"{est / 1800:.2f}"))

    if args.with_quick:
        t0 = time.perf_counter()
        run_experiment(ExperimentConfig.quick())
        tq = time.perf_counter() - t0
        q = ExperimentConfig.quick()
        units = len(q.students) + len(q.students) * len(q.schemes) * len(q.t_values)
        rows.append(("owdl experiment --quick, 2 workers (s)", f"{tq:.1f}", "aim (2 min)", "120",
                     f"{tq / 120:.2f}"))
        rows.append(("  (work units in --quick)", str(units), "", "", ""))

    _print(rows)
    print(f"(prepare one student: {t_prep:.1f} s; chain of {cfg.stages} stages per scheme: "
          + ", ".join(f"{k} {v:.1f} s" for k, v in chain_t.items()) + ")")


def _print(rows: list[tuple[str, str, str, str, str]]) -> None:
    head = ("measurement", "ours", "reference", "ref value", "ours/ref")
    w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w[i]) for i, h in enumerate(head)))
    print("  ".join("-" * x for x in w))
    for r in rows:
        print("  ".join(c.ljust(w[i]) if i in (0, 2) else c.rjust(w[i]) for i, c in enumerate(r)))


if __name__ == "__main__":
    main()
