"""A transfer result is defined once: the reply document, the ledger row, the inbox's rebuilt
result and the summary are derived from ``TransferResult``'s fields.

Each test walks ``dataclasses.fields(TransferResult)``, so a field added there with its
``wire``/``ledger``/``summary`` metadata is checked here without editing this file, and a
derived form that does not carry it fails loudly.
"""

from __future__ import annotations

import dataclasses
import typing

import numpy as np

from owdl_mesh import wire
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.service import Inbox, TransferReply
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner, TransferResult, result_fields

#: Fields an ok reply is checked against (the program run, the samples' length, what was
#: asked): the round trip keeps the values the run gave them.
_CHECKED = {"ok", "questioner", "questioner_sha256", "reply_bytes", "questions_used"}
_TYPES = typing.get_type_hints(TransferResult)
_PROGRAM = load_questioner("rr")
_BUDGET = Budget(max_questions=200, max_per_class=3, max_total=30)


def _value(name: str, i: int):
    """A distinct value of field ``name``'s type (the ``i``-th field)."""
    kind = _TYPES[name]
    if kind in (bool, bool | None):
        return True
    if kind in (int, int | None):
        return 1000 + i
    if kind in (float, float | None):
        return 0.25 + i
    if kind in (str, str | None):
        return f"{name}-value"
    if kind == tuple[str, ...]:
        return (f"{name}-a", f"{name}-b")
    raise AssertionError(f"TransferResult.{name}: the field test has no value for {kind!r}; "
                         f"teach _value() this type")


def _result() -> TransferResult:
    """A real, ok transfer, with every unchecked wire/ledger/summary field set distinctly."""
    loc = PrototypeLocalizer.random(np.arange(4, 8), seed=1)
    r = InProcessRunner().run(_PROGRAM, TeacherModel(loc), _BUDGET, seed=3)
    assert r.ok, r.error_message
    for i, f in enumerate(dataclasses.fields(TransferResult)):
        travels = f.metadata.get("wire") or f.metadata.get("ledger") or f.metadata.get("summary")
        if travels and f.name not in _CHECKED and f.name not in ("budget", "samples", "granted"):
            setattr(r, f.name, _value(f.name, i))
    r.reply_sha256 = "ab" * 32
    return r


def test_every_wire_field_travels_in_the_reply_and_comes_back():
    r = _result()
    reply = TransferReply.from_result(r, transfer_id="t-1", teacher="t1", requested=_BUDGET,
                                      codec="plain")
    doc = wire.unpackb(wire.packb(reply.to_doc()), max_bytes=1 << 22, what="reply")
    back = TransferReply.from_doc(doc, teacher="t1").to_result(
        _PROGRAM, _BUDGET, transfer_id="t-1", teacher="t1", n_inputs=100)
    wired = result_fields("wire")
    assert set(wired.values()) <= set(TransferReply.model_fields)
    for name, there in wired.items():
        assert getattr(back, name) == getattr(r, name), f"{name} (wire {there!r}) did not survive"
    # every field of the document is a result field or one only the document has
    only_reply = {"transfer_id", "teacher", "requested", "granted", "per_class", "codec", "samples"}
    assert set(TransferReply.model_fields) == set(wired.values()) | only_reply
    assert back.samples.encode("plain") == r.samples.encode("plain")


def test_every_ledger_field_is_a_column_and_the_inbox_reads_it_back(tmp_path):
    r = _result()
    r.transfer_id = "t-2"
    row = LedgerEntry.from_result(r, role="student", transfer_id="t-2", robot_id="s1",
                                  teacher_id="t1", student_id="s1", requested=_BUDGET)
    columns = {f.name for f in dataclasses.fields(LedgerEntry)}
    for name, column in result_fields("ledger").items():
        assert column in columns, f"TransferResult.{name} names ledger field {column!r}, which is not one"
        assert getattr(row, column) == getattr(r, name), name
    with Ledger(tmp_path / "s.db") as led:
        inbox = Inbox(tmp_path / "inbox", led)
        inbox.put("k" * 64, r, teacher="t1", row=row)
        led.append(row)
        kept = inbox.take("k" * 64)
    assert kept is not None and kept.from_inbox and kept.transfer_id == "t-2"
    for name in result_fields("ledger"):
        assert getattr(kept, name) == getattr(r, name), f"{name} not read back from the inbox"


def test_every_summary_field_is_in_the_summary():
    r = _result()
    s = r.summary()
    for name, key in result_fields("summary").items():
        assert key in s, f"TransferResult.{name} is missing from summary() as {key!r}"
    assert s["samples"] == len(r.samples) and s["budget"] == _BUDGET.to_dict()
