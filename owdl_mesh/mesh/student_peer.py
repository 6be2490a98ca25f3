"""A student robot's life on the mesh, as a library object the CLI drives.

:class:`StudentPeer` holds what a student does between meetings: it chooses the discovered
teachers worth meeting by their cards, meets them one stage each through its
:class:`~owdl_mesh.learning.ContinualLearner`, saves the model after every stage that
learned (or that a trust check refused, so its lineage records the refusal), lets the inbox
forget deliveries once the model that learned them is saved, and, when following the fleet,
meets every teacher that appears later once per card::

    peer = StudentPeer(session, fleet, "s1", learner, ledger=ledger, candidates=programs,
                       inbox=inbox, out=Path("s1.latest.pt"))
    reports = peer.meet(peer.links(peer.choose(alive)))          # or peer.follow(...)

``owdl peer student`` (:mod:`owdl_mesh.cli.peer_student`) turns flags into one of these.
"""

from __future__ import annotations

import random
import threading
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from owdl_mesh.errors import ConfigError, OwdlError
from owdl_mesh.learning.choice import choose_teachers
from owdl_mesh.mesh.student import Discovery, ZenohTeacher
from owdl_mesh.service.client import RetryPolicy
from owdl_mesh.service.inbox import Inbox

__all__ = ["StudentPeer", "learned_transfer_ids"]

#: This student process's own order of equal teachers, drawn once from the OS's entropy:
#: students alike in everything else spread over equal teachers.
_TIE_BREAK = random.Random()

#: Verdicts that end a card for this student: it is not bought again (its lineage says why).
_JUDGED = ("trust.refused", "trust.feature_space")


def learned_transfer_ids(model: Any) -> list[str]:
    """Transfer ids the model has learned from (its lineage's stages)."""
    return [str(st["transfer_id"]) for st in model.meta.extra.get("stages", [])
            if st.get("transfer_id")]


def _stages(model: Any) -> list[dict[str, Any]]:
    return list(model.meta.extra.get("stages", []))


