"""The continual-learning student (docs/design.md §4): one loop, small hooks.

:class:`ContinualLearner` meets teachers one after another. Each stage builds a new student
from a pseudo-dataset made of what the teacher sold (costly, counted) and what the
previous student remembers (free, local), so knowledge accumulates without the student
ever seeing real data of a foreign place. The learner only knows teachers as
:class:`~owdl_mesh.transfer.link.TeacherLink` — in memory here, over Zenoh in the mesh.

Every hook takes arguments and returns values; none mutate shared state except
:meth:`ContinualLearner.run`/``stage``, which replace ``self.student`` on success only.
Call tree of one stage (:meth:`ContinualLearner.stage`)::

    stage(teacher, i)
    ├── plan(card)                            → Plan            (feature space, questioner, kind, codec)
    ├── transfer_from(teacher, seed, plan)    → TransferResult  (T per class, counted)
    │     └── on failure: evaluate, keep the student, report ok=False, next stage
    ├── judge(teacher, result)                → Verdict         (trust checks; ledgered)
    │     └── refuse: paid for, not learned: keep the student, report ok=False
    ├── self_replay(previous, classes, seed)  → SampleSet       (free: the old student asked)
    ├── PseudoDataset.from_samples ×2 → concat
    │     └── augment(taught, seed)           → PseudoDataset   (tail-redrawn copies of rare classes' questions)
    ├── balance(data, seed)                   → PseudoDataset   (oversample rare classes)
    ├── distil(data, seed)                    → new MLPLocalizer (Hinton KD)
    ├── evaluate(student)                     → Evaluation
    └── checkpoint(student, i)                → path            (atomic)

The parts each stage uses live beside it: :mod:`.plan` (questioner, kind, codec),
:mod:`.trust` (the verdict), :mod:`.kd` (distillation), :mod:`.augment` (copies of the few
bought questions), :mod:`.stage_records` (ledger rows
and lineage), :mod:`.kept` (what re-judging needs), :mod:`.reports` (events and reports).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from owdl_mesh.errors import FeatureSpaceMismatch, LearningError, OwdlError, TeacherRefused
from owdl_mesh.learning.augment import perturbed_copies
from owdl_mesh.learning.config import LearningConfig
from owdl_mesh.learning.kd import ORIGIN_SELF, ORIGIN_TEACHER, PseudoDataset, balance, distil
from owdl_mesh.learning.kept import keep_for_rejudging
from owdl_mesh.learning.plan import Plan, check_feature_space, plan_for
from owdl_mesh.learning.previous import reference_samples, self_replay_samples
from owdl_mesh.learning.prior import ViewPrior, checked_views
from owdl_mesh.learning.reports import Evaluation, LearnerEvent, StageReport, evaluate
from owdl_mesh.learning.stage_records import ledger_refusal, ledger_verdict, with_stage
from owdl_mesh.learning.trust import TrustConfig, Verdict, judge
from owdl_mesh.ledger import Ledger
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.localizers.model_file import ModelMeta
from owdl_mesh.spec import FEATURES
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card, TeacherLink, refusal
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

log = logging.getLogger("owdl_mesh.learning")

__all__ = ["ContinualLearner"]


def stage_seeds(seed: int, stage: int) -> list[int]:
    """The four seeds of one stage (transfer, self-replay, balance, distillation), derived
    from the learner's ``seed`` and the stage number."""
    return [int(s) for s in np.random.SeedSequence([seed, stage]).generate_state(4)]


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
        default ``prior`` and as the reference of the trust checks. They never leave the
        student.
    trust:
        Thresholds of the trust checks run on every transfer's samples before they are
        learned (:mod:`owdl_mesh.learning.trust`; default on).
    ledger:
        The student's ledger: each judged transfer's verdict and evidence is appended there
        as a follow-up of its ``delivered`` row (the row the link wrote).
    """

    # Every collaborator of a run is a parameter (documented above); all but the first four
    # are keyword-only, so the count is not a call-site hazard.
    def __init__(self, student: MLPLocalizer,  # noqa: PLR0913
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
        refs = [questioner] if isinstance(questioner, (str, QuestionerProgram)) else list(questioner)
        if not refs:
            raise LearningError("the learner needs at least one questioner")
        self.questioners: tuple[QuestionerProgram, ...] = tuple(load_questioner(q) for q in refs)
        self.program = self.questioners[0]
        self.codecs: tuple[str, ...] = (codec,) if isinstance(codec, str) else tuple(codec)
        if not self.codecs:
            raise LearningError("the learner needs at least one codec")
        self.codec = self.codecs[0]
        self.own_views = None if own_views is None else checked_views(own_views, student.n_inputs)
        self.prior = prior if prior is not None or self.own_views is None \
            else ViewPrior.from_khot_views(*self.own_views)
        self.budget = budget
        self.config = config or LearningConfig()
        self.params = dict(params or {})
        self.evaluation = evaluation
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.on_event = on_event
        self.self_replay_program = load_questioner(self.config.self_replay_questioner)
        self.reports: list[StageReport] = []
        #: The view prior as the ``prior`` parameter: text for every teacher, bytes (half
        #: the size, the same numbers) for teachers that take binary parameters.
        self.prior_text = None if self.prior is None else self.prior.encode()
        self.prior_bytes = None if self.prior is None else self.prior.encode_binary()

    def params_for(self, program: QuestionerProgram, given: dict[str, Any] | None = None, *,
                   features: Sequence[str] = FEATURES) -> dict[str, Any]:
        """The parameters sent with ``program``: ``given``, plus the encoded view prior when
        the program declares a ``prior`` parameter that ``given`` leaves unset — as bytes
        when ``features`` (the teacher's card; default: this revision's, for the student's
        own in-process runs) lists ``params-bin``, else as text."""
        out = dict(given or {})
        if self.prior_text is not None and "prior" in program.params and "prior" not in out:
            out["prior"] = self.prior_bytes if "params-bin" in features else self.prior_text
        return out

    def _emit(self, name: str, stage: int, **data: Any) -> None:
        if self.on_event is not None:
            self.on_event(LearnerEvent(name, stage, data))

    # -- the loop ---------------------------------------------------------------------------
    def run(self, teachers: Sequence[TeacherLink]) -> list[StageReport]:
        """Meet ``teachers`` in order (stage i = 1, 2, … meets ``teachers[i-1]``); the module
        docstring draws one stage.

        Returns one :class:`StageReport` per teacher (also kept in ``self.reports``).
        """
        return [self.stage(teacher, i) for i, teacher in enumerate(teachers, start=1)]

    def stage(self, teacher: TeacherLink, stage: int) -> StageReport:
        """One stage against one teacher (see :meth:`run`)."""
        t0 = time.monotonic()
        s_transfer, s_self, s_balance, s_distil = stage_seeds(self.config.seed, stage)
        self._emit("stage_start", stage, teacher=teacher.robot_id)
        try:
            plan = self.plan(teacher.card())
        except OwdlError as exc:  # another feature space, no questioner fits, no card
            result = refusal(self.program, self.budget, exc)
            self._emit("transfer", stage, **result.summary())
            if isinstance(exc, FeatureSpaceMismatch):
                ledger_refusal(self.ledger, teacher, result, exc, self.budget)
            return self._failed(stage, teacher, result, result.error_code, result.error_message, t0)
        self._emit("plan", stage, teacher=teacher.robot_id, questioner=plan.program.name,
                   kind=plan.kind, codec=plan.codec)
        timings: dict[str, float] = {}
        t = time.monotonic()
        result = self.transfer_from(teacher, seed=s_transfer, plan=plan)
        timings["transfer"] = time.monotonic() - t
        self._emit("transfer", stage, **result.summary())
        if not result.ok or result.samples is None:
            return self._failed(stage, teacher, result, result.error_code, result.error_message, t0,
                                plan=plan, timings=timings)
        t = time.monotonic()
        verdict = self.judge(teacher, result)
        timings["judge"] = time.monotonic() - t
        self._emit("judge", stage, teacher=teacher.robot_id, **verdict.to_dict())
        ledger_verdict(self.ledger, result, verdict)
        if self.checkpoint_dir is not None:  # kept for re-judging (owdl_mesh.learning.kept)
            keep_for_rejudging(self.checkpoint_dir, stage, teacher.card(), result, verdict.verdict)
        if verdict.refused:
            self.student.meta = self.record_stage(self.student.meta, stage, teacher, plan, result, verdict)
            return self._failed(stage, teacher, result, TeacherRefused.code,
                                f"teacher {teacher.robot_id} refused by the trust checks: "
                                f"{verdict.reason}", t0, plan=plan, verdict=verdict, timings=timings)
        try:
            new, data, remembered, losses, ev, path = self._learn(
                teacher, stage, result, (s_self, s_balance, s_distil), plan, verdict, timings=timings)
        except LearningError as exc:  # nothing to distil / diverged: keep the student
            return self._failed(stage, teacher, result, exc.code, str(exc), t0, plan=plan,
                                verdict=verdict, timings=timings)
        self.student = new
        report = StageReport.learned(stage, teacher.robot_id, result, plan, verdict,
                                     self_replay=len(remembered), data=data, evaluation=ev,
                                     checkpoint=path, losses=losses, wall_s=time.monotonic() - t0,
                                     timings=timings)
        self.reports.append(report)
        self._emit("stage_end", stage, ok=True, verdict=verdict.verdict)
        return report

    def _failed(self, stage: int, teacher: TeacherLink, result: TransferResult, code: str | None,
                message: str | None, t0: float, *, plan: Plan | None = None,
                verdict: Verdict | None = None, timings: dict[str, float] | None = None) -> StageReport:
        """Report a stage that changed nothing: the previous student stays and is evaluated."""
        self._emit("transfer_failed", stage, code=code, message=message)
        report = StageReport.unchanged(stage, teacher.robot_id, result, code, message,
                                       classes=tuple(self.student.meta.classes),
                                       evaluation=self.evaluate(self.student),
                                       wall_s=time.monotonic() - t0, plan=plan, verdict=verdict,
                                       timings=timings)
        self.reports.append(report)
        self._emit("stage_end", stage, ok=False,
                   verdict=None if verdict is None else verdict.verdict)
        return report

    def _learn(self, teacher: TeacherLink, stage: int, result: TransferResult,
               seeds: tuple[int, int, int], plan: Plan, verdict: Verdict, *,
               timings: dict[str, float]) -> tuple[Any, ...]:
        s_self, s_balance, s_distil = seeds
        # Narrows the type (not a check): only a transfer that delivered samples reaches here.
        assert result.samples is not None  # noqa: S101
        bought = result.samples
        if verdict.keep is not None:  # samples a trust check dropped are not learned
            bought = bought.select(np.flatnonzero(verdict.keep))
        covered = set(int(c) for c in np.unique(bought.cls))
        card_classes = teacher.card().classes
        if card_classes is not None:
            covered |= set(card_classes)
        keep = [c for c in self.student.meta.classes if c not in covered]
        t = time.monotonic()
        remembered = self.self_replay(self.student, keep, seed=s_self)
        timings["self_replay"] = time.monotonic() - t
        self._emit("self_replay", stage, classes=len(keep), samples=len(remembered))
        cfg = self.config
        taught = PseudoDataset.from_samples(bought, cfg.tau, ORIGIN_TEACHER, verdict.weight,
                                            rank_power=cfg.rank_power)
        # where the self-replay budget cuts the rows of a remembered class, copies fill a
        # bought class no further: balance evens every class to the fullest, so more would
        # re-inflate the rows the budget keeps flat over a long life
        per_remembered = self.self_replay_per_class(len(keep))
        fill = cfg.augment_per_class if per_remembered >= cfg.self_replay_per_class \
            else min(cfg.augment_per_class, per_remembered)
        parts = [taught, self.augment(taught, seed=s_balance, per_class=fill),
                 PseudoDataset.from_samples(remembered, cfg.tau, ORIGIN_SELF)]
        data = PseudoDataset.concat(parts)
        if self.config.balance:
            data = self.balance(data, seed=s_balance)
        self._emit("balance", stage, size=len(data), per_class=data.per_class_counts())
        t = time.monotonic()
        new, losses = self.distil(data, seed=s_distil)
        timings["distil"] = time.monotonic() - t
        new.meta = self.record_stage(new.meta, stage, teacher, plan, result, verdict)
        self._emit("distil", stage, losses=losses)
        ev = self.evaluate(new)
        self._emit("evaluate", stage, top1=None if ev is None else ev.top1)
        path = self.checkpoint(new, stage)
        self._emit("checkpoint", stage, path=None if path is None else str(path))
        return new, data, remembered, losses, ev, path

    def record_stage(self, meta: ModelMeta, stage: int, teacher: TeacherLink, plan: Plan,
                     result: TransferResult, verdict: Verdict) -> ModelMeta:
        """``meta`` with this stage in its lineage, after the current student's stages
        (:func:`~owdl_mesh.learning.stage_records.with_stage`)."""
        return with_stage(meta, self.student.meta.extra.get("stages", []), stage, teacher, plan,
                          result, verdict)

    # -- hooks ------------------------------------------------------------------------------
    def plan(self, card: Card) -> Plan:
        """The questioner, answer kind and codec for the teacher of ``card``
        (:func:`~owdl_mesh.learning.plan.plan_for` over :attr:`questioners` and
        :attr:`codecs`), once :meth:`check_feature_space` accepts it."""
        self.check_feature_space(card)
        return plan_for(card, self.questioners, self.codecs)

    def check_feature_space(self, card: Card) -> None:
        """Refuse a teacher of another feature space than the student's
        (:func:`~owdl_mesh.learning.plan.check_feature_space`)."""
        check_feature_space(card, self.student.meta.feature_space)

    def judge(self, teacher: TeacherLink, result: TransferResult) -> Verdict:
        """The trust checks' verdict on ``result``'s samples (:func:`~owdl_mesh.learning.trust.judge`).

        Evidence: the card's claimed classes, the student's own views, the previous
        student and the places it knows.
        """
        # Narrows the type (not a check): judge() is called on delivered transfers only.
        assert result.samples is not None  # noqa: S101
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
        return reference_samples(self.student, program, result.budget,
                                 max_questions=self.trust.reference_questions,
                                 params=self.params_for(program, self.params))

    def transfer_from(self, teacher: TeacherLink, *, seed: int, plan: Plan | None = None) -> TransferResult:
        """Ask ``teacher`` for samples under this learner's budget, as ``plan`` says.

        ``plan`` defaults to :meth:`plan` of the teacher's card. A mismatch or any link
        error comes back as a failed :class:`TransferResult`, never as an exception.
        """
        program = self.program if plan is None else plan.program
        try:
            plan = plan or self.plan(teacher.card())
            program = plan.program
            budget = plan.budget_for(self.budget)
        except OwdlError as exc:
            return refusal(program, self.budget, exc)
        try:
            params = self.params_for(program, self.params, features=teacher.card().features)
            result = teacher.transfer(program, budget, seed=seed, params=params or None,
                                      codec=plan.codec)
            result.params_bytes = len(msgpack.packb(params)) if params else 0
            return result
        except OwdlError as exc:  # a networked link may raise (timeouts, busy peers)
            return refusal(program, budget, exc)

    def self_replay(self, previous: MLPLocalizer, classes: Sequence[int], *, seed: int) -> SampleSet:
        """Cost-free samples of ``classes`` from the previous student (docs/design.md §4, step 2).

        Runs the self-replay questioner (``config.self_replay_questioner``) in-process on
        ``previous`` (:func:`~owdl_mesh.learning.previous.self_replay_samples`): up to
        :meth:`self_replay_per_class` ``probs`` answers per class out of ``factor ×
        per_class × |classes|`` questions.
        """
        return self_replay_samples(previous, self.self_replay_program, classes,
                                   per_class=self.self_replay_per_class(len(classes)),
                                   question_factor=self.config.self_replay_question_factor,
                                   seed=seed, params=self.params_for(self.self_replay_program))

    def self_replay_per_class(self, n_classes: int) -> int:
        """Self-replay rows per class when ``n_classes`` are remembered: the config's
        ``self_replay_per_class``, cut so that all of them fit ``self_replay_budget``."""
        per_class, budget = self.config.self_replay_per_class, self.config.self_replay_budget
        if budget and n_classes and per_class * n_classes > budget:
            return max(1, budget // n_classes)
        return per_class

    def augment(self, taught: PseudoDataset, *, seed: int, per_class: int | None = None) -> PseudoDataset:
        """Tail-redrawn copies of the bought questions up to ``per_class`` rows per class
        (default ``config.augment_per_class``; :func:`owdl_mesh.learning.augment.perturbed_copies`,
        drawing by the view prior's affinity); none when that is 0. Its generator is derived
        from ``seed`` and does not consume the balance's draws."""
        per_class = self.config.augment_per_class if per_class is None else per_class
        if per_class <= 0:
            return taught.take(np.zeros(0, np.int64))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 22]))
        return perturbed_copies(taught, per_class, rng,
                                affinity=None if self.prior is None else self.prior.affinity,
                                redraw=self.config.augment_redraw)

    def balance(self, data: PseudoDataset, *, seed: int) -> PseudoDataset:
        """Class-balanced oversampling (:func:`owdl_mesh.learning.kd.balance`)."""
        return balance(data, np.random.default_rng(seed))

    def distil(self, data: PseudoDataset, *, seed: int) -> tuple[MLPLocalizer, list[float]]:
        """A new student distilled from ``data`` (:func:`owdl_mesh.learning.kd.distil`)."""
        new, losses = distil(data, self.config, n_inputs=self.student.n_inputs,
                             n_classes=self.student.n_classes, seed=seed)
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
