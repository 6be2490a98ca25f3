"""``owdl peer student``: learn from teachers on the mesh (continual learning).

The student's life is :class:`~owdl_mesh.mesh.student_peer.StudentPeer`; this module turns
flags into it, says what each stage did (:func:`say_event`), serves the learned model with
``--serve`` (:class:`_Serving`) and prints the report.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from owdl_mesh.cli.peer_teacher import make_runner
from owdl_mesh.cli.peering import (
    close_session,
    common_arguments,
    leaves_no_empty_ledger,
    metrics_server,
    open_cli_session,
    ops_arguments,
    retries_argument,
    retry_policy,
    say,
    stop_event,
    wait_for_teachers,
)
from owdl_mesh.cli.questioner import load_named
from owdl_mesh.cli.safe_text import printable
from owdl_mesh.errors import ConfigError
from owdl_mesh.transfer.budget import DEFAULT_QUESTIONS

if TYPE_CHECKING:  # zenoh stays out of `owdl --help`
    from owdl_mesh.mesh import Discovery
    from owdl_mesh.mesh.student_peer import StudentPeer

__all__ = ["add_parser", "cmd_student", "say_event"]


def add_parser(roles: Any) -> None:
    """Add ``student`` to the ``peer`` roles."""
    from owdl_mesh.mesh.config import add_zenoh_arguments

    s = roles.add_parser("student", help="learn from teachers on the mesh (continual learning)")
    common_arguments(s)
    s.add_argument("--model", required=True, help="the stage-0 student model file (owdl MLP)")
    s.add_argument("--teachers", help="comma-separated teacher ids to pin, met in this order "
                   "(default: the discovered teachers chosen by their cards: most classes new "
                   "to the student first, teachers that add none skipped)")
    s.add_argument("--exclude", help="comma-separated teacher ids never to meet")
    s.add_argument("--max-teachers", type=int, metavar="N", help="meet at most N teachers")
    s.add_argument("--discover", type=int, default=1, metavar="N",
                   help="without --teachers: wait for at least N teachers")
    s.add_argument("--questioner", default="lookalike,entropy,rr",
                   help="questioners in order of preference (comma-separated built-in names, "
                   "files or module:attr); each teacher gets the first its card can serve")
    s.add_argument("--max-per-class", type=int, default=10, help="T: samples per class")
    s.add_argument("--max-questions", type=int, default=DEFAULT_QUESTIONS, help="T′: questions per transfer")
    s.add_argument("--codec", default="plain",
                   help="sample-set codecs in order of preference (comma-separated, e.g. "
                   "compact,plain); each teacher gets the first its card offers")
    s.add_argument("--test", help=".npz with x and cls to evaluate each stage on")
    s.add_argument("--views", help=".npz with x and cls: the student's own labelled views; they "
                                   "never leave the student, their view prior travels to questioners "
                                   "that declare a 'prior' parameter (lookalike)")
    s.add_argument("--checkpoints", help="also keep every stage's model as DIR/stage-<i>.pt")
    s.add_argument("--out", help="where the student's latest model is written after every stage "
                   "that learned (atomically; default <robot>.latest.pt); samples received "
                   "but not yet learned wait in OUT.inbox/, so a restart does not buy them again")
    s.add_argument("--no-save", action="store_true", help="keep nothing (no --out file)")
    s.add_argument("--serve", action="store_true",
                   help="after learning, serve the learned model as a teacher (same robot id, same "
                        "session; its card lists the learned classes and the model's lineage) until "
                        "SIGTERM/SIGINT: the next robot can learn from this one. With --follow: serve "
                        "from the start, and again (a new card) after every stage it learns")
    s.add_argument("--follow", action="store_true",
                   help="keep running: meet every teacher that appears later too (once per card), "
                        "resume from --out after a restart, stop on SIGTERM/SIGINT")
    s.add_argument("--epochs", type=int, default=None, help="distillation epochs (default: config)")
    s.add_argument("--hidden", type=int, default=None, help="student hidden width")
    s.add_argument("--timeout", type=float, default=30.0, help="seconds of slack per request")
    retries_argument(s)
    s.add_argument("--wait", type=float, default=60.0, help="seconds to wait for teachers")
    ops_arguments(s, per_requester=True)
    add_zenoh_arguments(s)
    s.set_defaults(func=leaves_no_empty_ledger(cmd_student))


def _codec_preferences(text: str) -> list[str]:
    """Parse ``--codec a,b``; every name must be a codec this installation can decode."""
    from owdl_mesh.transfer.samples import CODECS

    names = [c for c in text.split(",") if c]
    unknown = [c for c in names if c not in CODECS]
    if not names or unknown:
        raise ConfigError(f"--codec must list known sample-set codecs (known: "
                          f"{', '.join(sorted(CODECS))}; got {text!r})")
    return names


def say_event(ev: Any, T: int) -> None:
    """One line for a learner event worth telling an operator (the others are silent)."""
    d = ev.data
    if ev.name == "stage_start":
        say(f"[stage {ev.stage}] meeting {d['teacher']}: transfer, T={T}", event="stage_start",
            stage=ev.stage, teacher=d["teacher"])
    elif ev.name == "plan":
        say(f"[stage {ev.stage}] {d['teacher']} gets {d['questioner']} ({d['kind']} answers, "
            f"{d['codec']} codec)", event="plan", stage=ev.stage, teacher=d["teacher"])
    elif ev.name == "transfer_failed" and d.get("code") == "questioner.kind":
        say(f"[stage {ev.stage}]   no usable questioner: {d.get('message')}; the student is kept",
            event="transfer_failed", stage=ev.stage, code=d.get("code"))
    elif ev.name == "transfer_failed" and d.get("code") == "trust.feature_space":
        say(f"[stage {ev.stage}]   refused [trust.feature_space]: {d.get('message')}",
            event="transfer_failed", stage=ev.stage, code=d.get("code"))
    elif ev.name == "transfer" and d.get("from_inbox"):
        say(f"[stage {ev.stage}]   kept delivery: {d.get('samples')} samples received before the "
            f"last run ended; learned from kept samples, nothing bought", event="transfer",
            stage=ev.stage, transfer_id=d.get("transfer_id"))
    elif ev.name == "transfer":
        # a failure says why, as `owdl transfer` does (the questioner's exception and its
        # line, e.g. "raised NameError … remote:s9:16 in run")
        say(f"[stage {ev.stage}]   transfer: {d.get('samples')} samples, {d.get('questions_used')} "
            f"questions, {d.get('reply_bytes')} B"
            + ("" if d.get("ok") else f" FAILED [{d.get('error_code')}]: {d.get('error_message')}"),
            event="transfer", stage=ev.stage, transfer_id=d.get("transfer_id"),
            code=d.get("error_code"))
    elif ev.name == "judge":
        w = f" {d['weight']:.2f}" if d["verdict"] == "down-weight" else ""
        say(f"[stage {ev.stage}]   verdict on {d['teacher']}: {d['verdict']}{w} ({d['reason']})",
            event="judge", stage=ev.stage, teacher=d["teacher"])
    elif ev.name == "self_replay":
        say(f"[stage {ev.stage}]   self-replay: {d['samples']} samples of {d['classes']} "
            f"remembered classes", event="self_replay", stage=ev.stage)
    elif ev.name == "distil":
        losses = d.get("losses") or [float("nan")]
        say(f"[stage {ev.stage}]   distilled ({len(losses)} epochs, loss {losses[-1]:.3f})",
            event="distil", stage=ev.stage)
    elif ev.name == "evaluate" and d.get("top1") is not None:
        say(f"[stage {ev.stage}]   top-1 accuracy {d['top1']:.3f}", event="evaluate",
            stage=ev.stage)


def _student_metrics(args: argparse.Namespace) -> Any:
    """The student's Prometheus metrics with ``--metrics`` (``None`` without)."""
    if not args.metrics:
        return None
    from owdl_mesh.mesh.metrics import StudentMetrics

    return StudentMetrics(robot=args.robot, fleet=args.fleet)


