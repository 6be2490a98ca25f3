"""The audit ledger: chain verification, tamper detection, totals, reconciliation, crash safety."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap

import pytest

from owdl_mesh.errors import LedgerError, LedgerTampered
from owdl_mesh.ledger import Ledger, LedgerEntry, reconcile


def _entry(tid: str, role: str = "teacher", **kw) -> LedgerEntry:
    base = dict(transfer_id=tid, role=role, robot_id="t1" if role == "teacher" else "s1",
                teacher_id="t1", student_id="s1", questioner="entropy", questioner_sha256="ab" * 32,
                outcome="ok", requested={"max_per_class": 10}, granted={"max_per_class": 5},
                questions_used=100, samples=10, per_class={3: 5, 7: 5}, bytes=4321,
                layers=("seccomp", "rlimits"))
    base.update(kw)
    return LedgerEntry(**base)


def test_append_verify_and_read_back(tmp_path):
    with Ledger(tmp_path / "l.db") as led:
        a = led.append(_entry("x1"))
        b = led.append(_entry("x2", outcome="error", error_code="budget.refused", samples=0,
                              per_class={}))
        assert a.seq == 1 and b.seq == 2 and a.hash != b.hash
        assert led.verify() == 2
        back = led.entries()
    assert back[0].per_class == {3: 5, 7: 5} and back[0].layers == ("seccomp", "rlimits")
    assert back[1].error_code == "budget.refused"
    assert back[1].hash == b.hash


@pytest.mark.parametrize("sql", [
    "UPDATE transfers SET samples = 99 WHERE seq = 1",
    "UPDATE transfers SET per_class = '{\"3\":9}' WHERE seq = 2",
    "DELETE FROM transfers WHERE seq = 2",
])
def test_tampering_is_detected(tmp_path, sql):
    path = tmp_path / "l.db"
    with Ledger(path) as led:
        for i in range(3):
            led.append(_entry(f"x{i}"))
    db = sqlite3.connect(path)
    db.execute(sql)
    db.commit()
    db.close()
    with Ledger(path, readonly=True) as led, pytest.raises(LedgerTampered, match="row"):
        led.verify()


def test_readonly_refuses_append_and_missing_file(tmp_path):
    path = tmp_path / "l.db"
    Ledger(path).close()
    with Ledger(path, readonly=True) as led, pytest.raises(LedgerError, match="read-only"):
        led.append(_entry("x"))
    with pytest.raises(LedgerError, match="does not exist"):
        Ledger(tmp_path / "nope.db", readonly=True)


def test_totals_per_peer_and_class(tmp_path):
    with Ledger(tmp_path / "l.db") as led:
        led.append(_entry("a"))
        led.append(_entry("b", student_id="s2", per_class={3: 2}, samples=2))
        led.append(_entry("c", outcome="error", error_code="mesh.busy"))
        t = led.totals()
    assert t["rows"] == 3
    assert t["per_peer"]["s1"] == {"transfers": 1, "unacknowledged": 0, "failed": 1, "samples": 10, "bytes": 4321,
                                   "questions": 100}
    assert t["per_class"] == {"3": 7, "7": 5}


def test_reconcile_finds_agreement_gaps_and_mismatches(tmp_path):
    with Ledger(tmp_path / "t.db") as t, Ledger(tmp_path / "s.db") as s:
        for tid in ("a", "b", "c"):
            t.append(_entry(tid))
        s.append(_entry("a", role="student"))
        s.append(_entry("b", role="student", samples=11))
        s.append(_entry("d", role="student", outcome="error", error_code="mesh.unavailable"))
        r = reconcile(t, s)
    assert r.matched == 1 and not r.ok
    assert r.only_teacher == ("c",) and r.only_student == ()
    assert r.mismatches[0]["transfer_id"] == "b"
    assert r.mismatches[0]["fields"]["samples"] == {"teacher": 10, "student": 11}
    assert r.failed_only_student == ("d",) and r.failed_only_teacher == ()  # labelled, not a gap


def test_error_row_needs_code():
    with pytest.raises(LedgerError, match="error_code"):
        _entry("x", outcome="error")


WRITER = textwrap.dedent("""
    import sys
    from owdl_mesh.ledger import Ledger, LedgerEntry
    led = Ledger(sys.argv[1])
    i = 0
    while True:
        led.append(LedgerEntry(transfer_id=f"w{i}", role="teacher", robot_id="t", teacher_id="t",
                               student_id="s", questioner="rr", questioner_sha256="0" * 64,
                               outcome="ok", per_class={i % 7: 1}, samples=1, bytes=10))
        i += 1
        if i == 20:
            print("ready", flush=True)
