"""A durable, tamper-evident record of knowledge transfers (issue 5, DESIGN.md §3.2).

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

Only ``delivered`` (and schema-1 ``ok``) rows count as delivered in :meth:`Ledger.totals`;
``served``/``abandoned`` transfers are "sent, not acknowledged".

Storage
-------
One SQLite file in WAL mode with ``synchronous=FULL``: a row is either committed whole or
absent, so a peer killed mid-write (SIGKILL, power cut after fsync) leaves a ledger whose
chain still verifies. Every commit (the schema's and each row's) is followed by a full WAL
checkpoint, so a committed row is in the main ``.db`` file, not only in ``-wal``: losing
the ``-wal``/``-shm`` files, or copying the ``.db`` alone, loses no committed row (about
0.7 ms more per append here, docs/deployment.md §5). :meth:`Ledger.export` writes a
self-contained copy with SQLite's backup API. Several processes may append to one file
(``BEGIN IMMEDIATE`` serialises them); within a process a :class:`Ledger` is safe to share
between threads.

Opening for writing verifies the whole chain, compares it with the row count and head
hash kept in ``meta`` (updated in each row's transaction) and runs SQLite's integrity check
(:meth:`Ledger.integrity`: an index damaged below the rows, :class:`~owdl_mesh.errors.LedgerCorrupt`):
a writable ledger never opens
on a broken chain, on lost newest rows, or on a file that exists but holds no ledger
tables, so a peer never silently starts a fresh chain where rows were
(:class:`~owdl_mesh.errors.LedgerTampered` / :class:`~owdl_mesh.errors.LedgerError`,
whose message gives the recovery).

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
import logging
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from owdl_mesh.errors import LedgerCorrupt, LedgerError, LedgerTampered

if TYPE_CHECKING:  # the ledger stays below transfer at run time; it only reads results
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.runner import TransferResult

__all__ = ["LEDGER_SCHEMA_VERSION", "GENESIS", "VERDICTS", "LedgerEntry", "Ledger",
           "Reconciliation", "reconcile"]

log = logging.getLogger("owdl_mesh.ledger")

LEDGER_SCHEMA_VERSION = 3
GENESIS = "0" * 64
RECOVERY = ("Recovery (docs/deployment.md §5): keep the file as evidence (`owdl audit` it, "
            "reconcile it against the other side's ledger), move it aside and start the peer "
            "on a new --ledger file.")
ROLES = ("teacher", "student")
OUTCOMES = ("ok", "error", "served", "delivered", "abandoned")
#: Outcomes that mean the samples reached the student (``ok``: schema-1 rows).
DELIVERED = ("delivered", "ok")
#: Teacher outcomes of a reply sent but not acknowledged.
UNACKNOWLEDGED = ("served", "abandoned")

_COLUMNS = (
    "transfer_id", "time", "role", "robot_id", "teacher_id", "student_id", "questioner",
    "questioner_sha256", "requested", "granted", "questions_used", "samples", "per_class",
    "bytes", "layers", "outcome", "error_code", "error_message", "prev_hash", "reply_sha256",
    "feature_space", "request_bytes", "verdict", "evidence",
)
#: Columns left out of a row's canonical JSON when NULL (added after schema 1), so rows
#: written before a column existed keep their hashes.
_OPTIONAL = ("reply_sha256", "feature_space", "request_bytes", "verdict", "evidence")
#: Columns added by schema 3 (``ALTER TABLE ADD COLUMN``; SQL type of each).
_ADDED_3 = {"feature_space": "TEXT", "request_bytes": "INTEGER", "verdict": "TEXT",
            "evidence": "TEXT"}
_JSON_COLUMNS = ("requested", "granted", "per_class", "layers", "evidence")
#: Verdicts a student's row may carry (its trust checks on the samples it bought).
VERDICTS = ("accept", "down-weight", "refuse")

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS transfers (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    transfer_id TEXT NOT NULL,
    time REAL NOT NULL,
    role TEXT NOT NULL CHECK (role IN ('teacher', 'student')),
    robot_id TEXT NOT NULL,
    teacher_id TEXT NOT NULL,
    student_id TEXT NOT NULL,
    questioner TEXT NOT NULL,
    questioner_sha256 TEXT NOT NULL,
    requested TEXT NOT NULL,
    granted TEXT NOT NULL,
    questions_used INTEGER NOT NULL,
    samples INTEGER NOT NULL,
    per_class TEXT NOT NULL,
    bytes INTEGER NOT NULL,
    layers TEXT NOT NULL,
    outcome TEXT NOT NULL CHECK (outcome IN ({", ".join(f"'{o}'" for o in OUTCOMES)})),
    error_code TEXT,
    error_message TEXT,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL UNIQUE,
    reply_sha256 TEXT,
    feature_space TEXT,
    request_bytes INTEGER,
    verdict TEXT,
    evidence TEXT
);
CREATE INDEX IF NOT EXISTS transfers_tid ON transfers (transfer_id);
INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', '{LEDGER_SCHEMA_VERSION}');
"""
# Schema 1 → 2: the outcome CHECK gains the receipt states and the table gains reply_sha256.
# SQLite cannot alter a CHECK, so the table is rebuilt in one transaction; every row keeps
# its seq, columns and hash (reply_sha256 NULL is outside the canonical JSON).
_MIGRATE_1_2 = _SCHEMA.split("CREATE INDEX")[0].replace(
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);", "").replace(
    "CREATE TABLE IF NOT EXISTS transfers", "CREATE TABLE transfers_v2") + f"""
INSERT INTO transfers_v2 (seq, {", ".join(c for c in _COLUMNS if c not in _OPTIONAL)}, hash)
    SELECT seq, {", ".join(c for c in _COLUMNS if c not in _OPTIONAL)}, hash FROM transfers;
DROP TABLE transfers;
ALTER TABLE transfers_v2 RENAME TO transfers;
CREATE INDEX IF NOT EXISTS transfers_tid ON transfers (transfer_id);
UPDATE meta SET value = '3' WHERE key = 'schema_version';
"""
# Schema 2 → 3: four NULL-able columns (feature space, request bytes, the student's verdict
# and its evidence); no CHECK changes, so ALTER TABLE suffices and every row keeps its hash.
_MIGRATE_2_3 = "".join(f"ALTER TABLE transfers ADD COLUMN {c} {t};\n" for c, t in _ADDED_3.items()
                       ) + "UPDATE meta SET value = '3' WHERE key = 'schema_version';\n"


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
        sha = result.extra.get("reply_sha256") if result.ok else None
        return cls(transfer_id=transfer_id, role=role, robot_id=robot_id, teacher_id=teacher_id,
                   student_id=student_id, questioner=result.questioner,
                   questioner_sha256=result.questioner_sha256,
                   outcome=delivered if result.ok else "error", requested=requested.to_dict(),
                   granted=result.budget.to_dict() if result.granted else {},
                   questions_used=result.questions_used, samples=len(s) if s is not None else 0,
                   per_class=s.per_class_counts() if s is not None else {},
                   bytes=result.reply_bytes, layers=result.layers,
                   error_code=result.error_code or (None if result.ok else "error"),
                   error_message=result.error_message,
                   reply_sha256=sha if isinstance(sha, str) else None, feature_space=feature_space,
                   request_bytes=request_bytes)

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
        row = {c: getattr(self, c) for c in _COLUMNS if c != "prev_hash"
               and not (c in _OPTIONAL and getattr(self, c) is None)}
        row["prev_hash"] = prev_hash
        row["per_class"] = {str(k): v for k, v in sorted(self.per_class.items())}
        row["layers"] = list(self.layers)
        return row

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["per_class"] = {str(k): v for k, v in sorted(self.per_class.items())}
        d["layers"] = list(self.layers)
        return d