def _student_model(args: argparse.Namespace) -> tuple[Any, Path | None]:
    """The model to start from (``--model``, or after a restart with ``--follow`` what
    ``--out`` holds) and where it is saved."""
    from owdl_mesh.localizers.mlp import MLPLocalizer

    if not Path(args.model).is_file():
        raise ConfigError(f"model file {args.model!r} does not exist")
    student = MLPLocalizer.load(args.model)
    out_path = None if args.no_save else Path(args.out or f"{args.robot}.latest.pt")
    if out_path is not None and out_path.resolve() == Path(args.model).resolve():
        raise ConfigError(f"--out {out_path} is the --model file; the student keeps its "
                          f"stage-0 model: pass another --out")
    if args.follow and out_path is not None and out_path.is_file():
        student = MLPLocalizer.load(out_path)  # what it learned before a restart
        done = student.meta.extra.get("stages", [])
        say(f"owdl: resuming from {out_path}: {len(done)} stage(s) learned "
            f"({', '.join(st['teacher'] for st in done) or 'none'})")
    return student, out_path


def _open_inbox(out_path: Path | None, ledger: Any, student: Any) -> Any:
    """The inbox beside ``--out`` (deliveries kept until the model that learned them is
    saved; a restart reuses them), with what an earlier run left there said."""
    from owdl_mesh.mesh.student_peer import learned_transfer_ids
    from owdl_mesh.service import Inbox

    if out_path is None:
        return None
    inbox = Inbox(Path(f"{out_path}.inbox"), ledger)
    forgotten = inbox.forget(learned_transfer_ids(student))
    if forgotten:
        say(f"owdl: inbox {inbox.path}: {forgotten} delivery(ies) already learned, dropped")
    kept = inbox.entries()  # unusable entries are moved aside here, each with its line
    if kept:
        owed = sum(r["receipt"] == "pending" for r in kept)
        say(f"owdl: inbox {inbox.path}: {len(kept)} delivery(ies) received but not learned "
            f"before the last run ended; a transfer of the same purchase (teacher, card, "
            f"questioner, budget) learns from them instead of buying again"
            + (f"; {owed} receipt(s) still owed are sent when their teacher is met"
               if owed else ""))
    return inbox


