"""A student's inbox: sample sets it received but has not learned from yet.

A student that crashes (or is stopped) after a delivery and before the stage's model is
saved used to buy the same samples again on restart: the teacher's ledger says delivered,
and the samples were gone. With an inbox, the link writes every delivered sample set to
disk *before* the student's ledger row and the receipt, and a later transfer of the same
purchase — same teacher and card, same questioner, budget, parameters and codec; the seed
aside — is answered from the inbox instead of the network. Once the model that learned from
a delivery is saved, its entry is forgotten (:meth:`Inbox.forget`, by transfer id: the
model's lineage lists them).

Layout: one folder; per delivery ``<transfer_id>.owdl`` (the sample set, ``plain`` codec)
and ``<transfer_id>.json`` (the record), each written to a temporary name, fsynced and
renamed, the ``.json`` last: an entry without its ``.json`` does not exist. A write that
fails (a full disk) removes its temporary file and the entry's ``.owdl`` and raises
:class:`~owdl_mesh.errors.InboxError`; the delivery goes on unkept.

The record (format 2) holds the purchase key, the sha256 of the ``.owdl`` file, the exact
ledger row the student writes for the delivery (``row``), whether its receipt is still to
be sent (``receipt``: ``pending``, ``acknowledged`` or ``none`` for a teacher without
receipts) and an HMAC-SHA256 over all of it with a key kept in the student's own ledger
(:meth:`Ledger.secret`, ``"inbox"``). An entry is used only when

1. its HMAC checks (an edited record — a renamed key, a granted T raised — or one written
   by another ledger's student fails);
2. its ``.owdl`` matches the record's sha256 and decodes to the row's samples per class;
3. the student's ledger has the row, ``delivered`` with the same reply sha256. A row that
   is missing — the student was killed after the inbox write and before its ledger append —
   is appended from the record then (it is the student's own, authenticated account of a
   delivery that passed every check), so a student never learns from an entry without a
   ledger row of its own saying delivered. The result is built from that ledger row.

An entry that fails 1, 2 or 3 (or is not readable JSON) is moved to ``rejected/`` in the
inbox with one log line saying why, and never learned from; temporary files and ``.owdl``
files without a record (a writer killed half-way) are removed. :meth:`pending_receipts`
lists the receipts a student killed before sending them still owes a teacher;
:meth:`acknowledged` records that one went through.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import msgpack

from owdl_mesh.errors import InboxError, OwdlError
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.spec import is_id
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.runner import TransferResult, result_fields
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["Inbox", "purchase_key"]

log = logging.getLogger("owdl_mesh.service.inbox")

FORMAT = 2
#: Where unusable entries are moved (inside the inbox folder).
REJECTED = "rejected"


def purchase_key(*, teacher: str, card_digest: str, questioner_sha256: str, budget: Budget,
                 params: dict[str, Any] | None, codec: str) -> str:
    """sha256 (hex) of what a transfer buys: equal keys are interchangeable deliveries."""
    doc = {"teacher": teacher, "card": card_digest, "questioner": questioner_sha256,
           "budget": budget.to_dict(), "codec": codec,
           "params": hashlib.sha256(msgpack.packb(params or {}, use_bin_type=True)).hexdigest()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


class Inbox:
    """Undigested deliveries in folder ``path`` (created with the first delivery kept).

    ``ledger`` is the student's own ledger: it keeps the key that authenticates the
    records, and every entry used is backed by its ``delivered`` row (module docstring).
    """

    def __init__(self, path: str | Path, ledger: Ledger) -> None:
        self.path = Path(path)
        self.ledger = ledger
        self._key: bytes | None = None

    # -- writing ---------------------------------------------------------------------
    def put(self, key: str, result: TransferResult, *, teacher: str, row: LedgerEntry,
            receipt: bool = True) -> Path:
        """Keep the samples of a delivered ``result`` (its ``transfer_id``) under
        ``key``, with ``row``, the ledger row the student is about to write for it.

        ``receipt``: the teacher takes a delivery receipt (the record starts ``pending``).

        Raises
        ------
        InboxError
            When the entry cannot be written (a full disk, a read-only folder); nothing of
            it is left behind.
        """
        tid = result.transfer_id
        if not is_id(tid) or result.samples is None or row.transfer_id != tid:
            raise InboxError(f"inbox: a delivery needs a transfer id, samples and its row "
                             f"(got {tid!r})")
        blob = result.samples.encode("plain")
        data = self.path / f"{tid}.owdl"
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            _write(data, blob)
            record = {"format": FORMAT, "key": key, "teacher": teacher, "transfer_id": tid,
                      "sha256": hashlib.sha256(blob).hexdigest(), "row": _row_doc(row),
                      "receipt": "pending" if receipt else "none"}
            self._write_record(record)
        except (OSError, OwdlError) as exc:  # a full disk; a ledger that cannot give the key
            data.unlink(missing_ok=True)
            why = (exc.strerror or str(exc)) if isinstance(exc, OSError) else str(exc)
            raise InboxError(f"inbox {self.path}: cannot keep transfer {tid} on disk "
                             f"({why}); nothing of it was left there, and a crash before the "
                             f"model is saved will buy it again") from None
        return data

    def acknowledged(self, transfer_id: str) -> None:
        """Record that the receipt of ``transfer_id`` reached its teacher (no-op if gone)."""
        record = self._record(self.path / f"{transfer_id}.json", quiet=True)
        if record is None or record["receipt"] == "acknowledged":
            return
        record["receipt"] = "acknowledged"
        try:
            self._write_record(record)
        except OSError as exc:  # the next start sends it again; the teacher answers "delivered"
            log.warning("inbox %s: could not record the receipt of %s as sent (%s)", self.path,
                        transfer_id, exc)

    def forget(self, transfer_ids: Iterable[str]) -> int:
        """Drop the entries of ``transfer_ids`` (learned); returns how many were there.

        The folder itself goes once it is empty (it comes back with the next delivery kept).
        """
        n = 0
        for tid in transfer_ids:
            if not is_id(tid):
                continue
            existed = (self.path / f"{tid}.json").exists()
            for suffix in (".json", ".owdl"):  # the record first: a half-removed entry is gone
                (self.path / f"{tid}{suffix}").unlink(missing_ok=True)
            n += existed
        try:  # nothing left to learn: no empty OUT.inbox/ stays beside the model
            self.path.rmdir()
        except OSError:  # not there, or still holds entries (or a file we did not write)
            pass
        return n

    # -- reading ---------------------------------------------------------------------
    def take(self, key: str) -> TransferResult | None:
        """The newest usable delivery of purchase ``key`` as a result, or None.

        The result is built from the student's ledger row (not from the record) and
        carries the ``transfer_id`` of the original delivery, ``from_inbox=True`` and
        ``receipt`` (``"acknowledged earlier"`` or ``"pending"``); it
        stays in the inbox until :meth:`forget`.
        """
        for record in sorted(self.entries(), key=lambda m: m["time"], reverse=True):
            if record["key"] != key:
                continue
            result = self._result(record)
            if result is not None:
                return result
        return None

    def pending_receipts(self, teacher: str) -> list[tuple[str, str]]:
        """``(transfer_id, reply_sha256)`` of usable entries from ``teacher`` whose receipt
        was never sent (or never answered), oldest first."""
        return [(r["transfer_id"], r["row"]["reply_sha256"])
                for r in sorted(self.entries(), key=lambda m: m["time"])
                if r["teacher"] == teacher and r["receipt"] == "pending"
                and isinstance(r["row"].get("reply_sha256"), str)]

    def entries(self) -> list[dict[str, Any]]:
        """Every usable entry's record (``time`` = its file's mtime), unordered.

        On the way, an unusable entry is moved to ``rejected/`` (one log line says why),
        temporary files and records-less ``.owdl`` files are removed, and a missing
        ``delivered`` row of an authenticated entry is appended to the student's ledger.
        """
        if not self.path.is_dir():
            return []
        out = []
        for p in sorted(self.path.glob(".*.tmp")):  # a writer killed or out of disk
            p.unlink(missing_ok=True)
        for p in sorted(self.path.glob("*.owdl")):
            if not p.with_suffix(".json").exists():
                p.unlink(missing_ok=True)  # its record was never written: not an entry
        for p in sorted(self.path.glob("*.json")):
            record = self._record(p)
            if record is not None and self._backed(record):
                record["time"] = p.stat().st_mtime
                out.append(record)
        return out

    # -- the checks ------------------------------------------------------------------
    def _record(self, p: Path, *, quiet: bool = False) -> dict[str, Any] | None:
        """The authenticated record in ``p``, or None (moved aside unless ``quiet``)."""
        try:
            record = json.loads(p.read_text())
            ok = isinstance(record, dict) and record.get("format") == FORMAT and \
                isinstance(record.get("mac"), str) and \
                hmac.compare_digest(record["mac"].encode(), self._mac(record).encode()) and \
                record.get("transfer_id") == p.stem  # the mac covers the content, not the name
        except FileNotFoundError:
            return None
        except (OSError, ValueError, TypeError) as exc:
            if not quiet:
                self._reject(p.stem, f"its record is not readable JSON ({exc})")
            return None
        if not ok:
            if not quiet:
                why = ("it was written by an older owdl, without an authenticated record"
                       if isinstance(record, dict) and record.get("format") is None
                       else "its record does not authenticate against this student's ledger "
                            "(edited, corrupted, or another student's)")
                self._reject(p.stem, why)
            return None
        return dict(record)

    def _backed(self, record: dict[str, Any]) -> bool:
        """Whether the student's ledger says ``delivered`` for the record's row (appending
        the row if the last run died before it); moves the entry aside when it cannot."""
        tid = record["transfer_id"]
        try:
            fields: dict[str, Any] = {**record["row"], "seq": None, "hash": None}
            row = LedgerEntry(**fields)
            if row.transfer_id != tid or not row.delivered or row.role != "student":
                raise ValueError("its row is not a student's delivered row of that transfer")
            mine = self.ledger.state(tid, "student")
        except (TypeError, ValueError, KeyError, OwdlError) as exc:
            self._reject(tid, f"its record's row is unusable ({exc})")
            return False
        if mine is None:
            try:
                self.ledger.append(row)
            except OwdlError as exc:  # kept: the next start tries again
                log.error("inbox %s: delivery %s has no row in the student's ledger and it "
                          "cannot be written now (%s); not used", self.path, tid, exc)
                return False
            log.warning("inbox %s: delivery %s was received and kept but the last run ended "
                        "before recording it; its delivered row is now in the student's "
                        "ledger", self.path, tid)
            return True
        if not mine.delivered or mine.reply_sha256 != row.reply_sha256:
            self._reject(tid, f"the student's ledger records it as {mine.outcome} with reply "
                              f"{str(mine.reply_sha256)[:12]}…, not as this delivery")
            return False
        return True

    def _result(self, record: dict[str, Any]) -> TransferResult | None:
        tid = record["transfer_id"]
        row = self.ledger.state(tid, "student")
        if row is None:
            return None
        try:
            blob = (self.path / f"{tid}.owdl").read_bytes()
            if hashlib.sha256(blob).hexdigest() != record["sha256"]:
                raise ValueError("its samples file does not match its record")
            samples = SampleSet.decode(blob, max_bytes=len(blob) + 1)
            if samples.per_class_counts() != row.per_class:
                raise ValueError("its samples are not the ones its ledger row counts")
        except (OSError, ValueError, OwdlError) as exc:
            self._reject(tid, str(exc))
            return None
        # what the ledger row holds of the result (TransferResult's own definitions)
        shared = {name: getattr(row, column) for name, column in result_fields("ledger").items()}
        return TransferResult(ok=True, budget=Budget.from_dict(row.granted), granted=True,
                              samples=samples, transfer_id=tid, from_inbox=True,
                              receipt="pending" if record["receipt"] == "pending"
                              else "acknowledged earlier", **shared)

    def _reject(self, name: str, why: str) -> None:
        aside = self.path / REJECTED
        moved = []
        for suffix in (".json", ".owdl"):
            src = self.path / f"{name}{suffix}"
            if src.exists():
                try:
                    aside.mkdir(exist_ok=True)
                    os.replace(src, aside / src.name)
                    moved.append(src.name)
                except OSError:
                    src.unlink(missing_ok=True)
        if moved:
            log.error("inbox %s: entry %s is not used: %s; moved to %s/", self.path,
                      name, why, aside)

    def _mac(self, record: dict[str, Any]) -> str:
        if self._key is None:
            self._key = self.ledger.secret("inbox")
        body = {k: v for k, v in record.items() if k not in ("mac", "time")}
        return hmac.new(self._key, json.dumps(body, sort_keys=True).encode(),
                        hashlib.sha256).hexdigest()

    def _write_record(self, record: dict[str, Any]) -> None:
        record = {k: v for k, v in record.items() if k not in ("mac", "time")}
        record["mac"] = self._mac(record)
        _write(self.path / f"{record['transfer_id']}.json",
               json.dumps(record, sort_keys=True).encode())


def _row_doc(row: LedgerEntry) -> dict[str, Any]:
    doc = row.to_dict()
    doc.pop("seq", None)
    doc.pop("hash", None)
    return doc


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a partial file must not keep the disk full
        raise