def _entry(row: dict[str, Any], seq: int, h: str) -> LedgerEntry:
    fields: dict[str, Any] = {c: row.get(c) for c in _COLUMNS if c != "prev_hash"}
    fields["per_class"] = {int(k): int(v) for k, v in row["per_class"].items()}
    fields["layers"] = tuple(row["layers"])
    return LedgerEntry(**fields, seq=seq, hash=h)


def _canonical(row: dict[str, Any]) -> bytes:
    return json.dumps(row, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode("utf-8")


def chain_hash(prev_hash: str, row: dict[str, Any]) -> str:
    """``sha256(prev_hash || canonical_json(row))`` as hex (the module's chain rule)."""
    return hashlib.sha256(prev_hash.encode("ascii") + _canonical(row)).hexdigest()


class Ledger:
    """An append-only, hash-chained transfer ledger in one SQLite file.

    Parameters
    ----------
    path:
        The database file (created with its parent folder if missing).
    readonly:
        Open for reading only (``owdl audit``); appends raise :class:`LedgerError`.
    """

    def __init__(self, path: str | Path, *, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        self._lock = threading.Lock()
        try:
            if readonly:
                if not self.path.is_file():
                    raise LedgerError(f"ledger {self.path} does not exist")
                self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True,
                                           check_same_thread=False, timeout=30.0)
            else:
                existed = self.path.is_file() and self.path.stat().st_size > 0
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0,
                                           isolation_level=None)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                if existed and not self._has_meta():
                    self._db.close()
                    raise LedgerError(
                        f"ledger {self.path} exists but holds no ledger tables (its rows may "
                        f"have lived only in a lost -wal file); not starting a fresh chain over "
                        f"it. {RECOVERY}")
                self._db.executescript(_SCHEMA)
                self._checkpoint()
            version = self._db.execute(
                "SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.Error as exc:
            raise LedgerError(f"cannot open ledger {self.path}: {exc}"
                              + ("" if readonly else f". {RECOVERY}")) from None
        self.schema_version = int(version[0]) if version is not None else None
        if self.schema_version in (1, 2) and not readonly:
            self._migrate(self.schema_version)
        elif self.schema_version not in (1, 2, LEDGER_SCHEMA_VERSION):
            self._db.close()
            raise LedgerError(f"ledger {self.path} has schema version "
                              f"{version[0] if version else None!r} (expected 1 to "
                              f"{LEDGER_SCHEMA_VERSION}); a newer owdl wrote it")
        if not readonly:
            try:
                self.verify()
            except LedgerError as exc:
                self._db.close()
                raise type(exc)(f"{exc}; refusing to append to it. {RECOVERY}") from None

    def _migrate(self, version: int) -> None:
        """Upgrade a schema-1 or -2 table to the current schema; rows and hashes unchanged.

        Schema 1 → 3 rebuilds the table (receipt states change the outcome CHECK); 2 → 3
        adds the NULL-able columns of :data:`_ADDED_3`.
        """
        try:
            self.verify()  # never migrate (and so bless) a broken chain
        except LedgerError as exc:
            self._db.close()
            raise type(exc)(f"{exc}; refusing to append to it. {RECOVERY}") from None
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for stmt in (_MIGRATE_1_2 if version == 1 else _MIGRATE_2_3).split(";"):
                    if stmt.strip():
                        self._db.execute(stmt)
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
        except sqlite3.Error as exc:
            self._db.close()
            raise LedgerError(f"cannot upgrade ledger {self.path} to schema "
                              f"{LEDGER_SCHEMA_VERSION}: {exc}; the file is unchanged") from None
        self._checkpoint()
        self.schema_version = LEDGER_SCHEMA_VERSION
        log.info("ledger %s: upgraded from schema %d to %d", self.path, version,
                 LEDGER_SCHEMA_VERSION)

    def _select(self, where: str = "") -> str:
        # a read-only audit of an older file: the columns it lacks read as NULL
        missing = set(_OPTIONAL) if self.schema_version == 1 else (
            set(_ADDED_3) if self.schema_version == 2 else set())
        cols = [f"NULL AS {c}" if c in missing else c for c in _COLUMNS]
        return f"SELECT seq, {', '.join(cols)}, hash FROM transfers {where} ORDER BY seq"

    def _has_meta(self) -> bool:
        return self._db.execute("SELECT 1 FROM sqlite_master WHERE type='table' "
                                "AND name='meta'").fetchone() is not None

    def _checkpoint(self) -> None:
        # copy the WAL into the main file now, so the .db alone holds every committed row
        try:
            busy, wal, done = self._db.execute("PRAGMA wal_checkpoint(FULL)").fetchone()
        except sqlite3.Error as exc:  # the row is committed (in the WAL): not a failed append
            log.warning("ledger %s: checkpoint failed (%s); the rows are committed in the WAL "
                        "and the next append retries", self.path, exc)
            return
        if busy or done < wal:
            log.warning("ledger %s: checkpoint incomplete (%s of %s WAL frames; a reader held "
                        "it); the rows are committed and the next append retries", self.path,
                        done, wal)

    # -- lifecycle -------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Ledger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writing ---------------------------------------------------------------------
    def append(self, entry: LedgerEntry) -> LedgerEntry:
        """Commit ``entry`` as the next row of the chain; returns it with ``seq`` and ``hash``.

        The read of the previous hash and the insert are one ``BEGIN IMMEDIATE``
        transaction, so concurrent writers (threads or processes) cannot fork the chain.
        """
        if self.readonly:
            raise LedgerError(f"ledger {self.path} is open read-only")
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    last = self._db.execute(
                        "SELECT hash FROM transfers ORDER BY seq DESC LIMIT 1").fetchone()
                    prev = last[0] if last else GENESIS
                    row = entry._row(prev)
                    h = chain_hash(prev, row)
                    values = [json.dumps(row[c], sort_keys=True, separators=(",", ":"))
                              if c in _JSON_COLUMNS and c in row else row.get(c)
                              for c in _COLUMNS]
                    cur = self._db.execute(
                        f"INSERT INTO transfers ({', '.join(_COLUMNS)}, hash) "
                        f"VALUES ({', '.join('?' * (len(_COLUMNS) + 1))})", [*values, h])
                    seq = cur.lastrowid
                    self._db.execute("INSERT OR IGNORE INTO meta (key, value) "
                                     "VALUES ('robot', ?)", (entry.robot_id,))
                    # the row count moves by one: counting the table on every append read
                    # every page (O(rows) per append, and a page cache that grew with it)
                    if self._db.execute("UPDATE meta SET value = CAST(value AS INTEGER) + 1 "
                                        "WHERE key = 'rows'").rowcount == 0:
                        self._db.execute("INSERT INTO meta (key, value) VALUES ('rows', "
                                         "(SELECT COUNT(*) FROM transfers))")
                    self._db.execute("INSERT INTO meta (key, value) VALUES ('head', ?) "
                                     "ON CONFLICT (key) DO UPDATE SET value = excluded.value", (h,))
                    self._db.execute("COMMIT")
                except BaseException:
                    # SQLite has already rolled back after SQLITE_FULL/IOERR; a ROLLBACK then
                    # fails ("no transaction is active") and would hide the real cause
                    if self._db.in_transaction:
                        try:
                            self._db.execute("ROLLBACK")
                        except sqlite3.Error:
                            log.exception("ledger %s: rollback failed", self.path)
                    raise
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot append to ledger {self.path}: {exc} "
                                  f"({getattr(exc, 'sqlite_errorname', type(exc).__name__)}); "
                                  f"the row was not written") from None
            self._checkpoint()
        return dataclasses.replace(entry, seq=seq, hash=h)

    # -- reading ---------------------------------------------------------------------
    def _read(self) -> tuple[list[tuple[Any, ...]], dict[str, str]]:
        """Every row and the ``meta`` map, from one read transaction (one snapshot)."""
        with self._lock:
            try:
                self._db.execute("BEGIN")
                try:
                    rows = self._db.execute(self._select()).fetchall()
                    meta = dict(self._db.execute("SELECT key, value FROM meta").fetchall())
                finally:
                    self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot read ledger {self.path}: {exc}") from None
        return rows, meta

    def _rows(self, rows: list[tuple[Any, ...]] | None = None
              ) -> Iterator[tuple[dict[str, Any], int, str]]:
        for r in self._read()[0] if rows is None else rows:
            seq, *vals, h = r
            row = dict(zip(_COLUMNS, vals))
            for c in _OPTIONAL:
                if row[c] is None:
                    del row[c]
            for c in _JSON_COLUMNS:
                if c not in row:
                    continue
                try:
                    row[c] = json.loads(row[c])
                except (TypeError, ValueError):
                    raise LedgerTampered(f"ledger {self.path} row {seq}: column {c} is not JSON") from None
            yield row, seq, h

    def entries(self) -> list[LedgerEntry]:
        """All rows, oldest first (not verified; call :meth:`verify` for that)."""
        return [_entry(row, seq, h) for row, seq, h in self._rows()]

    def state(self, transfer_id: str, role: str) -> LedgerEntry | None:
        """The newest row of one transfer on ``role``'s side (indexed; :meth:`states` for all)."""
        with self._lock:
            try:
                rows = self._db.execute(self._select("WHERE transfer_id = ? AND role = ?"),
                                        (transfer_id, role)).fetchall()
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot read ledger {self.path}: {exc}") from None
        last = list(self._rows(rows[-1:]))
        return _entry(*last[0]) if last else None

    def row_count(self) -> int:
        """How many rows the ledger holds (one ``COUNT``, unverified: for metrics)."""
        with self._lock:
            try:
                return int(self._db.execute("SELECT COUNT(*) FROM transfers").fetchone()[0])
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot read ledger {self.path}: {exc}") from None

    @property
    def robot_id(self) -> str | None:
        """The robot that owns this ledger: ``meta``'s ``robot`` (set by the first append),
        else the one ``robot_id`` of its rows (older ledgers); ``None`` when it is empty."""
        rows, meta = self._read()
        if "robot" in meta:
            return meta["robot"]
        ids = {r[1 + _COLUMNS.index("robot_id")] for r in rows}
        return ids.pop() if len(ids) == 1 else None

    def has_transfer(self, transfer_id: str, role: str | None = None) -> bool:
        """Whether a row with ``transfer_id`` (and ``role``, if given) exists (indexed)."""
        q = "SELECT 1 FROM transfers WHERE transfer_id = ?" + (" AND role = ?" if role else "")
        with self._lock:
            try:
                row = self._db.execute(q + " LIMIT 1", (transfer_id, role) if role else (transfer_id,)).fetchone()
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot read ledger {self.path}: {exc}") from None
        return row is not None

    def verify(self) -> int:
        """Check the whole chain; returns the number of rows.

        Raises
        ------
        LedgerTampered
            At the first row whose ``prev_hash`` or ``hash`` does not follow the chain rule,
            naming the row's ``seq``.
        """
        rows, meta = self._read()
        prev = GENESIS
        n = 0
        for row, seq, h in self._rows(rows):
            if row["prev_hash"] != prev:
                raise LedgerTampered(f"ledger {self.path} row {seq}: prev_hash does not match "
                                     f"the previous row (expected {prev[:12]}…, got "
                                     f"{str(row['prev_hash'])[:12]}…): a row was removed or reordered")
            want = chain_hash(prev, row)
            if want != h:
                raise LedgerTampered(f"ledger {self.path} row {seq}: contents do not match "
                                     f"its hash (expected {want[:12]}…, got {str(h)[:12]}…)")
            prev = h
            n += 1
        if "rows" in meta and (int(meta["rows"]) != n or meta.get("head") != prev):
            # (a ledger written before meta kept the head has no "rows"; its next append adds it)
            raise LedgerTampered(
                f"ledger {self.path} row {n + 1}: meta records {meta['rows']} rows ending in "
                f"{str(meta.get('head'))[:12]}…, the file holds {n} ending in {prev[:12]}…: "
                f"the newest rows were lost or removed")
        problems = self.integrity()
        if problems:
            raise LedgerCorrupt(
                f"ledger {self.path}: its {n} rows' hash chain verifies, but SQLite's integrity "
                f"check found {len(problems)} problem(s) in the file: "
                f"{'; '.join(problems[:3])}{' …' if len(problems) > 3 else ''} (lookups by "
                f"transfer id may return wrong rows). Recovery (docs/deployment.md §5): stop "
                f"the peer, copy the file and rebuild its indexes on the copy (python3 -c "
                f"\"import sqlite3; sqlite3.connect('COPY.db').execute('REINDEX')\"), then "
                f"`owdl audit` the copy")
        return n

    def integrity(self) -> list[str]:
        """What SQLite's ``PRAGMA integrity_check`` finds wrong with the file (``[]``: nothing).

        The hash chain covers the rows as a table scan reads them; this covers the rest of
        the file — above all the ``transfers_tid`` index, through which a receipt, a
        reused-id check and :meth:`state` find a transfer (a corrupted index answers those
        with the wrong row, or none, while the chain still verifies). Every entry of every
        index is checked against its table (``quick_check`` does not, and passes an index
        that lost entries): 6.1 s for 100,000 rows (44 MB) on a 2-core box at load average
        40, against 1.3 s for ``quick_check``. :meth:`verify` runs it, so ``owdl audit`` and
        every open for writing do.
        """
        with self._lock:
            try:
                found = [str(r[0]) for r in self._db.execute("PRAGMA integrity_check(20)")]
            except sqlite3.Error as exc:
                return [f"the check itself failed: {exc}"]
        return [] if found == ["ok"] else found

    def secret(self, name: str) -> bytes:
        """A random 32-byte key kept in this ledger's ``meta`` (made on first use).

        Outside the hash chain and never in a row; the student's inbox authenticates its
        records with ``secret("inbox")`` (:mod:`owdl_mesh.service.inbox`), so a record
        only the student's own ledger can vouch for. A copy of the file (``export``) holds
        the key too. A read-only ledger that has none raises :class:`LedgerError`.
        """
        key = f"secret:{name}"
        with self._lock:
            try:
                if not self.readonly:
                    self._db.execute("INSERT OR IGNORE INTO meta (key, value) VALUES (?, ?)",
                                     (key, secrets.token_hex(32)))
                row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot read or keep a key in ledger {self.path}: {exc}") from None
            if not self.readonly:
                self._checkpoint()  # in the .db itself, like every committed row
        if row is None:
            raise LedgerError(f"ledger {self.path} holds no {name!r} key")
        return bytes.fromhex(row[0])

    def export(self, dest: str | Path) -> int:
        """Copy the ledger to ``dest`` with SQLite's backup API; returns its verified rows.

        Safe while peers append (the backup is one consistent snapshot). The copy is one
        self-contained file (rollback journal, no ``-wal``), verified after writing.
        ``dest`` must not exist.
        """
        dest = Path(dest)
        if dest.exists():
            raise LedgerError(f"export target {dest} already exists (expected a new file)")
        try:
            out = sqlite3.connect(dest, isolation_level=None)
            try:
                with self._lock:
                    self._db.backup(out)
                out.execute("PRAGMA journal_mode=DELETE")
            finally:
                out.close()
        except sqlite3.Error as exc:
            raise LedgerError(f"cannot export ledger {self.path} to {dest}: {exc}") from None
        with Ledger(dest, readonly=True) as copy:
            return copy.verify()

    def states(self, role: str | None = None) -> dict[str, LedgerEntry]:
        """The newest row of each transfer (of ``role``, if given), by transfer id.

        A transfer's state is its newest row (rows are never updated): a teacher's
        ``served`` row followed by ``delivered`` is delivered. A ledger that holds both roles
        (a student that also teaches) needs ``role``.
        """
        out: dict[str, LedgerEntry] = {}
        for e in self.entries():
            if role is None or e.role == role:
                out[e.transfer_id] = e
        return out

    def unacknowledged(self) -> list[LedgerEntry]:
        """Teacher transfers served but never acknowledged (newest row ``served``), oldest first."""
        return [e for e in self.states("teacher").values() if e.outcome == "served"]

    def totals(self) -> dict[str, Any]:
        """Per-peer and per-class totals of delivered transfers (the rest counted apart).

        Returns ``{"rows", "per_peer": {peer: {transfers, unacknowledged, failed, samples,
        bytes, questions}}, "per_class": {class: samples}}``, where *peer* is the other robot
        of each row (the student on a teacher's ledger and vice versa). Each transfer counts
        once, by its state (:meth:`states`): ``transfers`` are delivered ones (receipt
        acknowledged, or received on the student's side), ``unacknowledged`` ones the teacher
        sent without a receipt (``served``/``abandoned``: not delivered, never in the sample
        totals), ``failed`` refused or failed ones.
        """
        per_peer: dict[str, dict[str, int]] = {}
        per_class: dict[int, int] = {}
        entries = self.entries()
        last = {(e.role, e.transfer_id): e for e in entries}
        for e in last.values():
            peer = e.student_id if e.role == "teacher" else e.teacher_id
            t = per_peer.setdefault(peer, {"transfers": 0, "unacknowledged": 0, "failed": 0,
                                           "samples": 0, "bytes": 0, "questions": 0})
            if e.delivered:
                t["transfers"] += 1
                t["samples"] += e.samples
                t["bytes"] += e.bytes
                t["questions"] += e.questions_used
                for c, n in e.per_class.items():
                    per_class[c] = per_class.get(c, 0) + n
            elif e.outcome in UNACKNOWLEDGED:
                t["unacknowledged"] += 1
            else:
                t["failed"] += 1
        return {"rows": len(entries), "per_peer": dict(sorted(per_peer.items())),
                "per_class": {str(c): per_class[c] for c in sorted(per_class)}}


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
