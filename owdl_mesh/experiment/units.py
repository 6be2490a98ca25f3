"""The experiment's work units: preparing one student (its robots' initial models) and one
chain (a student through every stage with one scheme, T and liar).

A unit is a plain function of the configuration, a student and a work directory, so any
executor runs it the same way: in this process, in the local process pool, or as a Ray task
(:mod:`owdl_mesh.experiment.cluster`). :data:`WORLDS` is the world each process has open.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from owdl_mesh.experiment import scenario
from owdl_mesh.experiment.config import ExperimentConfig

if TYPE_CHECKING:
    from owdl_mesh.learning import Evaluation
    from owdl_mesh.world import World

__all__ = ["WORLDS", "world_of", "init_worker", "prepare", "chain"]

#: The world this process has open, by configuration (one at a time).
WORLDS: dict[str, World] = {}


def world_of(config: ExperimentConfig) -> World:
    """The world of ``config``, built or read once per process."""
    key = config.world.cache_key() + str(config.cache_dir)
    if key not in WORLDS:
        from owdl_mesh.world import load_world

        WORLDS.clear()
        WORLDS[key] = load_world(config.world, cache_dir=config.cache_dir, progress=False)
    return WORLDS[key]


def init_worker() -> None:
    """Set up a worker process: one torch thread (two workers on two cores)."""
    import torch

    torch.set_num_threads(1)  # two workers on two cores; more threads only contend


def _model_path(workdir: str, student: int, name: str) -> Path:
    return Path(workdir) / f"student-{student}" / f"{name}.pt"


def prepare(config: ExperimentConfig, student: int, workdir: str) -> dict[str, Any]:
    """Train ``student``'s robots (the student and its teachers) once, saving their models
    under ``workdir``, and, when the config asks, the supervised upper bound; returns the
    student's prepared record: its robots, test-set size and class groups, the stage-0
    floor, each teacher's top-1 on its own classes, the upper bound and the wall time."""
    from owdl_mesh.learning.reports import evaluate
    from owdl_mesh.localizers.mlp import MLPLocalizer

    t0 = time.monotonic()
    world = world_of(config)
    robots = scenario.robots_of(world, config, student)
    xt, ct = scenario.test_set(world, robots, scenario.eval_session(world, config))
    groups = scenario.stage_groups(robots)
    out: dict[str, Any] = {"student": student, "robots": [
        {"name": r.name, "session": r.session, "classes": list(r.classes)} for r in robots],
        "test_size": int(len(ct)), "groups": {str(k): list(v) for k, v in groups.items()}}
    for j, r in enumerate(robots):
        m = scenario.train_initial(world, config, r, config.init_route)
        m.save(_model_path(workdir, student, "student" if j == 0 else f"teacher-{j}"))
        if j == 0:
            ev = evaluate(m, xt, ct)
            out["floor"] = _eval_row(ev, groups)
        else:
            own = np.isin(ct, r.classes)
            out.setdefault("teacher_top1_own", []).append(
                float((m.predict(xt[own]) == ct[own]).mean()) if own.any() else None)
    if config.compare_routes:
        other = "gcn" if config.init_route == "supervised" else "supervised"
        m = scenario.train_initial(world, config, robots[0], other)
        out["routes"] = {config.init_route: out["floor"]["top1"],
                         other: float(evaluate(m, xt, ct).top1)}
    if config.upper_bound:
        x, c = scenario.all_real_data(world, robots)
        seed = int(np.random.SeedSequence([config.seed, 4, student]).generate_state(1)[0])
        ub = MLPLocalizer(x.shape[1], world.n_classes, config.learning.hidden, seed=seed)
        ub.train_supervised(x, c, config.supervised, seed=seed)
        out["upper"] = _eval_row(evaluate(ub, xt, ct), groups)
    out["wall_s"] = time.monotonic() - t0
    return out


def _eval_row(ev: Evaluation, groups: dict[int, tuple[int, ...]]) -> dict[str, Any]:
    row: dict[str, Any] = {"top1": float(ev.top1)}
    for g, classes in groups.items():
        row[f"acc_s{g}"] = ev.accuracy_on(classes)
    return row


def _audit(link: Any, student_ledger: Any) -> None:
    """Both ledgers of every transfer of a chain agree (what ``owdl audit --against`` checks)."""
    from owdl_mesh.errors import LedgerError
    from owdl_mesh.ledger import reconcile

    rec = reconcile(link.service.ledger, student_ledger, teacher_id=link.robot_id,
                    student_id=link.requester)
    if not rec.ok:
        raise LedgerError(f"ledgers of teacher {link.robot_id} and the student disagree: "
                              f"{rec.to_dict()}")


