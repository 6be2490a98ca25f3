"""Matching a teacher's ledger against a student's (:func:`reconcile`, ``owdl audit --against``).

Each transfer is judged by its state on each side, its newest row
(:meth:`~owdl_mesh.ledger.Ledger.states`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from owdl_mesh.errors import LedgerError
from owdl_mesh.ledger.entry import UNACKNOWLEDGED, LedgerEntry
from owdl_mesh.ledger.store import Ledger

__all__ = ["Reconciliation", "reconcile"]


@dataclass(frozen=True, kw_only=True)
class Reconciliation:
    """Result of :func:`reconcile` between robots ``teacher_id`` and ``student_id``.

    Each transfer is judged by its state on each side (its newest row, :meth:`Ledger.states`).

    Discrepancies (``ok`` is False when there is any):

    - ``only_teacher``: the teacher holds a *receipt* (``delivered``) the student's ledger
      does not back (its row is missing: lost or removed rows, a replaced file);
    - ``only_student``: the student recorded a delivery the teacher's ledger lacks;
    - ``mismatches``: both sides recorded the transfer and disagree on a field of
      :data:`_AGREE` (or one side delivered and the other failed).

    Labelled, not discrepancies (each is a truthful account of a fault):

    - ``unacknowledged``: the teacher sent the reply, no receipt came back and the student
      has no delivery — it died, timed out or lost the link before the reply arrived
      ("sent, not acknowledged"; not delivered on either side);
    - ``receipt_lost``: the student received and recorded the reply but its receipt never
      reached the teacher (the fields still agree, or it would be a mismatch);
    - ``failed_only_teacher``/``failed_only_student``: failed transfers only one side
      recorded (a request that never reached the teacher, a refusal whose requester died);
    - ``cancelled``: failed on both sides, where the two rows differ only in what a fault
      leaves unequal — the teacher granted a budget and began (its row ``mesh.cancelled``
      or another failure, with the grant and what it had used), the student never heard
      back (``mesh.unavailable``/``mesh.timeout``, no grant, 0 bytes): "failed on both
      sides, cancelled by a fault". Nothing was delivered; two failed rows that name other
      robots or another questioner are still a mismatch.
    """

    teacher_id: str
    student_id: str
    matched: int
    only_teacher: tuple[str, ...]
    only_student: tuple[str, ...]
    mismatches: tuple[dict[str, Any], ...]
    failed_only_teacher: tuple[str, ...] = ()
    failed_only_student: tuple[str, ...] = ()
    unacknowledged: tuple[str, ...] = ()
    receipt_lost: tuple[str, ...] = ()
    cancelled: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not (self.only_teacher or self.only_student or self.mismatches)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "teacher_id": self.teacher_id, "student_id": self.student_id,
                "matched": self.matched, "only_teacher": list(self.only_teacher),
                "only_student": list(self.only_student), "mismatches": list(self.mismatches),
                "unacknowledged": list(self.unacknowledged),
                "receipt_lost": list(self.receipt_lost),
                "cancelled": list(self.cancelled),
                "failed_only_teacher": list(self.failed_only_teacher),
                "failed_only_student": list(self.failed_only_student)}


_AGREE = ("teacher_id", "student_id", "questioner_sha256", "granted", "samples", "per_class",
          "bytes", "reply_sha256")
#: What two *failed* rows of one transfer must still agree on: the parties and the program.
#: The rest (grant, bytes, samples) is what a fault leaves unequal: the teacher granted and
#: began, the student never heard back.
_AGREE_FAILED = ("teacher_id", "student_id", "questioner_sha256")


def _owner(ledger: Ledger, given: str | None, role: str) -> str:
    robot = given or ledger.robot_id
    if robot is None:
        raise LedgerError(f"cannot tell which robot owns the {role}'s ledger {ledger.path} (it is "
                          f"empty and names no robot); give the {role}'s id explicitly "
                          f"(owdl audit --{role}-id ID)")
    return robot


def _differences(a: LedgerEntry, b: LedgerEntry,
                 fields: tuple[str, ...] = _AGREE) -> dict[str, Any]:
    diff = {}
    for f in fields:
        va, vb = getattr(a, f), getattr(b, f)
        if f == "reply_sha256" and (va is None or vb is None):
            continue  # schema-1 rows carry no reply hash
        if va != vb:
            diff[f] = {"teacher": _jsonable(va), "student": _jsonable(vb)}
    return diff


def reconcile(teacher: Ledger, student: Ledger, *, teacher_id: str | None = None,
              student_id: str | None = None) -> Reconciliation:
    """Match a teacher's ledger against a student's by ``transfer_id`` (the classes above).

    The two robots are ``teacher_id`` and ``student_id`` when given, else each ledger's
    owner (:attr:`Ledger.robot_id`) — never guessed from the other side's rows, so an empty
    or replaced student ledger does not reconcile "ok" against a teacher that served it.
    Only rows between the two robots are compared (a teacher serves many students, a
    student meets many teachers).

    Raises
    ------
    LedgerError
        When an id is not given and its ledger cannot name its owner (empty, no meta).
    """
    t_id, s_id = _owner(teacher, teacher_id, "teacher"), _owner(student, student_id, "student")
    t_map = {k: e for k, e in teacher.states("teacher").items()
             if e.robot_id == t_id and e.student_id == s_id}
    s_map = {k: e for k, e in student.states("student").items()
             if e.robot_id == s_id and e.teacher_id == t_id}
    mismatches: list[dict[str, Any]] = []
    out: dict[str, list[str]] = {k: [] for k in (
        "only_teacher", "only_student", "unacknowledged", "receipt_lost", "cancelled",
        "failed_only_teacher", "failed_only_student")}
    matched = 0
    for tid in sorted(set(t_map) | set(s_map)):
        a, b = t_map.get(tid), s_map.get(tid)
        if a is None or b is None:
            e = a or b
            assert e is not None
            side = "teacher" if a is not None else "student"
            if e.delivered:
                out[f"only_{side}"].append(tid)
            elif e.outcome in UNACKNOWLEDGED:
                out["unacknowledged"].append(tid)
            else:
                out[f"failed_only_{side}"].append(tid)
            continue
        if a.outcome in UNACKNOWLEDGED and not b.delivered:
            out["unacknowledged"].append(tid)
            continue
        if a.delivered != b.delivered and not (a.outcome in UNACKNOWLEDGED and b.delivered):
            mismatches.append({"transfer_id": tid, "fields": {"outcome": {
                "teacher": a.outcome, "student": b.outcome}}})
            continue
        if a.outcome == b.outcome == "error":  # failed on both sides: nothing was delivered
            if _differences(a, b, _AGREE_FAILED):
                mismatches.append({"transfer_id": tid,
                                   "fields": _differences(a, b, _AGREE_FAILED)})
            elif _differences(a, b):
                out["cancelled"].append(tid)
            else:
                matched += 1
            continue
        diff = _differences(a, b)
        if diff:
            mismatches.append({"transfer_id": tid, "fields": diff})
        elif a.outcome in UNACKNOWLEDGED:
            out["receipt_lost"].append(tid)
        else:
            matched += 1
    return Reconciliation(teacher_id=t_id, student_id=s_id, matched=matched,
                          mismatches=tuple(mismatches),
                          **{k: tuple(v) for k, v in out.items()})


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): v2 for k, v2 in v.items()}
    if isinstance(v, tuple):
        return list(v)
    return v
