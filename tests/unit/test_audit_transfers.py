"""``owdl audit --transfers``: one row per transfer, filters, json/csv, failed transfers' usage (issue 25)."""

from __future__ import annotations

import csv
import io
import json

import pytest

from owdl_mesh.cli.main import main
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.ledger.query import parse_since, transfer_rows

GRANT = {"max_questions": 10_000, "max_per_class": 10, "kind": "probs"}
DAY = 86_400.0
T0 = 1_797_700_000.0  # 2026-12-19T17:06:40Z


def _row(tid: str, student: str, outcome: str, t: float, **kw) -> LedgerEntry:
    return LedgerEntry(transfer_id=tid, role="teacher", robot_id="t1", teacher_id="t1",
                       student_id=student, questioner=kw.pop("questioner", "lookalike"),
                       questioner_sha256="ab" * 32, outcome=outcome, requested=GRANT,
                       granted=GRANT, time=t, **kw)


@pytest.fixture
def ledger(tmp_path):
    """A teacher's ledger: x delivered (served → delivered), x failed, y unacknowledged, x old."""
    path = tmp_path / "t1.ledger.db"
    with Ledger(path) as led:
        old = _row("old", "x", "served", T0 - 10 * DAY, questions_used=500, samples=20,
                   per_class={3: 20}, bytes=900)
        led.append(old)
        led.append(old.follow_up("delivered"))
        ok = _row("a", "x", "served", T0, questions_used=10_000, samples=30,
                  per_class={3: 10, 7: 20}, bytes=13_487)
        led.append(ok)
        led.append(ok.follow_up("delivered"))
        led.append(_row("b", "x", "error", T0 + 60, questioner="crash", questions_used=10_000,
                        bytes=118, error_code="questioner.crashed",
                        error_message="questioner 'crash' raised NameError: name 'u' is not "
                                      "defined\n  remote:s1:10 in run: return u"))
        led.append(_row("c", "y", "served", T0 + 120, questions_used=4_000, samples=10,
                        per_class={11: 10}, bytes=5_000))
    return path


def test_one_row_per_transfer_with_what_it_used_and_got(ledger):
    with Ledger(ledger, readonly=True) as led:
        rows = transfer_rows(led)
    assert [(r.transfer_id, r.status, r.rows) for r in rows] == [
        ("old", "delivered", 2), ("a", "delivered", 2), ("b", "failed", 1), ("c", "unacknowledged", 1)]
    a = rows[1]
    assert (a.started, a.peer, a.questions_used, a.samples, a.per_class) == (T0, "x", 10_000, 30, {3: 10, 7: 20})
    assert rows[2].questions_used == 10_000  # a failed transfer still spent its questions


def test_what_did_robot_x_spend_on_what_when_and_what_did_it_get(ledger, capsys):
    since = "2026-12-19T16:00"
    assert main(["audit", str(ledger), "--transfers", "--peer", "x", "--since", since]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert "2 transfers (peer x, since 2026-12-19T16:00:00Z)" in lines[0]
    a, b = lines[2], lines[3]
    assert a.split()[:5] == ["2026-12-19T17:06:40Z", "teacher", "x", "lookalike", "delivered"]
    assert "10000/10" in a and " 10000 " in a and " 30 " in a and "2 classes 3:10,7:20" in a
    assert b.split()[3:5] == ["crash", "failed"] and " 10000 " in b
    assert "[questioner.crashed] questioner 'crash' raised NameError" in b and "remote:s1:10" in b
    assert ("total: 2 transfers (1 delivered, 0 sent without a receipt, 1 failed); 20000 questions "
            "used (failed transfers included); 30 samples of 2 classes delivered, 13487 B") in out
    assert "old" not in out and " y " not in out


def test_json_and_csv_carry_every_transfer(ledger, capsys):
    assert main(["audit", str(ledger), "--transfers", "--format", "json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["verified"] and rep["rows"] == 6
    assert [t["transfer_id"] for t in rep["transfers"]] == ["old", "a", "b", "c"]
    b = rep["transfers"][2]
    assert (b["status"], b["questions_used"], b["error_code"], b["granted"]["max_questions"]) == \
        ("failed", 10_000, "questioner.crashed", 10_000)
    assert "verdict" in b  # None before ledger schema 3
    assert rep["totals"]["questions_used"] == 24_500
    assert main(["audit", str(ledger), "--transfers", "--format", "csv", "--peer", "y"]) == 0
    table = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert [(r["transfer_id"], r["status"], r["questions_used"], r["classes"]) for r in table] == \
        [("c", "unacknowledged", "4000", "11:10")]


def test_listing_flags_are_checked(ledger, capsys):
    assert main(["audit", str(ledger), "--peer", "x"]) == 2
    assert "--peer lists transfers: add --transfers" in capsys.readouterr().err
    assert main(["audit", str(ledger), "--transfers", "--since", "yesterday"]) == 2
    assert "--since takes a duration back from now" in capsys.readouterr().err


def test_since_forms():
    assert parse_since("2h", now=T0) == T0 - 7200
    assert parse_since("7d", now=T0) == T0 - 7 * DAY
    assert parse_since("2026-12-19T17:06:40") == T0
    assert parse_since("2026-12-19T18:06:40+01:00") == T0
    assert parse_since(str(T0)) == T0


def test_a_students_verdicts_show_per_transfer(tmp_path, capsys):
    """Ledger schema 3: the student's trust verdict, a follow-up row of the delivery, is listed."""
    path = tmp_path / "s1.ledger.db"
    with Ledger(path) as led:
        for tid, t, verdict in (("a", T0, "down-weight"), ("b", T0 + 60, None)):
            row = LedgerEntry(transfer_id=tid, role="student", robot_id="s1", teacher_id="t1",
                              student_id="s1", questioner="lookalike", questioner_sha256="ab" * 32,
                              outcome="delivered", requested=GRANT, granted=GRANT, time=t,
                              questions_used=10_000, samples=30, per_class={3: 30}, bytes=900)
            led.append(row)
            if verdict:
                led.append(row.judged(verdict, {"checks": ["agreement"]}))
    with Ledger(path, readonly=True) as led:
        rows = transfer_rows(led)
    assert [(r.transfer_id, r.rows, r.extra.get("verdict")) for r in rows] == [("a", 2, "down-weight"),
                                                                               ("b", 1, None)]
    assert main(["audit", str(path), "--transfers"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "verdict" in lines[1] and " down-weight " in lines[2] and lines[3].split()[9] == "-"
    assert main(["audit", str(path), "--transfers", "--format", "json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [t["verdict"] for t in doc["transfers"]] == ["down-weight", None]
    assert doc["transfers"][0]["evidence"] == {"checks": ["agreement"]}
