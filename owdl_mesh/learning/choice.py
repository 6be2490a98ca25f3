"""Which teachers a student meets, and in what order, read off their cards.

With many teachers alive a student should not meet them all in name order: a teacher whose
places it already knows costs a transfer and teaches nothing. :func:`choose_teachers`
orders the cards greedily — each pick is the teacher that adds the most classes not known
yet (the student's own plus those of the teachers picked before it) — and says why for
every card, chosen or not::

    choices = choose_teachers(cards, known=student.meta.classes, questioners=programs)
    for c in choices: log(c.reason)
    links = [links_by_id[c.robot_id] for c in choices if c.chosen]

Ties go to the richer answer kind, then the larger per-class cap (more samples for the same
transfer), then the lighter load the teacher announced beside its card (transfers queued and
running per worker, then transfers started in the last minute), then an order of
the teachers that is each student's own — drawn at random per student (``tie_break``), or
without one a hash of the student's and the teacher's ids: students that know the same
places spread over equal teachers instead of all queueing at the one whose id sorts first,
and a student that chooses after others avoids the teachers they keep busy. A teacher that
announces no load counts as idle. A teacher that discloses no classes is met after every
teacher that adds a disclosed one (it may teach anything or nothing). A teacher no
questioner of the student can serve is skipped with the reason.
"""

from __future__ import annotations

import hashlib
import random
from collections.abc import Iterable, Mapping, Sequence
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


def _load_key(load: Mapping[str, float] | None) -> tuple[float, float]:
    """(transfers queued and running per worker, transfers started recently); idle when unknown."""
    if not load:
        return (0.0, 0.0)
    return ((load.get("queued", 0.0) + load.get("running", 0.0)) / max(1.0, load.get("workers", 1.0)),
            load.get("recent", 0.0))


def _load_note(load: Mapping[str, float] | None) -> str:
    if not load:
        return ""
    return (f"; load {load.get('queued', 0):g} queued, {load.get('running', 0):g} running, "
            f"{load.get('recent', 0):g} in the last minute")


def _rank(card: Card, covered: set[int], spread: str,
          load: Mapping[str, float] | None) -> tuple[int, int, int, int, tuple[float, float], str, str]:
    """Sort key (smaller first): most new classes, disclosed before undisclosed, richer
    kind, larger per-class cap, lighter load, then this student's own order, then id."""
    new = len(set(card.classes or ()) - covered)
    return (-new, 0 if card.classes is not None else 1, -max(KIND_RICHNESS[k] for k in card.kinds),
            -card.caps.max_per_class, _load_key(load), spread, card.robot_id)


def choose_teachers(cards: Sequence[Card], *, known: Iterable[int],
                    questioners: Sequence[QuestionerProgram], limit: int | None = None,
                    student: str = "", loads: Mapping[str, Mapping[str, float] | None] | None = None,
                    tie_break: random.Random | None = None) -> list[TeacherChoice]:
    """The order to meet ``cards`` in, and why each is met or skipped (see the module docstring).

    ``known``: the classes the student knows already. ``limit``: meet at most this many.
    ``loads``: teacher id → the load it announced beside its card
    (:func:`owdl_mesh.mesh.student.teacher_load`; missing or ``None``: idle).
    ``tie_break``: draws this student's own order of otherwise equal teachers (a
    ``random.Random()`` per student process); without it the order is a hash of
    ``student`` and each teacher's id (reproducible).
    Returns one :class:`TeacherChoice` per card, the chosen ones first in meeting order.
    """
    loads = loads or {}
    spread = {c.robot_id: (f"{tie_break.random():.17f}" if tie_break is not None else
                           hashlib.sha256(f"{student}\0{c.robot_id}".encode()).hexdigest())
              for c in cards}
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
        robot = min(servable, key=lambda r: _rank(servable[r][0], covered, spread[r], loads.get(r)))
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
                                    f"{card.caps.max_per_class}{_load_note(loads.get(robot))})", new,
                                    len(chosen) + 1))
    for robot in servable:  # over the limit
        skipped.append(TeacherChoice(robot, False, f"{robot}: skipped, the student meets at most "
                                     f"{limit} teachers"))
    return chosen + sorted(skipped, key=lambda c: c.robot_id)