def _learner(args: argparse.Namespace, student: Any, candidates: list[Any], ledger: Any,
             metrics: Any) -> tuple[Any, list[str]]:
    """The continual-learning manager ``args`` describe (budget, config, test set, views),
    and the lines that tell the operator what it learns with (said once the teachers are
    known, after the waiting lines)."""
    import numpy as np

    from owdl_mesh.cli.model import load_views
    from owdl_mesh.learning import ContinualLearner, LearningConfig
    from owdl_mesh.transfer.budget import Budget

    notes: list[str] = []
    evaluation = None
    if args.test:
        with np.load(args.test) as z:
            evaluation = (z["x"].astype(np.float32), z["cls"].astype(np.int64))
    else:
        notes.append("owdl: no --test set: stages are not evaluated (give --test FILE.npz "
                     "with x, cls)")
    own_views = load_views(args.views, student.n_inputs) if args.views else None
    if any("prior" in c.params for c in candidates):
        notes.insert(0, f"owdl: view prior from {len(own_views[1])} own views in {args.views}"
                     if own_views is not None else
                     "owdl: no --views: questioners that take a view prior (lookalike) use the "
                     "built-in rank prior and a uniform place affinity")
    overrides: dict[str, Any] = {"hidden": args.hidden if args.hidden is not None else student.hidden}
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    budget = Budget(max_questions=args.max_questions, max_per_class=args.max_per_class,
                    max_total=args.max_per_class * student.n_classes,
                    wall_time_s=600.0, think_time_s=300.0)

    def progress(ev: Any) -> None:
        if metrics is not None:
            metrics.on_event(ev)
        say_event(ev, args.max_per_class)

    learner = ContinualLearner(student, candidates, budget, LearningConfig(**overrides),
                               codec=_codec_preferences(args.codec), evaluation=evaluation,
                               checkpoint_dir=args.checkpoints, on_event=progress,
                               own_views=own_views, ledger=ledger)
    return learner, notes


