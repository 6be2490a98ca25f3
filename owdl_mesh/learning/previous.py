"""Asking the previous student: free, local transfers that run a questioner in-process on the
student's own previous model.

Two uses: self-replay (:func:`self_replay_samples`, docs/design.md §4 step 2: what the
student remembers of the classes a teacher does not cover) and the trust checks' yardstick
(:func:`reference_samples`: what an honest localizer sells the same questioner).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from owdl_mesh.errors import LearningError
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.service.local import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["ask_previous", "self_replay_samples", "reference_samples"]

#: Wall and think time of a local transfer: generous, the student runs its own questioner.
_LOCAL_TIME_S = 600.0


def ask_previous(previous: MLPLocalizer, program: QuestionerProgram, caps: Budget, *, seed: int,
                 params: dict[str, Any]) -> TransferResult:
    """Run ``program`` in-process on ``previous`` under ``caps`` (a :class:`LocalTeacher`)."""
    link = LocalTeacher("previous-student", TeacherModel(previous), caps)
    return link.transfer(program, caps, seed=seed, params=params or None)


def self_replay_samples(previous: MLPLocalizer, program: QuestionerProgram, classes: Sequence[int],
                        *, per_class: int, question_factor: int, seed: int,
                        params: dict[str, Any]) -> SampleSet:
    """Up to ``per_class`` ``probs`` answers of ``previous`` per class of ``classes``, out of
    ``question_factor × per_class × |classes|`` questions of ``program``; rows it predicts
    outside ``classes`` are dropped. Raises :class:`~owdl_mesh.errors.LearningError` when
    the run fails."""
    if not classes or per_class == 0:
        return SampleSet.empty("probs", previous.n_inputs, previous.n_classes, previous.rank_depth)
    caps = Budget(max_questions=question_factor * per_class * len(classes), max_per_class=per_class,
                  max_total=per_class * previous.n_classes, kind="probs",
                  wall_time_s=_LOCAL_TIME_S, think_time_s=_LOCAL_TIME_S)
    result = ask_previous(previous, program, caps, seed=seed, params=params)
    if not result.ok or result.samples is None:
        raise LearningError(f"self-replay on the previous student failed "
                            f"[{result.error_code}]: {result.error_message}")
    s = result.samples
    return s.select(np.flatnonzero(np.isin(s.cls, np.asarray(list(classes), np.int64))))


def reference_samples(previous: MLPLocalizer, program: QuestionerProgram, budget: Budget, *,
                      max_questions: int, params: dict[str, Any]) -> SampleSet | None:
    """What ``program`` buys from ``previous`` under ``budget``'s per-class cap and kind, with
    at most ``max_questions`` questions (seed 0); None when the run fails."""
    caps = Budget(max_questions=max(1, min(budget.max_questions, max_questions)),
                  max_per_class=budget.max_per_class,
                  max_total=budget.max_per_class * previous.n_classes, kind=budget.kind,
                  wall_time_s=_LOCAL_TIME_S, think_time_s=_LOCAL_TIME_S)
    ref = ask_previous(previous, program, caps, seed=0, params=params)
    return ref.samples if ref.ok else None
