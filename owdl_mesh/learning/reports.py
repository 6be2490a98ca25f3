"""What a learner reports: its progress events, each stage's :class:`StageReport`, and the
:class:`Evaluation` of a student on a labelled set (:func:`evaluate`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from owdl_mesh.learning.kd import PseudoDataset
from owdl_mesh.learning.plan import Plan
from owdl_mesh.learning.trust import Verdict
from owdl_mesh.transfer.runner import TransferResult

__all__ = ["EVENTS", "LearnerEvent", "Evaluation", "StageReport", "evaluate"]

#: Event names emitted by :class:`ContinualLearner`, in loop order.
EVENTS: tuple[str, ...] = ("stage_start", "plan", "transfer", "judge", "self_replay", "balance",
                           "distil", "evaluate", "checkpoint", "stage_end")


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
        """``top1``, ``n`` and ``per_class`` (class id as a string → ``[correct, total]``),
        JSON-able, as written into the stage report."""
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
    #: Where the stage's wall time went, seconds: ``transfer`` (buying from the teacher),
    #: ``judge`` (the trust checks), ``self_replay`` (asking the previous student),
    #: ``distil`` (training the new student); a stage that learned nothing has the first two.
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def unchanged(cls, stage: int, teacher: str, result: TransferResult, code: str | None,
                  message: str | None, *, classes: tuple[int, ...], evaluation: Evaluation | None,
                  wall_s: float, plan: Plan | None = None,
                  verdict: Verdict | None = None,
                  timings: dict[str, float] | None = None) -> StageReport:
        """A stage that changed nothing (``ok`` false): the failed or refused ``result``, the
        kept student's ``classes`` and ``evaluation``."""
        return cls(stage, teacher, False, result.summary(), error_code=code, error_message=message,
                   bought=len(result.samples) if result.samples is not None else 0,
                   classes=classes, evaluation=evaluation, wall_s=wall_s,
                   questioner=None if plan is None else plan.program.name,
                   codec=None if plan is None else plan.codec,
                   ledger_error=result.ledger_error,
                   verdict=None if verdict is None else verdict.to_dict(),
                   timings=dict(timings or {}))

    @classmethod
    def learned(cls, stage: int, teacher: str, result: TransferResult, plan: Plan, verdict: Verdict,
                *, self_replay: int, data: PseudoDataset, evaluation: Evaluation | None,
                checkpoint: Path | None, losses: list[float], wall_s: float,
                timings: dict[str, float] | None = None) -> StageReport:
        """A stage that made a new student from ``result``'s samples and ``data``."""
        # Narrows the type (not a check): a stage learns only from a delivered transfer.
        assert result.samples is not None  # noqa: S101
        return cls(stage, teacher, True, result.summary(), bought=len(result.samples),
                   self_replay=self_replay, train_size=len(data), classes=data.classes,
                   evaluation=evaluation, checkpoint=None if checkpoint is None else str(checkpoint),
                   losses=losses, wall_s=wall_s,
                   params_bytes=int(result.params_bytes),
                   questioner=plan.program.name, codec=plan.codec,
                   ledger_error=result.ledger_error, verdict=verdict.to_dict(),
                   timings=dict(timings or {}))

    @property
    def reply_bytes(self) -> int:
        """Bytes of the teacher's reply as the transfer summary recorded them (0 if absent)."""
        return int(self.transfer.get("reply_bytes", 0))

    @property
    def questions_used(self) -> int:
        """Questions the teacher answered, from the transfer summary (0 if absent)."""
        return int(self.transfer.get("questions_used", 0))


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