def cmd_student(args: argparse.Namespace) -> int:
    """``owdl peer student``: learn from the fleet's teachers, one stage per teacher met
    (pinned by ``--teachers`` or chosen by their cards), saving the model after each stage;
    with ``--follow`` keep meeting teachers until SIGINT/SIGTERM, with ``--serve`` teach what
    it has learnt as a teacher itself.

    Returns the status of the final report (0 when every stage was saved).
    """
    from owdl_mesh.cli.logs import configure
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.mesh import Discovery, ZenohOptions
    from owdl_mesh.mesh.student_peer import StudentPeer

    configure(args.log_format, robot=args.robot, fleet=args.fleet)
    candidates = [load_named(q) for q in args.questioner.split(",") if q]
    if not candidates:
        raise ConfigError("--questioner needs at least one questioner")
    _codec_preferences(args.codec)
    metrics = _student_metrics(args)
    student, out_path = _student_model(args)
    stop = stop_event() if args.follow else None
    serve_stop = stop_event() if args.serve and not args.follow else None
    ledger = Ledger(args.ledger or f"{args.robot}.ledger.db")
    inbox = _open_inbox(out_path, ledger, student)
    session = open_cli_session(ZenohOptions.from_args(args))
    serving: _Serving | None = None
    server = None
    try:
        if metrics is not None:
            server = metrics_server(args, metrics.registry)
        learner, notes = _learner(args, student, candidates, ledger, metrics)
        peer = StudentPeer(session, args.fleet, args.robot, learner, ledger=ledger,
                           candidates=candidates, inbox=inbox, out=out_path,
                           retry=retry_policy(args), timeout=args.timeout,
                           max_teachers=args.max_teachers, say=say)
        with Discovery(session, args.fleet) as disc:
            excluded = {t for t in (args.exclude or "").split(",") if t} | {args.robot}
            links = peer.links(_meeting_order(args, disc, peer, excluded))
            for line in notes:
                say(line)
            stage0 = learner.evaluate(student)
            if stop is None:
                reports = peer.meet(links)
                if serve_stop is not None:
                    _report_student(args, stage0, reports, peer.saved, peer.unsaved)
                    serving = _Serving(session, args, ledger, metrics, server)
                    serving.serve(learner.student)
                    serve_stop.wait()
                    return 0
            else:
                on_learned = None
                if args.serve:  # teach what it knows now, and again after every stage it learns
                    serving = _Serving(session, args, ledger, metrics, server)
                    serving.serve(learner.student)

                    def on_learned() -> None:
                        assert serving is not None  # noqa: S101 - narrows for mypy; set just above
                        serving.serve(learner.student)

                reports = peer.follow(links, disc, excluded, stop, on_learned=on_learned)
    finally:
        if serving is not None:
            serving.close()
        if server is not None:
            server.close()
        close_session(session)
        ledger.close()
    return _report_student(args, stage0, reports, peer.saved, peer.unsaved)


def _meeting_order(args: argparse.Namespace, disc: Discovery, peer: StudentPeer,
                   excluded: set[str]) -> list[str]:
    """The teachers to meet, in order: ``--teachers`` as pinned (waiting up to ``--wait``
    for each), else the ones alive now (or the first ``--discover`` seen) minus
    ``excluded``, in the order :meth:`StudentPeer.choose` gives."""
    if args.teachers:
        order = [t for t in args.teachers.split(",") if t]
        wait_for_teachers(disc, args.fleet, args.wait, order)
        say(f"owdl: student {args.robot} meets the pinned teachers {', '.join(order)}")
        return order
    alive = sorted((wait_for_teachers(disc, args.fleet, args.wait, count=args.discover)
                    if args.discover > 0 else disc.alive) - excluded)
    return peer.choose(alive, follow=args.follow)


class _Serving:
    """``--serve``: the student teaches its latest model as teacher ``args.robot``.

    :meth:`serve` (re)starts the teacher on a model: the old one is withdrawn (token,
    queryables; what waits is answered busy) and the new one declared, so its card — the
    learned classes and the model's lineage — gets a new digest and followers see it
    again. Sandboxed questioners, default caps; the ledger gains teacher rows. The learner
    replaces its student on every stage (never changes it in place), so the served model
    stays as it was served.
    """

    def __init__(self, session: Any, args: argparse.Namespace, ledger: Any,
                 student_metrics: Any = None, server: Any = None) -> None:
        from owdl_mesh.mesh.heap import tune_heap

        self.session, self.args, self.ledger = session, args, ledger
        self.metrics = None
        self.metrics_address = None if server is None else server.address
        if student_metrics is not None:  # its teacher metrics beside the student's, one endpoint
            from owdl_mesh.mesh.metrics import TeacherMetrics

            self.metrics = TeacherMetrics(robot=args.robot, fleet=args.fleet,
                                          per_requester=args.metrics_per_requester,
                                          registry=student_metrics.registry)
        tune_heap()  # it serves for as long as the student runs
        self.runner = make_runner(False)
        self.peer: Any = None
        self.served = 0

    def serve(self, model: Any) -> None:
        from owdl_mesh.mesh import BudgetPolicy, TeacherPeer
        from owdl_mesh.transfer.budget import Budget
        from owdl_mesh.transfer.record import TeacherModel

        args = self.args
        if self.peer is not None:
            self.peer.close()
            self.peer = None
        peer = TeacherPeer(self.session, fleet=args.fleet, robot_id=args.robot,
                           model=TeacherModel(model), caps=Budget(), runner=self.runner,
                           classes=model.meta.classes, middlewares=[BudgetPolicy()],
                           ledger=self.ledger,
                           # the id was checked at the first start; a re-serve replaces our own token
                           alive_check_s=2.0 if self.served == 0 else 0.0, observer=self.metrics,
                           metrics_address=self.metrics_address)
        if self.metrics is not None:
            self.metrics.watch(peer)
        self.peer = peer.start()
        self.served += 1
        say(f"owdl: student {args.robot} {'now' if self.served == 1 else 'again'} teaches "
             f"{len(model.meta.classes)} classes as owdl/{args.fleet}/{args.robot}/* (card "
             f"{peer.card.digest()[:12]}; lineage: {' → '.join(model.meta.lineage)}; Ctrl-C to stop)")

    def close(self) -> None:
        try:
            if self.peer is not None:
                say(f"owdl: teacher {self.args.robot} stopping ({self.peer.stats})")
                self.peer.close()
        finally:
            self.runner.close()


