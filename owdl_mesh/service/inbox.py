"""A student's inbox: sample sets it received and acknowledged but has not learned from yet.

A student that crashes (or is stopped) after a delivery and before the stage's model is
saved used to buy the same samples again on restart: the teacher's ledger says delivered,
and the samples were gone. With an inbox, the link writes every delivered sample set to
disk *before* the student's ledger row and the receipt, and a later transfer of the same
purchase — same teacher and card, same questioner, budget, parameters and codec; the seed
aside — is answered from the inbox instead of the network. Once the model that learned from
a delivery is saved, its entry is forgotten (:meth:`Inbox.forget`, by transfer id: the
model's lineage lists them).

Layout: one folder; per delivery ``<transfer_id>.owdl`` (the sample set, ``plain`` codec)
and ``<transfer_id>.json`` (what the purchase was, and the sha256 of the ``.owdl`` file),
each written to a temporary name, fsynced and renamed, the ``.json`` last: an entry without
its ``.json`` does not exist, and a ``.owdl`` whose hash does not match is ignored (and
reported), never learned from.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import msgpack

from owdl_mesh.errors import OwdlError
from owdl_mesh.spec import is_id
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["Inbox", "purchase_key"]

log = logging.getLogger("owdl_mesh.service.inbox")


def purchase_key(*, teacher: str, card_digest: str, questioner_sha256: str, budget: Budget,
                 params: dict[str, Any] | None, codec: str) -> str:
    """sha256 (hex) of what a transfer buys: equal keys are interchangeable deliveries."""
    doc = {"teacher": teacher, "card": card_digest, "questioner": questioner_sha256,
           "budget": budget.to_dict(), "codec": codec,
           "params": hashlib.sha256(msgpack.packb(params or {}, use_bin_type=True)).hexdigest()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


class Inbox:
    """Undigested deliveries in folder ``path`` (created with the first delivery kept)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def put(self, key: str, result: TransferResult, *, teacher: str) -> Path:
        """Keep the samples of a delivered ``result`` (its ``extra["transfer_id"]``) under ``key``."""
        tid = result.extra.get("transfer_id")
        if not is_id(tid) or result.samples is None:
            raise OwdlError(f"inbox: a delivery needs a transfer id and samples (got {tid!r})")
        blob = result.samples.encode("plain")
        self.path.mkdir(parents=True, exist_ok=True)
        data = self.path / f"{tid}.owdl"
        _write(data, blob)
        meta = {"key": key, "teacher": teacher, "transfer_id": tid,
                "sha256": hashlib.sha256(blob).hexdigest(), "summary": result.summary(),
                "granted": result.budget.to_dict()}
        _write(self.path / f"{tid}.json", json.dumps(meta, sort_keys=True).encode())
        return data

    def take(self, key: str) -> TransferResult | None:
        """The newest kept delivery of purchase ``key`` as a result, or None.

        The result carries ``extra["transfer_id"]`` of the original delivery and
        ``extra["from_inbox"] = True``; it stays in the inbox until :meth:`forget`.
        """
        for meta in sorted(self.entries(), key=lambda m: m.get("time", 0), reverse=True):
            if meta.get("key") != key:
                continue
            tid = meta["transfer_id"]
            blob = (self.path / f"{tid}.owdl").read_bytes()
            if hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
                log.error("inbox %s: %s.owdl does not match its record; not used", self.path, tid)
                continue
            s = meta["summary"]
            samples = SampleSet.decode(blob, max_bytes=len(blob) + 1)
            result = TransferResult(ok=True, questioner=s["questioner"],
                                    questioner_sha256=s["sha256"],
                                    budget=Budget.from_dict(meta["granted"]), granted=True,
                                    questions_used=s["questions_used"],
                                    reply_bytes=s["reply_bytes"], layers=tuple(s["layers"]),
                                    samples=samples)
            result.extra.update(transfer_id=tid, from_inbox=True,
                                receipt=s.get("receipt", "acknowledged earlier"))
            if "reply_sha256" in s:
                result.extra["reply_sha256"] = s["reply_sha256"]
            return result
        return None

    def entries(self) -> list[dict[str, Any]]:
        """Every complete entry's record (``time`` = its file's mtime), unordered."""
        out = []
        for p in self.path.glob("*.json"):
            try:
                meta = json.loads(p.read_text())
                if (self.path / f"{meta['transfer_id']}.owdl").is_file():
                    meta["time"] = p.stat().st_mtime
                    out.append(meta)
            except (OSError, ValueError, KeyError, TypeError):
                log.warning("inbox %s: unreadable entry %s ignored", self.path, p.name)
        return out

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


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