""")


def _kill_writer(path, before_kill=lambda: None) -> None:
    """Run WRITER on ``path`` until it has 20 rows, call ``before_kill()``, then SIGKILL it."""
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"  # readiness by the writer's own word
        before_kill()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()


def test_writer_killed_mid_write_leaves_a_consistent_ledger(tmp_path):
    path = tmp_path / "crash.db"
    _kill_writer(path)
    with Ledger(path) as led:
        n = led.verify()
        assert n >= 20
        led.append(_entry("after-crash"))  # the chain continues where the writer stopped
        assert led.verify() == n + 1


# -- ledgers survive their files (issue 11.4) ----------------------------------------------

def test_rows_survive_a_lost_wal_under_a_killed_writer(tmp_path):
    path = tmp_path / "crash.db"

    def lose_wal() -> None:  # an operator's `rm`, a backup tool, a /tmp sweep
        for side in ("-wal", "-shm"):
            os.unlink(f"{path}{side}")

    _kill_writer(path, lose_wal)
    with Ledger(path) as led:
        assert led.verify() >= 20  # every row committed before the loss is in the .db


def test_a_copy_of_the_db_alone_is_a_complete_ledger(tmp_path):
    path, copy = tmp_path / "live.db", tmp_path / "copy.db"
    with Ledger(path) as led:  # still open: the peer is running
        for i in range(3):
            led.append(_entry(f"x{i}"))
        copy.write_bytes(path.read_bytes())
    with Ledger(copy, readonly=True) as back:
        assert back.verify() == 3


def _tamper(path, sql):
    db = sqlite3.connect(path)
    db.execute(sql)
    db.commit()
    db.close()


def test_a_writable_ledger_refuses_to_open_on_a_broken_chain(tmp_path):
    path = tmp_path / "l.db"
    with Ledger(path) as led:
        for i in range(3):
            led.append(_entry(f"x{i}"))
    _tamper(path, "UPDATE transfers SET samples = 99 WHERE seq = 2")
    with pytest.raises(LedgerTampered, match=r"row 2: .*refusing to append.*Recovery"):
        Ledger(path)


def test_lost_newest_rows_are_detected(tmp_path):
    path = tmp_path / "l.db"
    with Ledger(path) as led:
        for i in range(3):
            led.append(_entry(f"x{i}"))
    _tamper(path, "DELETE FROM transfers WHERE seq = 3")  # the chain of rows 1-2 still holds
    with Ledger(path, readonly=True) as led, pytest.raises(LedgerTampered, match="newest rows"):
        led.verify()
    with pytest.raises(LedgerTampered, match="row 3: meta records 3 rows"):
        Ledger(path)


def test_a_file_without_ledger_tables_is_not_restarted_as_a_fresh_chain(tmp_path):
    path = tmp_path / "l.db"
    db = sqlite3.connect(path)  # what a WAL ledger whose -wal was lost looks like: a header
    db.execute("PRAGMA journal_mode=WAL")
    db.close()
    assert path.stat().st_size > 0
    with pytest.raises(LedgerError, match="holds no ledger tables"):
        Ledger(path)


def test_audit_export_is_a_verified_self_contained_copy(tmp_path, capsys):
    from owdl_mesh.cli.main import main

    path, out = tmp_path / "live.db", tmp_path / "audit.db"
    with Ledger(path) as led:  # exported while the peer keeps it open
        for i in range(4):
            led.append(_entry(f"x{i}"))
        assert main(["audit", str(path), "--export", str(out)]) == 0
    assert "exported to" in capsys.readouterr().out
    assert not os.path.exists(f"{out}-wal")
    with Ledger(out, readonly=True) as copy:
        assert copy.verify() == 4
    assert main(["audit", str(path), "--export", str(out)]) == 2  # never overwrites
    assert "already exists" in capsys.readouterr().err


# -- write failures are loud (issue 11.5) ---------------------------------------------------

@pytest.mark.parametrize("pragma,cause", [
    ("max_page_count = {pages}", "database or disk is full"),  # a full disk, at this file's size
    ("query_only = ON", "readonly"),  # a ledger that can no longer be written
])
def test_a_failed_append_names_the_real_cause(tmp_path, pragma, cause):
    with Ledger(tmp_path / "l.db") as led:
        led.append(_entry("a"))
        pages = led._db.execute("PRAGMA page_count").fetchone()[0]
        led._db.execute("PRAGMA " + pragma.format(pages=pages))
        with pytest.raises(LedgerError, match=f"{cause}.*the row was not written") as info:
            for i in range(50):  # the next page the chain needs is refused
                led.append(_entry(f"x{i}", questioner="q" * 2000))
        assert "cannot rollback" not in str(info.value)
        led._db.execute("PRAGMA query_only = OFF")
        assert led.verify() == len(led.entries())  # what was committed still verifies


# -- reconciliation by both robots' ids (issue 11.3) ----------------------------------------

def test_an_empty_student_ledger_does_not_reconcile_ok(tmp_path, capsys):
    from owdl_mesh.cli.main import main

    with Ledger(tmp_path / "t.db") as t, Ledger(tmp_path / "lost.db") as s:
        for tid in ("a", "b", "c"):
            t.append(_entry(tid))
        t.append(_entry("r", outcome="error", error_code="budget.exceeded", samples=0,
                        per_class={}))
        assert t.robot_id == "t1" and s.robot_id is None  # meta names the owner once it writes
        with pytest.raises(LedgerError, match="give the student's id"):
            reconcile(t, s)  # no guess from the other side's rows
        r = reconcile(t, s, student_id="s1")
    assert not r.ok and r.only_teacher == ("a", "b", "c") and r.failed_only_teacher == ("r",)
    assert (r.teacher_id, r.student_id) == ("t1", "s1")
    args = ["audit", str(tmp_path / "t.db"), "--against", str(tmp_path / "lost.db")]
    assert main(args) == 2
    assert "--student-id" in capsys.readouterr().err
    assert main([*args, "--student-id", "s1"]) == 2
    io = capsys.readouterr()
    assert "3 acknowledged deliveries only on the teacher" in io.err
    assert "failed transfers only the teacher recorded (not a discrepancy): r" in io.out


def test_a_student_ledger_is_matched_by_its_owner_not_by_its_rows(tmp_path):
    with Ledger(tmp_path / "t.db") as t, Ledger(tmp_path / "s.db") as s:
        t.append(_entry("a"))
        s.append(_entry("a", role="student"))
        s.append(_entry("x", role="student", robot_id="s9", student_id="s9"))  # another robot's row
        assert s.robot_id == "s1"
        r = reconcile(t, s)
    assert r.ok and r.matched == 1 and r.student_id == "s1"


def test_a_ledger_that_cannot_be_read_says_how_to_recover(tmp_path):
    path = tmp_path / "l.db"
    with Ledger(path) as led:
        led.append(_entry("a"))
    with open(path, "r+b") as f:  # one corrupted page: the header's
        f.write(b"\0" * 100)
    with pytest.raises(LedgerError, match=r"cannot open ledger .*Recovery \(docs/deployment.md"):
        Ledger(path)


# -- delivery receipts (issue 11.1): states, schema 1 → 2, reconciliation labels ------------

def _v1_ledger(path, entries):
    """A ledger exactly as schema 1 wrote it (no reply_sha256 column, outcome ok|error)."""
    with Ledger(path) as led:
        for e in entries:
            led.append(e)
    db = sqlite3.connect(path, isolation_level=None)
    cols = ("transfer_id, time, role, robot_id, teacher_id, student_id, questioner, "
            "questioner_sha256, requested, granted, questions_used, samples, per_class, bytes, "
            "layers, outcome, error_code, error_message, prev_hash")
    db.executescript(f"""
        BEGIN;
        CREATE TABLE t1 (seq INTEGER PRIMARY KEY AUTOINCREMENT, transfer_id TEXT NOT NULL,
            time REAL NOT NULL, role TEXT NOT NULL, robot_id TEXT NOT NULL, teacher_id TEXT NOT NULL,
            student_id TEXT NOT NULL, questioner TEXT NOT NULL, questioner_sha256 TEXT NOT NULL,
            requested TEXT NOT NULL, granted TEXT NOT NULL, questions_used INTEGER NOT NULL,
            samples INTEGER NOT NULL, per_class TEXT NOT NULL, bytes INTEGER NOT NULL,
            layers TEXT NOT NULL, outcome TEXT NOT NULL CHECK (outcome IN ('ok', 'error')),
            error_code TEXT, error_message TEXT, prev_hash TEXT NOT NULL, hash TEXT NOT NULL UNIQUE);
        INSERT INTO t1 (seq, {cols}, hash) SELECT seq, {cols}, hash FROM transfers;
        DROP TABLE transfers;
        ALTER TABLE t1 RENAME TO transfers;
        UPDATE meta SET value = '1' WHERE key = 'schema_version';
        COMMIT;""")  # noqa: S608 - our own constant column list, no input
    db.close()


def test_a_schema_1_ledger_is_read_as_is_and_upgraded_on_the_first_writable_open(tmp_path):
    path = tmp_path / "old.db"
    _v1_ledger(path, [_entry("a"), _entry("b", outcome="error", error_code="mesh.busy")])
    with Ledger(path, readonly=True) as ro:  # an auditor's read changes nothing
        assert ro.schema_version == 1 and ro.verify() == 2
        hashes = [e.hash for e in ro.entries()]
        assert ro.totals()["per_peer"]["s1"]["transfers"] == 1  # schema-1 "ok" is delivered
    with Ledger(path) as led:
        assert led.schema_version == 3 and led.verify() == 2
        assert [e.hash for e in led.entries()] == hashes  # every row keeps its hash
        led.append(_entry("c", outcome="served", reply_sha256="cd" * 32))
        assert led.verify() == 3
    with Ledger(path, readonly=True) as ro:
        assert ro.schema_version == 3 and ro.entries()[-1].reply_sha256 == "cd" * 32


def test_a_tampered_schema_1_ledger_is_not_upgraded(tmp_path):
    path = tmp_path / "old.db"
    _v1_ledger(path, [_entry("a"), _entry("b")])
    db = sqlite3.connect(path)
    db.execute("UPDATE transfers SET samples = 99 WHERE transfer_id = 'a'")
    db.commit()
    db.close()
    with pytest.raises(LedgerTampered, match="row 1"):
        Ledger(path)
    with Ledger(path, readonly=True) as ro:
        assert ro.schema_version == 1  # left as evidence


def test_a_transfer_state_is_its_newest_row_and_only_delivered_ones_count(tmp_path):
    sha = "ef" * 32
    with Ledger(tmp_path / "t.db") as led:
        served = led.append(_entry("a", outcome="served", reply_sha256=sha))
        led.append(served.follow_up("delivered"))
        led.append(_entry("b", outcome="served", reply_sha256=sha))
        b = led.append(_entry("c", outcome="served", reply_sha256=sha))
        led.append(b.follow_up("abandoned", error_code="receipt.missing", error_message="none"))
        states = led.states("teacher")
        assert {k: e.outcome for k, e in states.items()} == {
            "a": "delivered", "b": "served", "c": "abandoned"}
        assert [e.transfer_id for e in led.unacknowledged()] == ["b"]
        peer = led.totals()["per_peer"]["s1"]
    assert peer["transfers"] == 1 and peer["unacknowledged"] == 2 and peer["failed"] == 0
    assert peer["samples"] == 10  # a sent-but-unacknowledged reply is not in the sample totals
    with pytest.raises(LedgerError, match="abandoned row needs an error_code"):
        served.follow_up("abandoned")


def test_reconcile_labels_each_delivery_fault_and_flags_only_real_discrepancies(tmp_path):
    sha = "ef" * 32
    with Ledger(tmp_path / "t.db") as t, Ledger(tmp_path / "s.db") as s:
        def teacher(tid, *states):
            row = t.append(_entry(tid, outcome="served", reply_sha256=sha))
            for st in states:
                t.append(row.follow_up(st, error_code="receipt.missing" if st == "abandoned" else None))

        def student(tid, outcome="delivered", **kw):
            s.append(_entry(tid, role="student", outcome=outcome, **{"reply_sha256": sha, **kw}))

        teacher("both", "delivered")
        student("both")                               # matched
        teacher("phantom", "abandoned")               # student died before the reply: labelled
        teacher("timed-out", "abandoned")
        student("timed-out", "error", error_code="mesh.timeout", samples=0, per_class={},
                granted={}, bytes=0, reply_sha256=None)
        teacher("lost-receipt", "abandoned")          # student has it, its receipt was lost
        student("lost-receipt")
        teacher("in-flight")                          # served, receipt not yet due
        teacher("lost-student-row", "delivered")      # a receipt the student's ledger lacks
        student("tampered", samples=11)               # fields differ from the teacher's
        teacher("tampered", "delivered")
        rec = reconcile(t, s)
    assert rec.matched == 1
    assert rec.unacknowledged == ("in-flight", "phantom", "timed-out")
    assert rec.receipt_lost == ("lost-receipt",)
    assert rec.only_teacher == ("lost-student-row",) and rec.only_student == ()
    assert [m["transfer_id"] for m in rec.mismatches] == ["tampered"]
    assert not rec.ok


def _v2_ledger(path, entries):
    """A ledger as schema 2 wrote it (no feature_space/request_bytes/verdict/evidence)."""
    with Ledger(path) as led:
        for e in entries:
            led.append(e)
    db = sqlite3.connect(path, isolation_level=None)
    for col in ("feature_space", "request_bytes", "verdict", "evidence"):
        db.execute(f"ALTER TABLE transfers DROP COLUMN {col}")
    db.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    db.close()


def test_a_schema_2_ledger_is_read_as_is_and_gains_the_schema_3_columns(tmp_path):
    path = tmp_path / "v2.db"
    _v2_ledger(path, [_entry("a"), _entry("b", outcome="served", reply_sha256="ab" * 32)])
    with Ledger(path, readonly=True) as ro:
        assert ro.schema_version == 2 and ro.verify() == 2
        hashes = [e.hash for e in ro.entries()]
        assert ro.entries()[0].verdict is None
    with Ledger(path) as led:
        assert led.schema_version == 3 and [e.hash for e in led.entries()] == hashes
        judged = led.append(_entry("c", role="student").judged(
            "refuse", {"anchor": {"agreement": 0.1, "threshold": 0.5}}))
        assert led.verify() == 3
    with Ledger(path, readonly=True) as ro:
        last = ro.entries()[-1]
        assert (last.verdict, last.evidence, last.hash) == (
            "refuse", {"anchor": {"agreement": 0.1, "threshold": 0.5}}, judged.hash)


def test_a_verdict_is_hash_chained_and_only_a_students_delivered_row_is_judged(tmp_path):
    path = tmp_path / "s.db"
    with Ledger(path) as led:
        led.append(_entry("a", role="student").judged("accept", {"n": 1}))
        with pytest.raises(LedgerError, match="only a student's delivered row"):
            _entry("b", role="teacher", outcome="served").judged("accept", {})
        with pytest.raises(LedgerError, match="verdict must be one of"):
            _entry("b", role="student").judged("maybe", {})
    db = sqlite3.connect(path)
    db.execute("UPDATE transfers SET verdict = 'accept', evidence = '{\"n\": 2}'")
    db.commit()
    db.close()
    with Ledger(path, readonly=True) as ro, pytest.raises(LedgerTampered, match="row 1"):
        ro.verify()


def test_a_transfer_failed_on_both_sides_by_a_fault_is_labelled_not_a_mismatch(tmp_path):
    """Issue 19.3: the teacher granted and was cancelled, the student never heard back."""
    with Ledger(tmp_path / "t.db") as t, Ledger(tmp_path / "s.db") as s:
        t.append(_entry("cut", outcome="error", error_code="mesh.cancelled", samples=0,
                        per_class={}, bytes=46))
        s.append(_entry("cut", role="student", outcome="error", error_code="mesh.unavailable",
                        samples=0, per_class={}, bytes=0, granted={}))
        t.append(_entry("refused", outcome="error", error_code="budget.refused", granted={},
                        samples=0, per_class={}, bytes=0))
        s.append(_entry("refused", role="student", outcome="error", error_code="budget.refused",
                        granted={}, samples=0, per_class={}, bytes=0))
        t.append(_entry("other-program", outcome="error", error_code="mesh.cancelled"))
        s.append(_entry("other-program", role="student", outcome="error",
                        error_code="mesh.unavailable", questioner_sha256="cd" * 32))
        rec = reconcile(t, s)
    assert rec.cancelled == ("cut",) and rec.matched == 1
    assert [m["transfer_id"] for m in rec.mismatches] == ["other-program"]  # still a mismatch
    assert set(rec.mismatches[0]["fields"]) == {"questioner_sha256"}


def test_a_corrupted_index_fails_verify_and_the_writable_open(tmp_path):
    """Issue 19.8: the chain covers the table; SQLite's integrity check covers the index."""
    from owdl_mesh.errors import LedgerCorrupt

    path = tmp_path / "l.db"
    with Ledger(path) as led:
        for i in range(3):
            led.append(_entry(f"{i:032x}", outcome="error", error_code="x"))
    db = sqlite3.connect(path, isolation_level=None)
    db.execute("PRAGMA writable_schema = ON")
    # the index loses one entry: what a flipped byte in its page does to lookups
    (root,) = db.execute("SELECT rootpage FROM sqlite_master WHERE name='transfers_tid'").fetchone()
    db.close()
    data = bytearray(path.read_bytes())
    page = (root - 1) * 4096
    at = data.find(f"{1:032x}".encode(), page, page + 4096)
    data[at + 31] = ord("9")
    path.write_bytes(bytes(data))
    with Ledger(path, readonly=True) as ro:
        assert ro.integrity() and ro.state(f"{1:032x}", "teacher") is None  # the wrong answer
        with pytest.raises(LedgerCorrupt, match="transfers_tid"):
            ro.verify()
    with pytest.raises(LedgerCorrupt, match="refusing to append"):
        Ledger(path)
