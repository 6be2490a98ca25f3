"""How a student meets one teacher: the questioner, answer kind and codec its card allows
(:func:`plan_for`), after checking that the teacher answers in the student's feature space
(:func:`check_feature_space`, docs/protocol.md §4.1.1)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from owdl_mesh.errors import FeatureSpaceMismatch
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card, choose_questioner, pick_kind
from owdl_mesh.transfer.questioner import QuestionerProgram

__all__ = ["Plan", "plan_for", "check_feature_space"]


@dataclass(frozen=True)
class Plan:
    """How the learner will meet one teacher: the questioner, its answer kind, the codec."""

    program: QuestionerProgram
    kind: str
    codec: str

    def budget_for(self, requested: Budget) -> Budget:
        """``requested`` as asked of this teacher: the plan's answer kind, and replay per
        class only for a program that uses replay (``max_per_class`` when none was asked)."""
        budget = requested.replace(kind=self.kind)
        if self.program.uses_replay and budget.max_replay_per_class == 0:
            budget = budget.replace(max_replay_per_class=budget.max_per_class)
        if not self.program.uses_replay and budget.max_replay_per_class:
            budget = budget.replace(max_replay_per_class=0)
        return budget


def plan_for(card: Card, questioners: Sequence[QuestionerProgram], codecs: Sequence[str]) -> Plan:
    """The first of ``questioners`` the card can serve (its best kind both support) and the
    first of ``codecs`` the card offers (else ``plain``). Raises
    :class:`~owdl_mesh.errors.KindUnavailable` when no questioner fits, naming why.
    """
    if len(questioners) == 1:
        program, kind = questioners[0], pick_kind(card, questioners[0])
    else:
        program, kind = choose_questioner(card, questioners)
    codec = next((c for c in codecs if c in card.codecs),
                 "plain" if "plain" in card.codecs else codecs[0])
    return Plan(program, kind, codec)


def check_feature_space(card: Card, mine: str | None) -> None:
    """Refuse a teacher whose card declares another feature space than ``mine``, the
    student's, before a single question is asked.

    A student whose model records no feature space (a model file made before digests, or
    from a user's own features without one) cannot check and accepts any card. Raises
    :class:`~owdl_mesh.errors.FeatureSpaceMismatch` (``trust.feature_space``) naming both
    digests.
    """
    if mine is None or card.feature_space == mine:
        return
    theirs = card.feature_space or "none declared"
    raise FeatureSpaceMismatch(
        f"teacher {card.robot_id} answers in feature space {theirs}, the student reads "
        f"{mine}: its answers would name other places for the same vectors; refused "
        f"before asking any question", detail={"teacher": card.feature_space,
                                                "student": mine})
