"""A ledger row (:class:`LedgerEntry`) and the chain rule that links the rows.

Both peers of a transfer write rows under its ``transfer_id``; rows are never updated or
deleted, so a transfer's state is its newest row (docs/protocol.md §4.5, delivery receipts):

========== ========= ================================================================
outcome    written by meaning
========== ========= ================================================================
error      both      refused (``granted`` is ``{}``) or failed; final
served     teacher   the reply was built and recorded (``reply_sha256``) and is being sent
delivered  teacher   the student acknowledged that reply (a receipt with its sha256)
delivered  student   the reply arrived, passed every check and was recorded
abandoned  teacher   no receipt came within the receipt window (student gone, link cut,
                     teacher restarted); a late receipt still appends ``delivered``
ok         both      ledgers of schema 1 (before receipts): delivered, unacknowledged
========== ========= ================================================================

A student's ``delivered`` row may be followed by a second ``delivered`` row of the same
transfer carrying its ``verdict`` (accept, down-weight, refuse) and ``evidence``: the trust
checks it ran on the samples (docs/security.md, "A lying teacher").

Only ``delivered`` (and schema-1 ``ok``) rows count as delivered in
:meth:`~owdl_mesh.ledger.Ledger.totals`;
``served``/``abandoned`` transfers are "sent, not acknowledged".

Chain rule
----------
Row ``i`` stores ``hash_i = sha256(hash_{i-1} || canonical_json(row_i))`` as hex, with
``hash_0`` = 64 zeros and ``canonical_json`` = UTF-8 JSON with sorted keys, no spaces, of
every column except ``seq`` and ``hash`` (``prev_hash`` included), where ``reply_sha256``
is left out when it is NULL (so rows written under schema 1, which had no such column, keep
their hashes). Editing, deleting or
reordering any committed row breaks the chain at that row, which :meth:`Ledger.verify`
reports with :class:`~owdl_mesh.errors.LedgerTampered`. Removing the newest rows is caught
by ``meta``'s row count and head hash unless ``meta`` was rewritten too; :func:`reconcile`
against the other side catches that.
"""


from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from owdl_mesh.errors import LedgerError

if TYPE_CHECKING:  # the ledger stays below transfer at run time; it only reads results
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.runner import TransferResult

__all__ = ["LedgerEntry", "GENESIS", "ROLES", "OUTCOMES", "DELIVERED", "UNACKNOWLEDGED",
           "COLUMNS", "OPTIONAL_COLUMNS", "JSON_COLUMNS", "VERDICTS", "chain_hash",
           "canonical_row", "entry_from_row"]

#: The ``prev_hash`` of the first row.
GENESIS = "0" * 64

#: Which side of a transfer wrote a row.
ROLES = ("teacher", "student")

#: What a row says happened (the table above).
OUTCOMES = ("ok", "error", "served", "delivered", "abandoned")

#: Outcomes that mean the samples reached the student (``ok``: schema-1 rows).
DELIVERED = ("delivered", "ok")

#: Teacher outcomes of a reply sent but not acknowledged.
UNACKNOWLEDGED = ("served", "abandoned")

#: The columns of a row, in their table order (``seq`` and ``hash`` aside).
COLUMNS = (
    "transfer_id", "time", "role", "robot_id", "teacher_id", "student_id", "questioner",
    "questioner_sha256", "requested", "granted", "questions_used", "samples", "per_class",
    "bytes", "layers", "outcome", "error_code", "error_message", "prev_hash", "reply_sha256",
    "feature_space", "request_bytes", "verdict", "evidence",
)

#: Columns left out of a row's canonical JSON when NULL (added after schema 1), so rows
#: written before a column existed keep their hashes.
OPTIONAL_COLUMNS = ("reply_sha256", "feature_space", "request_bytes", "verdict", "evidence")

#: Columns stored as JSON text.
JSON_COLUMNS = ("requested", "granted", "per_class", "layers", "evidence")

#: Verdicts a student's row may carry (its trust checks on the samples it bought).
VERDICTS = ("accept", "down-weight", "refuse")