def _report_student(args: argparse.Namespace, stage0: Any, reports: list[Any],
                    saved: dict[int, str], unsaved: dict[int, str] | None = None) -> int:
    """Print what the student did (text or json) and the exit code it earns."""
    out = {"robot": args.robot, "questioner": args.questioner, "T": args.max_per_class,
           "questioners": [r.questioner for r in reports],
           "codecs": [r.codec for r in reports],
           "stage0": None if stage0 is None else stage0.top1,
           "stages": [{"stage": r.stage, "teacher": r.teacher, "ok": r.ok,
                       "error_code": r.error_code, "top1": None if r.evaluation is None else r.evaluation.top1,
                       "error_message": r.error_message,
                       "bought": 0 if r.transfer.get("from_inbox") else r.bought,
                       "learned_from_kept": r.bought if r.transfer.get("from_inbox") else 0,
                       "self_replay": r.self_replay,
                       "questions": r.questions_used, "bytes": r.reply_bytes,
                       "checkpoint": r.checkpoint, "model": saved.get(r.stage),
                       "wall_s": round(r.wall_s, 3), "verdict": r.verdict,
                       "ledger_error": r.ledger_error,
                       "save_error": (unsaved or {}).get(r.stage)} for r in reports]}
    if args.format == "json":
        print(json.dumps(out))
    else:
        def acc(v: float | None) -> str:
            return "not evaluated (no --test)" if v is None else f"{v:.3f}"

        print(f"stage 0 (own data): top-1 {acc(out['stage0'])}")
        for st in out["stages"]:
            kept = f", model → {st['model']}" if st["model"] else ", student kept"
            v = st["verdict"]
            judged = "" if v is None else f", verdict {v['verdict']}" + (
                f" {v['weight']:.2f}" if v["verdict"] == "down-weight" else "")
            got = (f"learned from {st['learned_from_kept']} kept samples; nothing bought"
                   if st["learned_from_kept"] else f"{st['bought']} samples bought, {st['bytes']} B")
            print(printable(f"stage {st['stage']} ({st['teacher']}): "
                            f"{'ok' if st['ok'] else st['error_code']}, top-1 {acc(st['top1'])}, "
                            f"{got}{judged}{kept}"))
            if not st["ok"] and st["error_message"]:
                print(printable("  " + st["error_message"].replace("\n", "\n  ")))
    unrecorded = [st for st in out["stages"] if st["ledger_error"]]
    for st in unrecorded:
        say(f"owdl: error [ledger]: stage {st['stage']} ({st['teacher']}) is not in the "
             f"student's ledger: {st['ledger_error']}")
    # meeting teachers and learning from none of them is a failed command (a student that
    # moved on past a refusing teacher and learned from the next one is not), unless
    # following: teachers come and go there, and it ends on a signal
    stages = out["stages"]
    nothing = bool(stages) and not args.follow and not any(st["ok"] for st in stages)
    if nothing:
        codes = ", ".join(f"{st['teacher']}: {st['error_code']}" for st in stages)
        say(printable(f"owdl: error [{stages[-1]['error_code']}]: the student learned from none "
                       f"of the {len(stages)} teacher(s) it met ({codes}); it was kept unchanged"))
    return 2 if unrecorded or nothing or unsaved else 0