def chain(config: ExperimentConfig, student: int, scheme: str, t: int, workdir: str,
          lie: str = "") -> list[dict[str, Any]]:
    """Run ``student`` through every stage with ``scheme`` at ``T = t`` (teacher stage of
    ``lie`` lying, when given) from the models :func:`prepare` left in ``workdir``; returns one
    result row per stage. Every teacher's ledger is audited against the student's."""
    from owdl_mesh.learning.learner import ContinualLearner
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.transfer.budget import Budget

    world = world_of(config)
    robots = scenario.robots_of(world, config, student)
    xt, ct = scenario.test_set(world, robots, scenario.eval_session(world, config))
    groups = scenario.stage_groups(robots)
    # every chain keeps both sides' ledgers, as robots on the mesh would, and audits them
    ledger_dir = Path(workdir) / "ledgers" / f"student-{student}" / (
        f"{scheme}-T{t}" + (f"-{lie}" if lie else ""))
    shutil.rmtree(ledger_dir, ignore_errors=True)
    stack = contextlib.ExitStack()
    student_ledger = stack.enter_context(Ledger(ledger_dir / f"{robots[0].name}.db"))
    teachers, met = _teacher_links(config, world, robots, student, workdir, lie, stack=stack,
                                   ledger_dir=ledger_dir, student_ledger=student_ledger)
    seed = int(np.random.SeedSequence([config.seed, 5, student, t]).generate_state(1)[0]) % (2**31)
    learner = ContinualLearner(
        MLPLocalizer.load(_model_path(workdir, student, "student")), scheme,
        Budget(max_questions=config.questions, max_per_class=t, max_total=t * world.n_classes,
               wall_time_s=3600.0, think_time_s=3600.0, max_reply_bytes=1 << 30),
        config.learning.replace(seed=seed), codec=config.codec, evaluation=(xt, ct),
        own_views=scenario.own_views(world, robots[0]), trust=config.trust, ledger=student_ledger)
    # the honest robots' classes: the student's and every teacher's but the liar's stage
    liar_stage = config.liar_spec()[1] if lie else 0
    honest = sorted({c for j, r in enumerate(robots) if j != liar_stage for c in r.classes})
    with stack:
        reports = learner.run(teachers)
        for link in teachers:
            _audit(link, student_ledger)
    rows = []
    for rep in reports:
        # (rows keep the teacher's own stage number when the liar's stage is absent)
        row = {"student": student, "scheme": scheme, "T": t, "stage": met[rep.stage - 1],
               "teacher": rep.teacher,
               "ok": rep.ok, "error_code": rep.error_code, "error_message": rep.error_message,
               "bought": rep.bought,
               "self_replay": rep.self_replay, "train_size": rep.train_size,
               "reply_bytes": rep.reply_bytes, "params_bytes": rep.params_bytes,
               "questions_used": rep.questions_used,
               "wall_s": round(rep.wall_s, 3),
               **{f"{k}_s": round(v, 3) for k, v in rep.timings.items()},
               "verdict": None if rep.verdict is None else rep.verdict["verdict"],
               "trust_weight": None if rep.verdict is None else rep.verdict["weight"]}
        # Narrows the type (not a check): the learner has evaluation=(xt, ct), so every stage is evaluated.
        assert rep.evaluation is not None  # noqa: S101
        row.update(_eval_row(rep.evaluation, groups))
        if lie:
            row["liar"] = lie
            row["acc_honest"] = rep.evaluation.accuracy_on(honest)
        rows.append(row)
    return rows


def _teacher_links(config: ExperimentConfig, world: Any, robots: list[Any], student: int,
                   workdir: str, lie: str, *, stack: contextlib.ExitStack[Any], ledger_dir: Path,
                   student_ledger: Any) -> tuple[list[Any], list[int]]:
    """The in-memory teachers the student meets, each with its own ledger (entered on
    ``stack``), and the stage numbers they keep: the liar's stage made a liar (or a lazy
    teacher, or left out for ``absent``)."""
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.service import BudgetPolicy
    from owdl_mesh.service.local import LocalTeacher
    from owdl_mesh.transfer.budget import KINDS, Budget
    from owdl_mesh.transfer.record import TeacherModel

    t_max = max(config.t_values)
    teachers, met = [], []
    lie_stage = config.liar_spec()[1] if lie and lie != "honest" else 0
    for j, r in enumerate(robots[1:], start=1):
        if j == lie_stage and lie == "absent":
            continue  # the reference run: this student never meets that teacher
        mlp = MLPLocalizer.load(_model_path(workdir, student, f"teacher-{j}"))
        if j == lie_stage and lie == "lazy":
            mlp = scenario.lazy_teacher(world, config, r)
        loc, replay = scenario.teacher_localizer(mlp, world, config, r)
        claims = r.classes
        if j == lie_stage and lie not in ("lazy", "absent"):
            loc = scenario.lying_teacher(loc, config, robots, j, student, lie)
            if lie == "adaptive":  # it knows the checks: its card claims what it answers
                claims = tuple(sorted(set(r.classes) | set(scenario.liar_targets(robots, j))))
        met.append(j)
        richest = next(k for k in KINDS if k in loc.kinds)
        caps = Budget(max_questions=config.questions, max_per_class=t_max,
                      max_total=t_max * world.n_classes,
                      max_replay_per_class=config.replay_per_class if replay is not None else 0,
                      kind=richest, wall_time_s=3600.0, think_time_s=3600.0,
                      max_reply_bytes=1 << 30)
        teachers.append(LocalTeacher(r.name, TeacherModel(loc, replay), caps, k=world.k,
                                     classes=claims, codecs=(config.codec,),
                                     mods=[BudgetPolicy()],
                                     ledger=stack.enter_context(Ledger(ledger_dir / f"{r.name}.db")),
                                     requester=robots[0].name, student_ledger=student_ledger))
    return teachers, met
