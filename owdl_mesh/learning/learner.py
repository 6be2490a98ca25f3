"""The continual-learning student (DESIGN.md §4): one loop, small hooks.

:class:`ContinualLearner` meets teachers one after another. Each stage builds a new student
from a pseudo-dataset made of what the teacher sold (costly, counted) and what the
previous student remembers (free, local), so knowledge accumulates without the student
ever seeing real data of a foreign place. The learner only knows teachers as
:class:`~owdl_mesh.transfer.link.TeacherLink` — in memory here, over Zenoh in the mesh.

Every hook takes arguments and returns values; none mutate shared state except
:meth:`ContinualLearner.run`/``stage``, which replace ``self.student`` on success only.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from owdl_mesh.errors import FeatureSpaceMismatch, LearningError, LedgerError, OwdlError, TeacherRefused
from owdl_mesh.learning.config import LearningConfig
from owdl_mesh.learning.kd import ORIGIN_SELF, ORIGIN_TEACHER, Anchor, PseudoDataset, balance, distil
from owdl_mesh.learning.prior import ViewPrior
from owdl_mesh.learning.rejudge import keep_stage
from owdl_mesh.learning.trust import TrustConfig, Verdict, judge
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.localizers.model_file import ModelMeta
from owdl_mesh.service.client import new_transfer_id
from owdl_mesh.service.local import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card, TeacherLink, choose_questioner, pick_kind, refusal
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

log = logging.getLogger("owdl_mesh.learning")

__all__ = ["ContinualLearner", "LearnerEvent", "StageReport", "Evaluation", "Plan", "EVENTS"]

#: Event names emitted by :class:`ContinualLearner`, in loop order.
EVENTS: tuple[str, ...] = ("stage_start", "plan", "transfer", "judge", "self_replay", "balance",
                           "distil", "evaluate", "checkpoint", "stage_end")


@dataclass(frozen=True)
class Plan:
    """How the learner will meet one teacher: the questioner, its answer kind, the codec."""

    program: QuestionerProgram
    kind: str
    codec: str



@dataclass(frozen=True)
class LearnerEvent:
    """A progress event: ``name`` (one of :data:`EVENTS` or ``transfer_failed``), the stage, details."""

    name: str
    stage: int
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Evaluation:
    """Top-1 accuracy on a labelled set, with per-class counts for any class grouping."""

    top1: float
    n: int
    correct: dict[int, int]
    total: dict[int, int]

    def accuracy_on(self, classes: Sequence[int]) -> float | None:
        """Sample-weighted accuracy over the test rows of ``classes`` (None if it has none)."""
        tot = sum(self.total.get(int(c), 0) for c in classes)
        if tot == 0:
            return None
        return sum(self.correct.get(int(c), 0) for c in classes) / tot

    def to_dict(self) -> dict[str, Any]:
        return {"top1": self.top1, "n": self.n,
                "per_class": {str(c): [self.correct[c], self.total[c]] for c in sorted(self.total)}}


@dataclass
class StageReport:
    """What one stage did. ``ok`` false: the transfer failed and the student was kept."""

    stage: int
    teacher: str
    ok: bool
    transfer: dict[str, Any]
    error_code: str | None = None
    error_message: str | None = None
    bought: int = 0
    self_replay: int = 0
    train_size: int = 0
    classes: tuple[int, ...] = ()
    evaluation: Evaluation | None = None
    checkpoint: str | None = None
    losses: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    #: Size of the questioner parameters sent with the request (msgpack, as on the wire;
    #: the view prior of ``lookalike`` is most of it), bytes.
    params_bytes: int = 0
    #: The questioner and codec :meth:`ContinualLearner.plan` chose for this teacher
    #: (``None`` when no questioner fitted its card).
    questioner: str | None = None
    codec: str | None = None
    #: Why the student's ledger has no row for this stage's transfer (``None``: recorded);
    #: see :func:`owdl_mesh.service.client.run_transfer`.
    ledger_error: str | None = None
    #: The trust checks' verdict on the bought samples (:meth:`Verdict.to_dict`; ``None``:
    #: nothing was bought, so nothing was judged).
    verdict: dict[str, Any] | None = None

    @property
    def reply_bytes(self) -> int:
        return int(self.transfer.get("reply_bytes", 0))

    @property
    def questions_used(self) -> int:
        return int(self.transfer.get("questions_used", 0))


class ContinualLearner:
    """A student that learns from a sequence of teachers.

    Parameters
    ----------
    student:
        The current (stage-0) model; it knows ``student.meta.classes``.
    questioner:
        The scheme used with every teacher (a program or a reference for
        :func:`~owdl_mesh.transfer.questioner.load_questioner`), or several in preference
        order: each teacher then gets the first whose ``ACCEPTS`` (and replay need) its
        card meets (:meth:`plan`).
    budget:
        What the student asks for: ``max_per_class`` is T (KT cost per class),
        ``max_questions`` T′. The answer kind is picked per teacher
        (:func:`~owdl_mesh.transfer.link.pick_kind`); a program that uses replay gets
        ``max_replay_per_class = max_per_class`` if the budget asks for none.
    config:
        KD and self-replay settings.
    params:
        Parameters for the questioner (its ``PARAMS``).
    codec:
        Sample-set codec asked of the teacher, or several in preference order: each
        teacher gets the first its card offers (else ``plain``, which every teacher has).
    evaluation:
        ``(x, cls)`` test set evaluated after every stage (None: skip).
    checkpoint_dir:
        Where each stage's student is written atomically (None: no checkpoints).
    on_event:
        Called with a :class:`LearnerEvent` at every step (progress bars, logs, tests).
    prior:
        The student's :class:`~owdl_mesh.learning.prior.ViewPrior` (from its own views).
        A questioner that declares a ``prior`` parameter (``lookalike``) gets it encoded
        there — for the teachers and for self-replay — unless ``params`` sets one. The
        encoded text travels with every transfer request. Default: measured on
        ``own_views`` when they are given.
    own_views:
        The student's own labelled real views ``(x (n, N), cls (n,))``; used for the
        default ``prior``, as the reference of the trust checks and, with
        ``config.self_replay_own_views``, for self-replay of its own places. They never
        leave the student.
    trust:
        Thresholds of the trust checks run on every transfer's samples before they are
        learned (:mod:`owdl_mesh.learning.trust`; default on).
    ledger:
        The student's ledger: each judged transfer's verdict and evidence is appended there
        as a follow-up of its ``delivered`` row (the row the link wrote).
    """

    def __init__(self, student: MLPLocalizer,
                 questioner: QuestionerProgram | str | Sequence[QuestionerProgram | str],
                 budget: Budget, config: LearningConfig | None = None, *,
                 params: dict[str, Any] | None = None, codec: str | Sequence[str] = "plain",
                 evaluation: tuple[np.ndarray, np.ndarray] | None = None,
                 checkpoint_dir: str | Path | None = None,
                 on_event: Callable[[LearnerEvent], None] | None = None,
                 prior: ViewPrior | None = None,
                 own_views: tuple[np.ndarray, np.ndarray] | None = None,
                 trust: TrustConfig | None = None, ledger: Ledger | None = None) -> None:
        self.student = student
        self.trust = trust or TrustConfig()
        self.ledger = ledger
        #: The student's own places (its stage-0 classes): ``avoid_own_classes``,
        #: ``own_view_anchor`` and ``own_class_weight`` are about these.
        self.own_classes: tuple[int, ...] = tuple(int(c) for c in student.meta.classes)
        refs = [questioner] if isinstance(questioner, (str, QuestionerProgram)) else list(questioner)
        if not refs:
            raise LearningError("the learner needs at least one questioner")
        self.questioners: tuple[QuestionerProgram, ...] = tuple(load_questioner(q) for q in refs)
        self.program = self.questioners[0]
        self.codecs: tuple[str, ...] = (codec,) if isinstance(codec, str) else tuple(codec)
        if not self.codecs:
            raise LearningError("the learner needs at least one codec")
        self.codec = self.codecs[0]
        if own_views is not None:
            ox = np.ascontiguousarray(own_views[0], np.float32)
            oc = np.asarray(own_views[1], np.int64).reshape(-1)
            if ox.ndim != 2 or ox.shape != (oc.size, student.n_inputs):
                raise LearningError(f"own_views must be (n, {student.n_inputs}) views and n labels "
                                    f"(got {ox.shape} and {oc.shape})")
            own_views = (ox, oc)
            if prior is None:  # k of the k-hot views, read off the views themselves
                k = max(1, int(np.count_nonzero(ox, axis=1).max())) if ox.size else 1
                prior = ViewPrior.from_views(ox, oc, k)
        self.own_views = own_views
        self.prior = prior
        self.budget = budget
        self.config = config or LearningConfig()
        self.params = dict(params or {})
        self.evaluation = evaluation
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.on_event = on_event
        self.self_replay_program = load_questioner(self.config.self_replay_questioner)
        self.reports: list[StageReport] = []
        self._prior_text: str | None = None

    def params_for(self, program: QuestionerProgram, given: dict[str, Any] | None = None) -> dict[str, Any]:
        """The parameters sent with ``program``: ``given``, plus the encoded view prior when
        the program declares a ``prior`` parameter that ``given`` leaves unset, and (with
        ``config.avoid_own_classes``) the student's own class ids as ``avoid``."""
        out = dict(given or {})
        if self.prior is not None and "prior" in program.params and "prior" not in out:
            if self._prior_text is None:
                self._prior_text = self.prior.encode()
            out["prior"] = self._prior_text
        if self.config.avoid_own_classes and "avoid" in program.params and "avoid" not in out:
            out["avoid"] = ",".join(str(c) for c in self.own_classes)
        return out

    def _emit(self, name: str, stage: int, **data: Any) -> None:
        if self.on_event is not None:
            self.on_event(LearnerEvent(name, stage, data))

    def _seeds(self, stage: int) -> list[int]:
        return [int(s) for s in np.random.SeedSequence([self.config.seed, stage]).generate_state(4)]

    # -- the loop ---------------------------------------------------------------------------
    def run(self, teachers: Sequence[TeacherLink]) -> list[StageReport]:
        """Meet ``teachers`` in order (stage i = 1, 2, … meets ``teachers[i-1]``).

        Call tree of one stage (:meth:`stage`)::

            stage(teacher, i)
            ├── plan(card)                            → Plan            (feature space, questioner, kind, codec)
            ├── transfer_from(teacher, seed, plan)    → TransferResult  (T per class, counted)
            │     └── on failure: evaluate, keep the student, report ok=False, next stage
            ├── judge(teacher, result)                → Verdict         (trust checks; ledgered)
            │     └── refuse: paid for, not learned: keep the student, report ok=False
            ├── self_replay(previous, classes, seed)  → SampleSet       (free: rr on the old student)
            ├── PseudoDataset.from_samples ×2 → concat
            ├── balance(data, seed)                   → PseudoDataset   (oversample rare classes)
            ├── anchor(previous, classes)             → Anchor | None   (own views; off by default)
            ├── distil(data, seed, anchor)            → new MLPLocalizer (Hinton KD)
            ├── evaluate(student)                     → Evaluation
            └── checkpoint(student, i)                → path            (atomic)

        Returns one :class:`StageReport` per teacher (also kept in ``self.reports``).
        """
        out = []
        for i, teacher in enumerate(teachers, start=1):
            out.append(self.stage(teacher, i))
        return out

    def stage(self, teacher: TeacherLink, stage: int) -> StageReport:
        """One stage against one teacher (see :meth:`run`)."""
        t0 = time.monotonic()
        s_transfer, s_self, s_balance, s_distil = self._seeds(stage)
        self._emit("stage_start", stage, teacher=teacher.robot_id)
        try:
            plan = self.plan(teacher.card())
        except OwdlError as exc:  # another feature space, no questioner fits, no card
            result = refusal(self.program, self.budget, exc)
            self._emit("transfer", stage, **result.summary())
            if isinstance(exc, FeatureSpaceMismatch):
                self._record_refusal(teacher, result, exc)
            return self._failed(stage, teacher, result, result.error_code, result.error_message, t0)
        self._emit("plan", stage, teacher=teacher.robot_id, questioner=plan.program.name,
                   kind=plan.kind, codec=plan.codec)
        result = self.transfer_from(teacher, seed=s_transfer, plan=plan)
        self._emit("transfer", stage, **result.summary())
        if not result.ok or result.samples is None:
            return self._failed(stage, teacher, result, result.error_code, result.error_message, t0,
                                plan)
        bought = result.samples
        verdict = self.judge(teacher, result)
        self._emit("judge", stage, teacher=teacher.robot_id, **verdict.to_dict())
        self._record_verdict(result, verdict)
        if self.checkpoint_dir is not None:  # kept for re-judging (owdl_mesh.learning.rejudge)
            try:
                keep_stage(self.checkpoint_dir, stage, teacher.card(), result, verdict.verdict)
            except OSError as exc:  # the stage still counts; only its re-judging is lost
                log.warning("stage %d (%s): its samples could not be kept in %s for re-judging: "
                            "%s", stage, teacher.robot_id, self.checkpoint_dir, exc)
        if verdict.refused:
            self.student.meta = self.record_stage(self.student.meta, stage, teacher, plan, result,
                                              verdict)
            return self._failed(stage, teacher, result, TeacherRefused.code,
                                f"teacher {teacher.robot_id} refused by the trust checks: "
                                f"{verdict.reason}", t0, plan, verdict)
        try:
            new, data, remembered, losses, ev, path = self._learn(
                teacher, stage, result, (s_self, s_balance, s_distil), plan, verdict)
        except LearningError as exc:  # nothing to distil / diverged: keep the student
            return self._failed(stage, teacher, result, exc.code, str(exc), t0, plan, verdict)
        self.student = new
        report = StageReport(stage, teacher.robot_id, True, result.summary(), bought=len(bought),
                             self_replay=len(remembered), train_size=len(data), classes=data.classes,
                             evaluation=ev, checkpoint=None if path is None else str(path),
                             losses=losses, wall_s=time.monotonic() - t0,
                             params_bytes=int(result.params_bytes),
                             questioner=plan.program.name, codec=plan.codec,
                             ledger_error=result.ledger_error,
                             verdict=verdict.to_dict())
        self.reports.append(report)
        self._emit("stage_end", stage, ok=True, verdict=verdict.verdict)
        return report

    def _record_refusal(self, teacher: TeacherLink, result: TransferResult,
                        exc: FeatureSpaceMismatch) -> None:
        """A student-only error row for a teacher refused before any question (its id is
        fresh: the teacher never saw a request)."""
        if self.ledger is None:
            return
        tid = new_transfer_id()
        result.transfer_id = tid
        client = getattr(teacher, "client", None)  # a Zenoh link's client knows the requester
        me = (getattr(teacher, "requester", None) or getattr(client, "requester", None)
              or self.ledger.robot_id or "student")
        try:
            self.ledger.append(LedgerEntry.from_result(
                result, role="student", transfer_id=tid, robot_id=me, teacher_id=teacher.robot_id,
                student_id=me, requested=self.budget, feature_space=exc.detail.get("teacher")))
        except LedgerError as err:
            result.ledger_error = str(err)

    def _record_verdict(self, result: TransferResult, verdict: Verdict) -> None:
        """Append the verdict to the student's ledger as a follow-up of its delivered row."""
        tid = result.transfer_id
        if self.ledger is None or not isinstance(tid, str):
            return
        try:
            row = self.ledger.state(tid, "student")
            if row is None or not row.delivered:
                result.ledger_error = result.ledger_error or (f"no delivered row of transfer {tid} "
                                                        f"to judge")
                return
            self.ledger.append(row.judged(verdict.verdict, {**verdict.evidence,
                                                            "weight": round(verdict.weight, 4),
                                                            "reason": verdict.reason}))
        except LedgerError as exc:  # the verdict still holds; the caller reports the ledger
            result.ledger_error = result.ledger_error or (str(exc))

    def _failed(self, stage: int, teacher: TeacherLink, result: TransferResult, code: str | None,
                message: str | None, t0: float, plan: Plan | None = None,
                verdict: Verdict | None = None) -> StageReport:
        """Report a stage that changed nothing: the previous student stays and is evaluated."""
        self._emit("transfer_failed", stage, code=code, message=message)
        report = StageReport(stage, teacher.robot_id, False, result.summary(), error_code=code,
                             error_message=message,
                             bought=len(result.samples) if result.samples is not None else 0,
                             classes=tuple(self.student.meta.classes), evaluation=self.evaluate(self.student),
                             wall_s=time.monotonic() - t0,
                             questioner=None if plan is None else plan.program.name,
                             codec=None if plan is None else plan.codec,
                             ledger_error=result.ledger_error,
                             verdict=None if verdict is None else verdict.to_dict())
        self.reports.append(report)
        self._emit("stage_end", stage, ok=False,
                   verdict=None if verdict is None else verdict.verdict)
        return report

    def _learn(self, teacher: TeacherLink, stage: int, result: TransferResult,
               seeds: tuple[int, int, int], plan: Plan, verdict: Verdict) -> tuple[Any, ...]:
        s_self, s_balance, s_distil = seeds
        assert result.samples is not None
        bought = result.samples
        if verdict.keep is not None:  # samples a trust check dropped are not learned
            bought = bought.select(np.flatnonzero(verdict.keep))
        covered = set(int(c) for c in np.unique(bought.cls))
        card_classes = teacher.card().classes
        if card_classes is not None:
            covered |= set(card_classes)
        keep = [c for c in self.student.meta.classes if c not in covered]
        remembered = self.self_replay(self.student, keep, seed=s_self)
        self._emit("self_replay", stage, classes=len(keep), samples=len(remembered))
        if self.config.amalgamate and bought.kind == "probs" and keep:
            bought = self.amalgamate(self.student, bought, keep)
        parts = [PseudoDataset.from_samples(bought, self.config.tau, ORIGIN_TEACHER, verdict.weight),
                 PseudoDataset.from_samples(remembered, self.config.tau, ORIGIN_SELF)]
        data = PseudoDataset.concat(parts)
        if self.config.balance:
            data = self.balance(data, seed=s_balance)
        self._emit("balance", stage, size=len(data), per_class=data.per_class_counts())
        new, losses = self.distil(data, seed=s_distil, anchor=self.anchor(self.student, keep))
        new.meta = self.record_stage(new.meta, stage, teacher, plan, result, verdict)
        self._emit("distil", stage, losses=losses)
        ev = self.evaluate(new)
        self._emit("evaluate", stage, top1=None if ev is None else ev.top1)
        path = self.checkpoint(new, stage)
        self._emit("checkpoint", stage, path=None if path is None else str(path))
        return new, data, remembered, losses, ev, path

    def record_stage(self, meta: ModelMeta, stage: int, teacher: TeacherLink, plan: Plan,
                     result: TransferResult, verdict: Verdict) -> ModelMeta:
        """``meta`` with this stage in its lineage: a step name (ending in the verdict), and
        in ``extra["stages"]`` the record of what was bought from whom (teacher, questioner,
        budget, bytes) and what the student judged of it. A refused stage is recorded too
        (its samples were paid for, not learned), so the student's own students see whom it
        did not trust."""
        record = {"stage": stage, "teacher": teacher.robot_id, "questioner": plan.program.name,
                  "questioner_sha256": plan.program.sha256, "kind": plan.kind, "codec": plan.codec,
                  "T": result.budget.max_per_class, "T_prime": result.budget.max_questions,
                  "samples": len(result.samples) if result.samples is not None else 0,
                  "questions_used": result.questions_used, "reply_bytes": result.reply_bytes,
                  "transfer_id": result.transfer_id,
                  "card_sha256": teacher.card().digest(), "verdict": verdict.verdict,
                  "weight": round(verdict.weight, 4), "feature_space": teacher.card().feature_space}
        stages = [*self.student.meta.extra.get("stages", []), record]
        meta = meta.evolve(step=f"stage{stage}:{plan.program.name}@{teacher.robot_id}"
                                f":{verdict.verdict}")
        return dataclasses.replace(meta, extra={**meta.extra, "stages": stages})

    # -- hooks ------------------------------------------------------------------------------
    def plan(self, card: Card) -> Plan:
        """The questioner, answer kind and codec for the teacher of ``card``.

        The first of :attr:`questioners` the card can serve (its best kind both support)
        and the first of :attr:`codecs` the card offers (else ``plain``). Raises
        :class:`~owdl_mesh.errors.KindUnavailable` when no questioner fits, naming why.
        """
        self.check_feature_space(card)
        if len(self.questioners) == 1:
            program, kind = self.program, pick_kind(card, self.program)
        else:
            program, kind = choose_questioner(card, self.questioners)
        codec = next((c for c in self.codecs if c in card.codecs),
                     "plain" if "plain" in card.codecs else self.codecs[0])
        return Plan(program, kind, codec)

    def check_feature_space(self, card: Card) -> None:
        """Refuse a teacher whose card declares another feature space than the student's.

        Runs before a single question is asked. A student whose model records no feature
        space (a model file made before digests, or from a user's own features without
        one) cannot check and accepts any card. Raises
        :class:`~owdl_mesh.errors.FeatureSpaceMismatch` (``trust.feature_space``) naming
        both digests.
        """
        mine = self.student.meta.feature_space
        if mine is None or card.feature_space == mine:
            return
        theirs = card.feature_space or "none declared"
        raise FeatureSpaceMismatch(
            f"teacher {card.robot_id} answers in feature space {theirs}, the student reads "
            f"{mine}: its answers would name other places for the same vectors; refused "
            f"before asking any question", detail={"teacher": card.feature_space,
                                                    "student": mine})

    def judge(self, teacher: TeacherLink, result: TransferResult) -> Verdict:
        """The trust checks' verdict on ``result``'s samples (:func:`~owdl_mesh.learning.trust.judge`).

        Evidence: the card's claimed classes, the student's own views, the previous
        student and the places it knows.
        """
        assert result.samples is not None
        card = teacher.card()
        if not self.trust.enabled:
            return judge(result.samples, card_classes=None, own_views=None, previous=None,
                         known=(), config=self.trust)
        return judge(result.samples, card_classes=card.classes, own_views=self.own_views,
                     previous=self.student, known=self.student.meta.classes, k=card.k,
                     reference=self.reference(result), config=self.trust)

    def reference(self, result: TransferResult) -> SampleSet | None:
        """What an honest localizer sells the questioner of ``result``: the same program and
        parameters run in-process on the previous student (free; at most
        ``TrustConfig.reference_questions`` questions), the yardstick of the ``consistency``
        check. ``None`` for programs that need replay (the student's views are the
        yardstick then) or when the run fails."""
        program = next((q for q in (*self.questioners, self.program)
                        if q.sha256 == result.questioner_sha256), None)
        if program is None or program.uses_replay:
            return None
        prev = self.student
        b = result.budget
        caps = Budget(max_questions=max(1, min(b.max_questions, self.trust.reference_questions)),
                      max_per_class=b.max_per_class, max_total=b.max_per_class * prev.n_classes,
                      kind=b.kind, wall_time_s=600.0, think_time_s=600.0)
        link = LocalTeacher("previous-student", TeacherModel(prev), caps)
        params = self.params_for(program, self.params)
        ref = link.transfer(program, caps, seed=0, params=params or None)
        return ref.samples if ref.ok else None

    def transfer_from(self, teacher: TeacherLink, *, seed: int, plan: Plan | None = None) -> TransferResult:
        """Ask ``teacher`` for samples under this learner's budget, as ``plan`` says.

        ``plan`` defaults to :meth:`plan` of the teacher's card. A mismatch or any link
        error comes back as a failed :class:`TransferResult`, never as an exception.
        """
        program = self.program if plan is None else plan.program
        try:
            plan = plan or self.plan(teacher.card())
            program = plan.program
            budget = self.budget.replace(kind=plan.kind)
            if program.uses_replay and budget.max_replay_per_class == 0:
                budget = budget.replace(max_replay_per_class=budget.max_per_class)
            if not program.uses_replay and budget.max_replay_per_class:
                budget = budget.replace(max_replay_per_class=0)
        except OwdlError as exc:
            return refusal(program, self.budget, exc)
        try:
            params = self.params_for(program, self.params)
            result = teacher.transfer(program, budget, seed=seed, params=params or None,
                                      codec=plan.codec)
            result.params_bytes = len(msgpack.packb(params)) if params else 0
            return result
        except OwdlError as exc:  # a networked link may raise (timeouts, busy peers)
            return refusal(program, budget, exc)

    def self_replay(self, previous: MLPLocalizer, classes: Sequence[int], *, seed: int) -> SampleSet:
        """Cost-free samples of ``classes`` from the previous student (DESIGN §4 step 2).

        Runs the self-replay questioner (default ``rr``) in-process on ``previous``
        through a :class:`LocalTeacher`, asking ``factor × per_class × |classes|``
        questions and keeping up to ``self_replay_per_class`` answers per predicted class;
        rows predicted outside ``classes`` are dropped. Answers are ``probs``. With
        ``config.self_replay_own_views`` the student's own places among ``classes`` are
        remembered through its own views instead (:meth:`own_view_replay`).
        """
        per = self.config.self_replay_per_class
        empty = SampleSet.empty("probs", previous.n_inputs, previous.n_classes, previous.rank_depth)
        if not classes or per == 0:
            return empty
        parts = []
        if self.config.self_replay_own_views and self.own_views is not None:
            mine = self.own_view_replay(previous, classes, seed=seed)
            parts.append(mine)
            classes = [c for c in classes if c not in set(mine.cls.tolist())]
        if classes:
            parts.append(self._question_replay(previous, classes, seed=seed))
        parts = [p for p in parts if len(p)]
        return SampleSet.concat(parts) if parts else empty

    def amalgamate(self, previous: MLPLocalizer, bought: SampleSet, keep: Sequence[int]) -> SampleSet:
        """Bought ``probs`` answers merged with what the previous student knows of them.

        The teacher knows nothing of the places in ``keep`` (the student's, not covered
        by the teacher), so its answer puts no mass on them even for a question that looks
        like one. With ``p_T`` the teacher's answer and ``p_S`` the previous student's
        restricted to ``keep`` (renormalised), each weighted by its expert's confidence
        ``w = max p``: ``p = (w_T·p_T + w_S·p_S) / (w_T + w_S)``; the pseudo label stays the
        teacher's. Local and free; the bought samples themselves are unchanged.
        """
        pt = np.asarray(bought.y, np.float64)
        ps = np.asarray(previous.answer(bought.x, "probs"), np.float64)
        mask = np.zeros(ps.shape[1], bool)
        mask[np.asarray(list(keep), np.int64)] = True
        ps = np.where(mask[None, :], ps, 0.0)
        mass = ps.sum(axis=1, keepdims=True)
        ps = np.where(mass > 0, ps / np.where(mass > 0, mass, 1.0), 0.0)
        w_s = (mass[:, 0] * ps.max(axis=1))[:, None]      # sure of one of its own places
        w_t = pt.max(axis=1, keepdims=True)
        y = (w_t * pt + w_s * ps) / (w_t + w_s)
        return SampleSet(bought.x, y.astype(np.float32), bought.cls, bought.source, "probs",
                         bought.n_classes)

    def own_view_replay(self, previous: MLPLocalizer, classes: Sequence[int], *, seed: int) -> SampleSet:
        """The previous student's answers on up to ``self_replay_per_class`` own views of each
        of ``classes`` that the student has views of (labels: the views' own places)."""
        assert self.own_views is not None
        x, c = self.own_views
        rng = np.random.default_rng(seed)
        rows = [rng.permutation(np.flatnonzero(c == k))[:self.config.self_replay_per_class]
                for k in classes]
        idx = np.sort(np.concatenate(rows)) if rows else np.zeros(0, np.int64)
        if idx.size == 0:
            return SampleSet.empty("probs", previous.n_inputs, previous.n_classes, previous.rank_depth)
        y = np.asarray(previous.answer(x[idx], "probs"), np.float32)
        return SampleSet(x[idx], y, c[idx], np.ones(idx.size, np.uint8), "probs", previous.n_classes)

    def _question_replay(self, previous: MLPLocalizer, classes: Sequence[int], *, seed: int) -> SampleSet:
        per = self.config.self_replay_per_class
        q = self.config.self_replay_question_factor * per * len(classes)
        caps = Budget(max_questions=q, max_per_class=per, max_total=per * previous.n_classes,
                      kind="probs", wall_time_s=600.0, think_time_s=600.0)
        link = LocalTeacher("previous-student", TeacherModel(previous), caps)
        params = self.params_for(self.self_replay_program)
        result = link.transfer(self.self_replay_program, caps, seed=seed, params=params or None)
        if not result.ok or result.samples is None:
            raise LearningError(f"self-replay on the previous student failed "
                                f"[{result.error_code}]: {result.error_message}")
        s = result.samples
        return s.select(np.flatnonzero(np.isin(s.cls, np.asarray(list(classes), np.int64))))

    def balance(self, data: PseudoDataset, *, seed: int) -> PseudoDataset:
        """Class-balanced oversampling (:func:`owdl_mesh.learning.kd.balance`)."""
        return balance(data, np.random.default_rng(seed))

    def anchor(self, previous: MLPLocalizer, classes: Sequence[int]) -> Anchor | None:
        """The student's own views of its own places among ``classes`` (up to
        ``self_replay_per_class`` each) with ``previous``'s logits on them, as the
        :class:`~owdl_mesh.learning.kd.Anchor` of ``config.own_view_anchor`` (None: off,
        or no such views)."""
        if self.config.own_view_anchor == "none" or self.own_views is None:
            return None
        x, c = self.own_views
        mine = [k for k in classes if k in set(self.own_classes)]
        per = self.config.self_replay_per_class
        rows = [np.flatnonzero(c == k)[:per] for k in mine]
        idx = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        if idx.size == 0:
            return None
        return Anchor(x[idx], c[idx], np.asarray(previous.logits(x[idx]), np.float32),
                      self.config.own_view_anchor, self.config.own_view_anchor_weight)

    def distil(self, data: PseudoDataset, *, seed: int,
               anchor: Anchor | None = None) -> tuple[MLPLocalizer, list[float]]:
        """A new student distilled from ``data`` (:func:`owdl_mesh.learning.kd.distil`),
        the student's own places weighted by ``config.own_class_weight``, held to ``anchor``."""
        weight = None
        if self.config.own_class_weight != 1.0:
            weight = np.ones(self.student.n_classes, np.float32)
            weight[np.asarray(self.own_classes, np.int64)] = self.config.own_class_weight
        new, losses = distil(data, self.config, n_inputs=self.student.n_inputs,
                             n_classes=self.student.n_classes, seed=seed, class_weight=weight,
                             anchor=anchor)
        new.meta = dataclasses.replace(new.meta, session=self.student.meta.session,
                                       lineage=self.student.meta.lineage + new.meta.lineage,
                                       feature_space=self.student.meta.feature_space)
        return new, losses

    def evaluate(self, student: MLPLocalizer) -> Evaluation | None:
        """Top-1 on the learner's test set (None when it has none)."""
        if self.evaluation is None:
            return None
        return evaluate(student, *self.evaluation)

    def checkpoint(self, student: MLPLocalizer, stage: int) -> Path | None:
        """Write ``student`` atomically as ``stage-<i>.pt`` under ``checkpoint_dir``."""
        if self.checkpoint_dir is None:
            return None
        path = self.checkpoint_dir / f"stage-{stage}.pt"
        student.save(path)
        return path


def evaluate(model: Any, x: np.ndarray, cls: np.ndarray) -> Evaluation:
    """Top-1 accuracy of ``model`` (anything with ``answer(x, 'label')``) on ``(x, cls)``."""
    c = np.asarray(cls, np.int64)
    if len(c) == 0:
        return Evaluation(0.0, 0, {}, {})
    pred = np.asarray(model.answer(np.asarray(x, np.float32), "label"), np.int64)
    hit = pred == c
    u, inv = np.unique(c, return_inverse=True)
    tot = np.bincount(inv)
    cor = np.bincount(inv, weights=hit.astype(np.float64)).astype(np.int64)
    return Evaluation(float(hit.mean()), int(c.size), {int(a): int(b) for a, b in zip(u, cor)},
                      {int(a): int(b) for a, b in zip(u, tot)})
