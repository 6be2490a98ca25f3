"""What a teacher pays per transfer, against T′ (the questions a questioner may ask).

A teacher spends CPU on two things while it serves a transfer: its own process (the
localize model answering every question, the record, the checks) and the questioner's
sandbox child (the program drawing questions and choosing its selection). This benchmark
runs the default ``lookalike`` transfer, with the student's real view prior, against a
real teacher of the chosen world (student 0's teacher 1, trained as ``owdl experiment``
trains it) through the real sandbox (``SandboxRunner``, a fresh child per transfer), and
prints per T′:

- teacher-process CPU (``time.process_time`` of this process over the transfer: every
  thread, the model's included);
- sandbox-child CPU (``RUSAGE_CHILDREN`` user + system, the child reaped at the end of the
  run, its start-up included);
- the wall time of the transfer and the questions the program actually asked;

against the T′ = 10,000 row of the same run (the default before issue 22), with the ratio,
of the total and of the total less the child's start-up. The start-up is measured alone (a
program that asks nothing): a fresh child pays it whatever T′ is, and a warm
:class:`~owdl_mesh.sandbox.pool.SandboxPool` pays it ahead of the request instead.

Run: ``.venv/bin/python benchmarks/bench_questions.py [--world quick|default] [--t 1] [--repeat 3]``.
Torch uses one thread, like a teacher beside the experiment's workers.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import time

import torch

from owdl_mesh.sandbox.reaper import REAPER

EMPTY = '''"""Benchmark questioner: asks nothing, selects nothing (the sandbox's fixed cost)."""
NAME = "empty"
ACCEPTS = ("probs",)


def run(teacher, rng):
    return {"history": []}
'''


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _one(teacher, program, budget, params) -> tuple[float, float, float, int]:
    c0, p0, w0 = _children_cpu(), time.process_time(), time.perf_counter()
    res = teacher.transfer(program, budget, seed=0, params=params)
    wall = time.perf_counter() - w0
    host = time.process_time() - p0
    if not res.ok:
        raise SystemExit(f"transfer failed: {res.error_code} {res.error_message}")
    # a child killed without waiting is reaped off the transfer's path, by the sandbox's
    # reaper: its CPU reaches RUSAGE_CHILDREN only then
    REAPER.drain(10.0)
    child = _children_cpu() - c0
    return host, child, wall, int(res.questions_used)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", choices=("quick", "default"), default="quick",
                    help="world whose robots serve (default quick; 'default' needs it built)")
    ap.add_argument("--t", type=int, default=1, help="T: samples per class bought (default 1)")
    ap.add_argument("--questions", default="500,1000,2000,5000,10000", help="T′ values")
    ap.add_argument("--repeat", type=int, default=3, help="transfers per T′ (median reported)")
    a = ap.parse_args()
    torch.set_num_threads(1)

    from owdl_mesh.experiment import ExperimentConfig, scenario
    from owdl_mesh.learning.prior import ViewPrior
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.service import LocalTeacher
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
    from owdl_mesh.transfer.record import TeacherModel
    from owdl_mesh.world import WorldConfig, load_world

    cfg = ExperimentConfig(world=WorldConfig.quick() if a.world == "quick" else WorldConfig.default())
    world = load_world(cfg.world, progress=False)
    robots = scenario.robots_of(world, cfg, 0)
    mlp = scenario.train_initial(world, cfg, robots[1], "supervised")
    loc, replay = scenario.teacher_localizer(mlp, world, cfg, robots[1])
    prior = ViewPrior.from_views(*scenario.own_views(world, robots[0]), k=world.k).encode()
    qs = [int(v) for v in a.questions.split(",")]
    caps = Budget(max_questions=max(qs), max_per_class=max(a.t, 1), max_total=100 * world.n_classes,
                  wall_time_s=600.0, think_time_s=600.0, max_reply_bytes=1 << 30)
    teacher = LocalTeacher(robots[1].name, TeacherModel(loc, replay), caps, k=world.k,
                           classes=robots[1].classes, runner=SandboxRunner())
    program = load_questioner("lookalike")
    empty = QuestionerProgram.from_source(EMPTY, origin="<bench>")
    fixed = [_one(teacher, empty, Budget(max_questions=1, max_per_class=1, max_total=1,
                                         wall_time_s=60.0, think_time_s=60.0), None)
             for _ in range(a.repeat)]
    results: dict[int, list[tuple[float, float, float, int]]] = {}
    for q in qs:
        budget = Budget(max_questions=q, max_per_class=a.t, max_total=a.t * world.n_classes,
                        wall_time_s=600.0, think_time_s=600.0, max_reply_bytes=1 << 30)
        results[q] = [_one(teacher, program, budget, {"prior": prior}) for _ in range(a.repeat)]

    def med(rows: list[tuple[float, float, float, int]], i: int) -> float:
        return statistics.median(r[i] for r in rows)

    ref_q = 10_000 if 10_000 in results else max(results)
    start = med(fixed, 0) + med(fixed, 1)
    ref = med(results[ref_q], 0) + med(results[ref_q], 1)
    print(f"# bench_questions: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"1 torch thread, load avg {os.getloadavg()[0]:.1f}; {a.world} world, student 0's teacher 1 "
          f"({robots[1].name}), lookalike with the student's prior, T = {a.t}, SandboxRunner (a fresh "
          f"child per transfer), median of {a.repeat}")
    print(f"{'T′':>7}  {'asked':>6}  {'teacher CPU s':>13}  {'sandbox CPU s':>13}  {'total CPU s':>11}"
          f"  {'− start-up':>10}  {'wall s':>7}  {f'total vs {ref_q:,}':>14}  {'− start-up vs':>13}")
    for q, rows in results.items():
        host, child = med(rows, 0), med(rows, 1)
        print(f"{q:>7,}  {med(rows, 3):>6,.0f}  {host:>13.3f}  {child:>13.3f}  {host + child:>11.3f}"
              f"  {host + child - start:>10.3f}  {med(rows, 2):>7.3f}  {(host + child) / ref:>13.2f}×"
              f"  {(host + child - start) / (ref - start):>12.2f}×")
    print(f"{'(empty)':>7}  {0:>6}  {med(fixed, 0):>13.3f}  {med(fixed, 1):>13.3f}  {start:>11.3f}"
          f"  {0.0:>10.3f}  {med(fixed, 2):>7.3f}  {start / ref:>13.2f}×   (a program that asks "
          f"nothing: the fresh child's start-up, paid whatever T′ is)")

if __name__ == "__main__":
    main()