@dataclass(frozen=True, kw_only=True)
class LedgerEntry:
    """One side's record of one transfer.

    ``robot_id`` is the robot that wrote the row (the teacher's id on the teacher's side).
    ``requested``/``granted`` are :meth:`Budget.to_dict` maps (``{}`` when the request never
    got that far); ``per_class`` maps class id → samples returned; ``bytes`` is the encoded
    reply size (``SampleSet.count_bytes``, the same code that serialised it); ``layers`` the
    isolation layers the questioner ran under (teacher side; the student copies what the
    teacher reported); ``reply_sha256`` the sha256 of the encoded sample set as sent (teacher)
    or received (student), the value a delivery receipt carries.

    Schema 3 adds (each NULL where it does not apply, and then outside the row's hash):
    ``feature_space``, the digest of the feature space the teacher's card declared
    (:mod:`owdl_mesh.localizers.feature_space`); ``request_bytes``, the encoded size of what
    the request carried (questioner source and parameters); and, on a student's rows only,
    ``verdict`` (one of :data:`VERDICTS`) with ``evidence``, the trust checks' findings
    (a JSON map: check name → measured figures and threshold), written as a follow-up row of
    the ``delivered`` one once the student has judged the samples.
    """

    transfer_id: str
    role: str
    robot_id: str
    teacher_id: str
    student_id: str
    questioner: str
    questioner_sha256: str
    outcome: str
    requested: dict[str, Any] = field(default_factory=dict)
    granted: dict[str, Any] = field(default_factory=dict)
    questions_used: int = 0
    samples: int = 0
    per_class: dict[int, int] = field(default_factory=dict)
    bytes: int = 0
    layers: tuple[str, ...] = ()
    error_code: str | None = None
    error_message: str | None = None
    reply_sha256: str | None = None
    feature_space: str | None = None
    request_bytes: int | None = None
    verdict: str | None = None
    evidence: dict[str, Any] | None = None
    time: float = field(default_factory=time.time)
    seq: int | None = None
    hash: str | None = None

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise LedgerError(f"ledger role must be one of {ROLES} (got {self.role!r})")
        if self.outcome not in OUTCOMES:
            raise LedgerError(f"ledger outcome must be one of {OUTCOMES} (got {self.outcome!r})")
        if self.outcome in ("error", "abandoned") and not self.error_code:
            raise LedgerError(f"an {self.outcome} row needs an error_code")
        if self.verdict is not None and self.verdict not in VERDICTS:
            raise LedgerError(f"ledger verdict must be one of {VERDICTS} (got {self.verdict!r})")
        object.__setattr__(self, "per_class", {int(k): int(v) for k, v in self.per_class.items()})
        object.__setattr__(self, "layers", tuple(self.layers))

    @classmethod
    def from_result(cls, result: TransferResult, *, role: str, transfer_id: str, robot_id: str,
                    teacher_id: str, student_id: str, requested: Budget,
                    feature_space: str | None = None,
                    request_bytes: int | None = None) -> LedgerEntry:
        """The row ``role`` writes for ``result`` (either side of one transfer, same fields).

        ``granted`` is the granted budget, or ``{}`` when the transfer was refused before a
        grant; ``samples``/``per_class`` count what the result carries; ``feature_space``
        the digest on the teacher's card; ``request_bytes`` what the request carried
        (:func:`owdl_mesh.service.envelope.request_bytes`).
        """
        s = result.samples if result.ok else None
        delivered = "served" if role == "teacher" else "delivered"
        # the fields the result names for the ledger (TransferResult's own definitions: the
        # field metadata, read without importing the transfer layer)
        shared = {f.metadata["ledger"]: getattr(result, f.name)
                  for f in dataclasses.fields(result) if f.metadata.get("ledger")}
        if not result.ok:
            shared["reply_sha256"] = None  # a failed transfer delivered no reply to name
        return cls(transfer_id=transfer_id, role=role, robot_id=robot_id, teacher_id=teacher_id,
                   student_id=student_id, outcome=delivered if result.ok else "error",
                   requested=requested.to_dict(),
                   granted=result.budget.to_dict() if result.granted else {},
                   samples=len(s) if s is not None else 0,
                   per_class=s.per_class_counts() if s is not None else {},
                   error_code=result.error_code or (None if result.ok else "error"),
                   feature_space=feature_space, request_bytes=request_bytes, **shared)

    def follow_up(self, outcome: str, *, error_code: str | None = None,
                  error_message: str | None = None) -> LedgerEntry:
        """The next row of this transfer (same fields, a new ``outcome`` and time)."""
        return dataclasses.replace(self, outcome=outcome, error_code=error_code,
                                   error_message=error_message, time=time.time(), seq=None,
                                   hash=None)

    def judged(self, verdict: str, evidence: dict[str, Any]) -> LedgerEntry:
        """The student's verdict row on this delivered transfer (same outcome and fields).

        A refused transfer stays ``delivered``: it was bought and paid for, so both ledgers
        keep agreeing on it; the verdict says whether the student learned from it.
        """
        if self.role != "student" or not self.delivered:
            raise LedgerError(f"only a student's delivered row is judged (got a {self.role} "
                              f"{self.outcome} row)")
        return dataclasses.replace(self, verdict=verdict, evidence=evidence, time=time.time(),
                                   seq=None, hash=None)

    @property
    def delivered(self) -> bool:
        """Whether this row says the samples reached the student."""
        return self.outcome in DELIVERED

    def _row(self, prev_hash: str) -> dict[str, Any]:
        row = {c: getattr(self, c) for c in COLUMNS if c != "prev_hash"
               and not (c in OPTIONAL_COLUMNS and getattr(self, c) is None)}
        row["prev_hash"] = prev_hash
        row["per_class"] = {str(k): v for k, v in sorted(self.per_class.items())}
        row["layers"] = list(self.layers)
        return row

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["per_class"] = {str(k): v for k, v in sorted(self.per_class.items())}
        d["layers"] = list(self.layers)
        return d


def entry_from_row(row: dict[str, Any], seq: int, h: str) -> LedgerEntry:
    """The entry of a decoded row (its JSON columns parsed) at ``seq`` with hash ``h``."""
    fields: dict[str, Any] = {c: row.get(c) for c in COLUMNS if c != "prev_hash"}
    fields["per_class"] = {int(k): int(v) for k, v in row["per_class"].items()}
    fields["layers"] = tuple(row["layers"])
    return LedgerEntry(**fields, seq=seq, hash=h)


def canonical_row(row: dict[str, Any]) -> bytes:
    """A row's canonical JSON (the chain rule's ``canonical_json``)."""
    return json.dumps(row, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode("utf-8")


def chain_hash(prev_hash: str, row: dict[str, Any]) -> str:
    """``sha256(prev_hash || canonical_json(row))`` as hex (the module's chain rule)."""
    return hashlib.sha256(prev_hash.encode("ascii") + canonical_row(row)).hexdigest()
