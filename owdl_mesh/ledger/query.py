"""One row per transfer: what a ledger says each transfer spent and got (``owdl audit --transfers``).

A ledger holds several rows per transfer (a teacher's ``served`` then ``delivered``); an
auditor asks about transfers. :func:`transfer_rows` folds each transfer's rows into one
:class:`TransferRow`: when it started (its first row), its state (its newest row, as
:meth:`~owdl_mesh.ledger.Ledger.states` reads it), what was asked and granted, what the
questioner used (questions, including those of a transfer that failed: the teacher records
them, and the student copies what the teacher reported) and what came back.

Filters: ``since`` (a POSIX time; rows of transfers that started earlier are left out),
``peer`` (the other robot: the student on a teacher's rows, the teacher on a student's) and
``role``. Fields the ledger's schema does not have (``verdict``, ``evidence``,
``feature_space``, ``request_bytes`` before schema 3) are ``None``.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from owdl_mesh.errors import ConfigError
from owdl_mesh.ledger.entry import DELIVERED, UNACKNOWLEDGED, LedgerEntry
from owdl_mesh.ledger.store import Ledger

__all__ = ["TransferRow", "transfer_rows", "parse_since", "status_of"]

#: Columns a newer ledger schema may add; read when the row has them, else ``None``.
OPTIONAL_FIELDS = ("verdict", "evidence", "feature_space", "request_bytes")


def status_of(entry: LedgerEntry) -> str:
    """``delivered``, ``unacknowledged`` (sent, no receipt) or ``failed``, from a transfer's state."""
    if entry.outcome in DELIVERED:
        return "delivered"
    if entry.outcome in UNACKNOWLEDGED:
        return "unacknowledged"
    return "failed"


@dataclass(frozen=True, kw_only=True)
class TransferRow:
    """One transfer as one side's ledger records it (see the module docstring)."""

    transfer_id: str
    started: float
    updated: float
    role: str
    robot_id: str
    peer: str
    teacher_id: str
    student_id: str
    questioner: str
    questioner_sha256: str
    status: str
    outcome: str
    requested: dict[str, Any]
    granted: dict[str, Any]
    questions_used: int
    samples: int
    per_class: dict[int, int]
    bytes: int
    error_code: str | None
    error_message: str | None
    rows: int
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: times as POSIX seconds and ISO 8601 UTC, ``per_class`` keys as strings."""
        return {"transfer_id": self.transfer_id, "started": self.started,
                "started_utc": iso_utc(self.started), "updated": self.updated,
                "updated_utc": iso_utc(self.updated), "role": self.role,
                "robot_id": self.robot_id, "peer": self.peer, "teacher_id": self.teacher_id,
                "student_id": self.student_id, "questioner": self.questioner,
                "questioner_sha256": self.questioner_sha256, "status": self.status,
                "outcome": self.outcome, "requested": self.requested, "granted": self.granted,
                "questions_used": self.questions_used, "samples": self.samples,
                "per_class": {str(k): v for k, v in sorted(self.per_class.items())},
                "bytes": self.bytes, "error_code": self.error_code,
                "error_message": self.error_message, "rows": self.rows,
                **{k: self.extra.get(k) for k in OPTIONAL_FIELDS}}


def iso_utc(t: float) -> str:
    """``t`` (POSIX seconds) as ``2026-12-19T21:03:19Z``."""
    return datetime.fromtimestamp(t, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


_AGO = re.compile(r"^(?P<n>\d+(?:\.\d+)?)(?P<unit>[smhd])$")
_UNIT_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}


def parse_since(text: str, *, now: float | None = None) -> float:
    """A ``--since`` value as POSIX seconds.

    Accepts a duration back from now (``90s``, ``30m``, ``2h``, ``7d``), an ISO 8601 date or
    time (``2026-12-19``, ``2026-12-19T21:00``, ``2026-12-19 21:00:00``; UTC unless it
    carries an offset), or POSIX seconds. Raises :class:`~owdl_mesh.errors.ConfigError`
    naming the forms otherwise.
    """
    text = text.strip()
    m = _AGO.match(text)
    if m:
        return (time.time() if now is None else now) - float(m["n"]) * _UNIT_S[m["unit"]]
    try:
        return float(text)
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"--since takes a duration back from now (30m, 2h, 7d), an ISO date or "
                          f"time (2026-12-19, 2026-12-19T21:00, UTC unless it has an offset) or "
                          f"POSIX seconds (got {text!r})") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def transfer_rows(ledger: Ledger, *, since: float | None = None, peer: str | None = None,
                  role: str | None = None) -> list[TransferRow]:
    """Every transfer of ``ledger`` as one :class:`TransferRow`, oldest first (by start).

    Not verified: call :meth:`Ledger.verify` first (``owdl audit`` does).
    """
    first: dict[tuple[str, str], LedgerEntry] = {}
    last: dict[tuple[str, str], LedgerEntry] = {}
    count: dict[tuple[str, str], int] = {}
    extra: dict[tuple[str, str], dict[str, Any]] = {}
    for e in ledger.entries():
        key = (e.role, e.transfer_id)
        first.setdefault(key, e)
        last[key] = e
        count[key] = count.get(key, 0) + 1
        # a verdict is written as a follow-up row; the newest value of each field holds
        extra.setdefault(key, {}).update({k: getattr(e, k) for k in OPTIONAL_FIELDS
                                          if getattr(e, k, None) is not None})
    out = []
    for key, e in last.items():
        other = e.student_id if e.role == "teacher" else e.teacher_id
        start = first[key].time
        if (since is not None and start < since) or (peer is not None and other != peer) \
                or (role is not None and e.role != role):
            continue
        out.append(TransferRow(
            transfer_id=e.transfer_id, started=start, updated=e.time, role=e.role,
            robot_id=e.robot_id, peer=other, teacher_id=e.teacher_id, student_id=e.student_id,
            questioner=e.questioner, questioner_sha256=e.questioner_sha256, status=status_of(e),
            outcome=e.outcome, requested=dict(e.requested), granted=dict(e.granted),
            questions_used=e.questions_used, samples=e.samples, per_class=dict(e.per_class),
            bytes=e.bytes,
            error_code=e.error_code, error_message=e.error_message, rows=count[key],
            extra=extra[key]))
    out.sort(key=lambda r: (r.started, r.transfer_id))
    return out
