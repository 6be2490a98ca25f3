"""What a ledger answers beyond its rows: the chain verified, the file checked, a copy,
each transfer's state, and the totals an audit prints.

:class:`LedgerReading` is the reading half of :class:`~owdl_mesh.ledger.Ledger`: it works
on the rows the storage reads (``_read``, ``_rows``, ``entries``) and on nothing else.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from owdl_mesh.errors import LedgerCorrupt, LedgerError, LedgerTampered
from owdl_mesh.ledger.entry import GENESIS, UNACKNOWLEDGED, LedgerEntry, chain_hash

__all__ = ["LedgerReading"]


class LedgerReading:
    """Verification, export and views of a ledger's rows (mixed into ``Ledger``)."""

    path: Path
    _lock: threading.Lock
    _db: sqlite3.Connection

    def _read(self) -> tuple[list[tuple[Any, ...]], dict[str, str]]:
        raise NotImplementedError

    def _rows(self, rows: list[tuple[Any, ...]] | None = None
              ) -> Iterator[tuple[dict[str, Any], int, str]]:
        raise NotImplementedError

    def entries(self) -> list[LedgerEntry]:
        raise NotImplementedError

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
        from owdl_mesh.ledger.store import Ledger  # the storage half, to open the copy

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
