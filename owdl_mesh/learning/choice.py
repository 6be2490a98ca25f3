"""Which teachers a student meets, and in what order, read off their cards (issue 13).

With many teachers alive a student should not meet them all in name order: a teacher whose
places it already knows costs a transfer and teaches nothing. :func:`choose_teachers`
orders the cards greedily — each pick is the teacher that adds the most classes not known
yet (the student's own plus those of the teachers picked before it) — and says why for
every card, chosen or not::

    choices = choose_teachers(cards, known=student.meta.classes, questioners=programs)
    for c in choices: log(c.reason)
    links = [links_by_id[c.robot_id] for c in choices if c.chosen]

Ties go to the richer answer kind, then the larger per-class cap (more samples for the same
transfer), then an order of the teachers that is each student's own (a hash of the student's
and the teacher's ids): students that know the same places spread over equal teachers
instead of all queueing at the one whose id sorts first. A teacher that discloses no
classes is met after every teacher that adds a disclosed one (it may teach anything or
nothing). A teacher no questioner of the student can serve is skipped with the reason.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from owdl_mesh.errors import KindUnavailable
from owdl_mesh.spec import KIND_RICHNESS
from owdl_mesh.transfer.link import Card, choose_questioner
from owdl_mesh.transfer.questioner import QuestionerProgram

__all__ = ["TeacherChoice", "choose_teachers"]


@dataclass(frozen=True)
class TeacherChoice:
    """One card's verdict: met (``chosen``, at ``order``), or skipped; ``reason`` says why."""

    robot_id: str
    chosen: bool
    reason: str
    new_classes: tuple[int, ...] = ()
    order: int | None = None


def _rank(card: Card, covered: set[int], student: str) -> tuple[int, int, int, int, str, str]:
    """Sort key (smaller first): most new classes, disclosed before undisclosed, richer
    kind, larger per-class cap, then this student's own order of the teachers, then id."""
    new = len(set(card.classes or ()) - covered)
    spread = hashlib.sha256(f"{student}\0{card.robot_id}".encode()).hexdigest()
    return (-new, 0 if card.classes is not None else 1, -max(KIND_RICHNESS[k] for k in card.kinds),
            -card.caps.max_per_class, spread, card.robot_id)


def choose_teachers(cards: Sequence[Card], *, known: Iterable[int],
                    questioners: Sequence[QuestionerProgram], limit: int | None = None,
                    student: str = "") -> list[TeacherChoice]:
    """The order to meet ``cards`` in, and why each is met or skipped (see the module docstring).

    ``known``: the classes the student knows already. ``limit``: meet at most this many.
    ``student``: the student's id, which orders otherwise equal teachers (its own order).
    Returns one :class:`TeacherChoice` per card, the chosen ones first in meeting order.
    """
    covered = {int(c) for c in known}
    servable: dict[str, tuple[Card, str]] = {}
    skipped: list[TeacherChoice] = []
    for card in cards:
        try:
            program, kind = choose_questioner(card, questioners)
        except KindUnavailable as exc:
            skipped.append(TeacherChoice(card.robot_id, False, f"{card.robot_id}: skipped, {exc}"))
            continue
        servable[card.robot_id] = (card, f"{program.name} on {kind} answers")
    chosen: list[TeacherChoice] = []
    while servable and (limit is None or len(chosen) < limit):
        robot = min(servable, key=lambda r: _rank(servable[r][0], covered, student))
        card, how = servable[robot]
        del servable[robot]
        if card.classes is None:
            chosen.append(TeacherChoice(robot, True, f"{robot}: met {len(chosen) + 1}, classes "
                                        f"undisclosed ({how})", order=len(chosen) + 1))
            continue
        new = tuple(sorted(set(card.classes) - covered))
        if not new:
            skipped.append(TeacherChoice(robot, False, f"{robot}: skipped, its {len(card.classes)} "
                                         f"classes are all known to this student already"))
            continue
        covered |= set(new)
        chosen.append(TeacherChoice(robot, True, f"{robot}: met {len(chosen) + 1}, {len(new)} new "
                                    f"class{'' if len(new) == 1 else 'es'} of {len(card.classes)} ({how}, T ≤ "
                                    f"{card.caps.max_per_class})", new, len(chosen) + 1))
    for robot in servable:  # over the limit
        skipped.append(TeacherChoice(robot, False, f"{robot}: skipped, the student meets at most "
                                     f"{limit} teachers"))
    return chosen + sorted(skipped, key=lambda c: c.robot_id)
