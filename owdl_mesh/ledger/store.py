"""The ledger's storage: one SQLite file, appended to and read back (:class:`Ledger`).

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

Rows and the chain rule: :mod:`owdl_mesh.ledger.entry`; the schema and its migrations:
:mod:`owdl_mesh.ledger.schema`; verification and totals: :mod:`owdl_mesh.ledger.reading`;
matching a teacher's ledger against a student's: :mod:`owdl_mesh.ledger.reconcile`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import secrets
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from owdl_mesh.errors import LedgerError, LedgerTampered
from owdl_mesh.ledger.entry import (
    COLUMNS,
    GENESIS,
    JSON_COLUMNS,
    OPTIONAL_COLUMNS,
    LedgerEntry,
    chain_hash,
    entry_from_row,
)
from owdl_mesh.ledger.reading import LedgerReading
from owdl_mesh.ledger.schema import (
    ADDED_3,
    LEDGER_SCHEMA_VERSION,
    MIGRATE_1_2,
    MIGRATE_2_3,
    RECOVERY,
    SCHEMA,
)

__all__ = ["Ledger"]

log = logging.getLogger("owdl_mesh.ledger")


class Ledger(LedgerReading):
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
                self._db.executescript(SCHEMA)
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
        adds the NULL-able columns of :data:`ADDED_3`.
        """
        try:
            self.verify()  # never migrate (and so bless) a broken chain
        except LedgerError as exc:
            self._db.close()
            raise type(exc)(f"{exc}; refusing to append to it. {RECOVERY}") from None
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for stmt in (MIGRATE_1_2 if version == 1 else MIGRATE_2_3).split(";"):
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
        missing = set(OPTIONAL_COLUMNS) if self.schema_version == 1 else (
            set(ADDED_3) if self.schema_version == 2 else set())
        cols = [f"NULL AS {c}" if c in missing else c for c in COLUMNS]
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
                              if c in JSON_COLUMNS and c in row else row.get(c)
                              for c in COLUMNS]
                    cur = self._db.execute(
                        f"INSERT INTO transfers ({', '.join(COLUMNS)}, hash) "
                        f"VALUES ({', '.join('?' * (len(COLUMNS) + 1))})", [*values, h])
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
            row = dict(zip(COLUMNS, vals))
            for c in OPTIONAL_COLUMNS:
                if row[c] is None:
                    del row[c]
            for c in JSON_COLUMNS:
                if c not in row:
                    continue
                try:
                    row[c] = json.loads(row[c])
                except (TypeError, ValueError):
                    raise LedgerTampered(f"ledger {self.path} row {seq}: column {c} is not JSON") from None
            yield row, seq, h

    def entries(self) -> list[LedgerEntry]:
        """All rows, oldest first (not verified; call :meth:`verify` for that)."""
        return [entry_from_row(row, seq, h) for row, seq, h in self._rows()]

    def state(self, transfer_id: str, role: str) -> LedgerEntry | None:
        """The newest row of one transfer on ``role``'s side (indexed; :meth:`states` for all)."""
        with self._lock:
            try:
                rows = self._db.execute(self._select("WHERE transfer_id = ? AND role = ?"),
                                        (transfer_id, role)).fetchall()
            except sqlite3.Error as exc:
                raise LedgerError(f"cannot read ledger {self.path}: {exc}") from None
        last = list(self._rows(rows[-1:]))
        return entry_from_row(*last[0]) if last else None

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
        ids = {r[1 + COLUMNS.index("robot_id")] for r in rows}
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