class StudentPeer:
    """One student on a Zenoh session: choose, meet, save, follow.

    Parameters
    ----------
    session, fleet, robot:
        The open session, the fleet and this student's robot id.
    learner:
        The continual-learning manager; ``learner.student`` is the model learned so far.
    ledger:
        The student's ledger (every transfer attempt, every verdict).
    candidates:
        Questioner programs in order of preference (each teacher gets the first its card
        serves).
    inbox:
        Where deliveries wait until the model that learned them is saved (``None``: kept
        nowhere).
    out:
        Where the model is saved after every stage that learned (``None``: not saved).
    retry, timeout:
        For every link (:class:`~owdl_mesh.mesh.ZenohTeacher`).
    max_teachers:
        Meet at most this many of the teachers discovered at the start.
    say:
        Where the peer's lines go (the CLI's log line; ``print`` by default).

    After a run, :attr:`saved` maps each stage whose model was written to the path, and
    :attr:`unsaved` each stage whose model could not be written to why.
    """

    def __init__(self, session: Any, fleet: str, robot: str, learner: Any, *, ledger: Any,
                 candidates: Sequence[Any], inbox: Inbox | None = None, out: Path | None = None,
                 retry: RetryPolicy | None = None, timeout: float = 30.0,
                 max_teachers: int | None = None,
                 say: Callable[..., None] | None = None) -> None:
        self.session, self.fleet, self.robot = session, fleet, robot
        self.learner = learner
        self.ledger = ledger
        self.candidates = list(candidates)
        self.inbox = inbox
        self.out = out
        self.retry = retry
        self.timeout = float(timeout)
        self.max_teachers = max_teachers
        self.say: Callable[..., None] = say if say is not None else _print
        self.saved: dict[int, str] = {}
        self.unsaved: dict[int, str] = {}

    # -- links -----------------------------------------------------------------------
    def link(self, teacher: str, *, buying: bool = True) -> ZenohTeacher:
        """A link to ``teacher``; ``buying=False``: one that only reads the card."""
        if not buying:
            return ZenohTeacher(self.session, self.fleet, teacher, requester=self.robot,
                                timeout=self.timeout)
        return ZenohTeacher(self.session, self.fleet, teacher, requester=self.robot,
                            timeout=self.timeout, ledger=self.ledger, retry=self.retry,
                            inbox=self.inbox)

    def links(self, teachers: Iterable[str]) -> list[ZenohTeacher]:
        """Buying links to ``teachers``, in order."""
        return [self.link(t) for t in teachers]

    # -- choosing --------------------------------------------------------------------
    def choose(self, alive: Sequence[str], *, follow: bool = False) -> list[str]:
        """The discovered teachers to meet, in order, chosen by their cards; each verdict said.

        Raises :class:`ConfigError` when none has anything to teach this student, unless
        ``follow``: a following student waits for better teachers instead.
        """
        cards, loads = [], {}
        for t in alive:
            try:
                link = self.link(t, buying=False)
                cards.append(link.card())
                loads[t] = link.load
            except OwdlError as exc:
                self.say(f"owdl: {t}: skipped, no card [{exc.code}] {exc}", code=exc.code, teacher=t)
        choices = choose_teachers(cards, known=self.learner.student.meta.classes,
                                  questioners=self.candidates, limit=self.max_teachers,
                                  student=self.robot, loads=loads, tie_break=_TIE_BREAK)
        for c in choices:
            self.say(f"owdl: {c.reason}")
        order = [c.robot_id for c in choices if c.chosen]
        if not order and not follow:
            raise ConfigError(f"none of the teachers alive in fleet {self.fleet!r} "
                              f"({', '.join(alive) or 'none'}) has anything to teach this student")
        return order

    # -- meeting ---------------------------------------------------------------------
    def meet(self, links: Sequence[ZenohTeacher]) -> list[Any]:
        """One stage per link, in order (stage i meets ``links[i-1]``); the model saved
        after each stage that learned. Returns the stage reports."""
        return [self.stage(link, i) for i, link in enumerate(links, start=1)]

    def stage(self, link: ZenohTeacher, stage: int) -> Any:
        """Meet ``link`` as stage ``stage``, then save what it learned (:meth:`keep`)."""
        report = self.learner.stage(link, stage)
        self.keep(report)
        return report

    def keep(self, report: Any) -> None:
        """Save the model after ``report``'s stage when it learned, or when a trust check
        refused the teacher (the model's lineage records the refusal); then let the inbox
        forget the deliveries the saved model learned. A model that cannot be written (a
        full disk) is said in one line and recorded in :attr:`unsaved`; the run goes on."""
        refused = report.verdict is not None and report.verdict.get("verdict") == "refuse"
        if self.out is None or not (report.ok or refused):
            return
        student = self.learner.student
        if refused:
            student.save(self.out)
            self.say(f"[stage {report.stage}]   samples paid for, not learned; the student is "
                     f"kept ({self.out} records the refusal)", event="stage_end", stage=report.stage)
            return
        try:
            student.save(self.out)
        except OwdlError as exc:
            self.unsaved[report.stage] = f"cannot save the model: {exc}"
            self.say(f"owdl: error [model]: stage {report.stage}: {self.unsaved[report.stage]}; "
                     f"what it learned stays in memory only (its delivery stays in the inbox, "
                     f"if it was kept)")
            return
        self.saved[report.stage] = str(self.out)
        self.say(f"[stage {report.stage}]   model saved to {self.out}", event="stage_end",
                 stage=report.stage)
        if self.inbox is not None:  # learned and saved: the kept delivery is done
            self.inbox.forget(learned_transfer_ids(student))

    # -- following -------------------------------------------------------------------
    def follow(self, first: Sequence[ZenohTeacher], disc: Discovery, excluded: set[str],
               stop: threading.Event, on_learned: Callable[[], None] | None = None) -> list[Any]:
        """Meet ``first``, then every teacher that appears later, once per card (the
        model's lineage says which cards it learned from, so a restarted student does not
        buy them again), until ``stop`` is set. ``on_learned()`` runs after every stage
        that learned (``--serve``: re-serve the new model). Returns the stage reports."""
        learned = {(st["teacher"], st.get("card_sha256")) for st in _stages(self.learner.student)}
        reports: list[Any] = []
        stage = len(_stages(self.learner.student))

        def meet(link: ZenohTeacher) -> None:
            nonlocal stage
            try:
                key = (link.robot_id, link.card(refresh=True).digest())
            except OwdlError as exc:
                self.say(f"owdl: {link.robot_id}: no card [{exc.code}] {exc}; skipped for now")
                return
            if key in learned:
                link.send_pending_receipts()  # learned before a crash, its receipt still owed
                self.say(f"owdl: {link.robot_id}: already learned from this card; not bought again")
                return
            stage += 1
            report = self.stage(link, stage)
            reports.append(report)
            if report.ok:
                learned.add(key)
                if on_learned is not None:
                    on_learned()
            elif report.error_code in _JUDGED:
                learned.add(key)

        for link in first:
            if stop.is_set():
                break
            meet(link)
        seen: frozenset[str] = disc.alive
        self.say(f"owdl: following fleet {self.fleet!r} for new teachers (SIGTERM/Ctrl-C to stop)")
        while not stop.is_set():
            alive = disc.wait_change(seen, timeout=0.5)
            appeared = sorted(alive - seen - excluded)
            seen = alive
            if not appeared or stop.is_set():
                continue
            links = {t: self.link(t) for t in appeared}
            cards = []
            for t, link in links.items():
                try:
                    if (t, link.card().digest()) in learned:
                        self.say(f"owdl: {t}: back, already learned from this card; not bought again")
                        continue
                    cards.append(link.card())
                except OwdlError as exc:
                    self.say(f"owdl: {t}: appeared, but no card [{exc.code}] {exc}", code=exc.code,
                             teacher=t)
            for choice in choose_teachers(cards, known=self.learner.student.meta.classes,
                                          questioners=self.candidates, student=self.robot,
                                          tie_break=_TIE_BREAK,
                                          loads={t: link.load for t, link in links.items()}):
                self.say(f"owdl: {choice.reason}")
                if choice.chosen and not stop.is_set():
                    meet(links[choice.robot_id])
        self.say(f"owdl: student {self.robot} stopping: {len(reports)} stage(s) this run")
        return reports


def _print(message: str, **_fields: Any) -> None:
    print(message, flush=True)
