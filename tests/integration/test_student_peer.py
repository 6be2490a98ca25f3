"""`owdl peer student` end to end: a teacher that refuses, then one that teaches."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from owdl_mesh.ledger import Ledger
from owdl_mesh.localizers.mlp import MLPLocalizer

from mesh_peers import TeacherProcess, endpoint, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


@pytest.mark.slow
def test_student_moves_on_past_a_refusing_teacher(tmp_path):
    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 200, 100, 10), np.repeat([3, 7], 100), seed=0)
    student.save(tmp_path / "s0.pt")
    np.savez(tmp_path / "test.npz", x=random_rr(rng, 50, 100, 10), cls=rng.choice([3, 7, 11], 50))
    # ta shows its card but has no samples to give anyone this window
    (tmp_path / "deny.toml").write_text("[policy.default]\nsamples_per_window = 0\n")
    pa, pb = free_port(), free_port()
    with TeacherProcess("ta", pa, tmp_path / "ta.db", extra=("--policy", str(tmp_path / "deny.toml"))), \
            TeacherProcess("tb", pb, tmp_path / "tb.db", model="prototype:2:11,19"):
        r = subprocess.run(
            [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
             "itest", "--model", str(tmp_path / "s0.pt"), "--teachers", "ta,tb", "--questioner",
             "entropy,rr", "--max-per-class", "5", "--max-questions", "2000", "--test",
             str(tmp_path / "test.npz"), "--checkpoints", str(tmp_path / "ckpt"), "--ledger",
             str(tmp_path / "s.db"), "--epochs", "2", "--format", "json", "-e", endpoint(pa),
             "-e", endpoint(pb), "--no-multicast-scouting"],
            capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    s1, s2 = out["stages"]
    assert s1["model"] is None and s2["model"] == "s.latest.pt" and (tmp_path / "s.latest.pt").is_file()
    assert (s1["teacher"], s1["ok"], s1["error_code"]) == ("ta", False, "budget.exceeded")
    assert s1["checkpoint"] is None
    assert s2["teacher"] == "tb" and s2["ok"] and 0 < s2["bought"] <= 10
    assert (tmp_path / "ckpt" / "stage-2.pt").is_file() and not (tmp_path / "ckpt" / "stage-1.pt").exists()
    assert MLPLocalizer.load(tmp_path / "ckpt" / "stage-2.pt").meta.classes  # a loadable model
    with Ledger(tmp_path / "s.db", readonly=True) as led:
        assert led.verify() == 3  # the refusal, the delivery and the student's verdict on it
        codes = [(e.error_code, e.verdict) for e in led.entries()]
    assert codes == [("budget.exceeded", None), (None, None), (None, "accept")]
    from owdl_mesh.ledger import reconcile

    with Ledger(tmp_path / "ta.db", readonly=True) as ta, Ledger(tmp_path / "s.db", readonly=True) as sl:
        assert [e.error_code for e in ta.entries()] == ["budget.exceeded"]  # on both books
        assert reconcile(ta, sl).ok


def test_a_transfer_the_student_cannot_ledger_is_reported_and_fails_the_command(tmp_path):
    """``owdl transfer --ledger`` whose disk fills mid-transfer: samples shown, exit 2, cause named."""
    import resource

    from mesh_peers import SLOW_QUESTIONER

    (tmp_path / "slow.py").write_text(SLOW_QUESTIONER)
    port = free_port()
    with TeacherProcess("t", port, tmp_path / "t.db", extra=("--max-questions", "10000000")) as t:
        p = subprocess.Popen(
            [sys.executable, "-m", "owdl_mesh.cli.main", "transfer", "--from", "t", "--fleet",
             "itest", "--robot", "s", "--questioner", str(tmp_path / "slow.py"), "--kind", "label",
             "--max-questions", "20000", "--ledger", str(tmp_path / "s.db"), "--format", "json",
             "-e", endpoint(port), "--no-multicast-scouting"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            t.wait_log("started")  # the student's ledger is open; its transfer is being served
            # from now on the student's files cannot grow: a full disk, as the kernel reports it
            resource.prlimit(p.pid, resource.RLIMIT_FSIZE, (1, 1))
            out, err = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert p.returncode == 2, err[-2000:]
    summary = json.loads(out)
    assert summary["ok"] and summary["samples"] > 0  # what was sent is not thrown away
    # EFBIG from the kernel: SQLite's own name for it, not "cannot rollback"
    assert "(SQLITE_IOERR_WRITE); the row was not written" in summary["ledger_error"]
    assert "cannot rollback" not in err
    assert "owdl: error [ledger]" in err


def test_the_student_keeps_what_it_learns_and_says_when_nothing_is_evaluated(tmp_path):
    """Issue 13.2: without --checkpoints a student saved nothing; without --test it printed
    'top-1 None'. Now the latest model is written after every stage, with its lineage."""
    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 100, 100, 10), np.repeat([3, 7], 50), seed=0)
    student.save(tmp_path / "s0.pt")
    port = free_port()
    with TeacherProcess("tb", port, tmp_path / "tb.db", model="prototype:2:11,19"):
        r = subprocess.run(
            [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
             "itest", "--model", "s0.pt", "--teachers", "tb", "--questioner", "rr", "--max-per-class",
             "3", "--max-questions", "500", "--ledger", "s.db", "--epochs", "2", "-e", endpoint(port),
             "--no-multicast-scouting"], capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no --test set: stages are not evaluated" in r.stderr
    assert "top-1 not evaluated (no --test)" in r.stdout and "None" not in r.stdout
    assert "model → s.latest.pt" in r.stdout and "model saved to s.latest.pt" in r.stderr
    learned = MLPLocalizer.load(tmp_path / "s.latest.pt").meta
    assert {11, 19} & set(learned.classes) and learned.lineage[-1] == "stage1:rr@tb:accept"
    (stage,) = learned.extra["stages"]
    assert (stage["teacher"], stage["questioner"], stage["T"]) == ("tb", "rr", 3)
    # learned and saved: nothing waits in the inbox, and no empty folder is left (issue 25)
    assert not (tmp_path / "s.latest.pt.inbox").exists(), list((tmp_path / "s.latest.pt.inbox").iterdir())


CRASHING = '''
NAME = "crash"
ACCEPTS = ("label", "probs", "ranks")
USES_REPLAY = False


def run(teacher, rng):
    return undefined_name
'''


def test_a_crashed_questioner_says_why_and_where_in_the_student(tmp_path):
    """`owdl peer student` printed only "FAILED questioner.crashed"; `owdl transfer` gave the
    cause and the line (issue 25)."""
    _stage0_model(tmp_path / "s0.pt")
    (tmp_path / "crash.py").write_text(CRASHING)
    pa = free_port()
    with TeacherProcess("ta", pa, tmp_path / "ta.db"):
        r = subprocess.run(
            [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
             "itest", "--model", str(tmp_path / "s0.pt"), "--teachers", "ta", "--questioner",
             str(tmp_path / "crash.py"), "--max-per-class", "5", "--max-questions", "500",
             "--ledger", str(tmp_path / "s.db"), "--epochs", "1", "-e", endpoint(pa),
             "--no-multicast-scouting"], capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    cause = "questioner 'crash' raised NameError: name 'undefined_name' is not defined"
    assert f"FAILED [questioner.crashed]: {cause}" in r.stderr, r.stderr[-2000:]
    # (a sandboxed teacher's message also carries the line, "remote:s1:7 in run: …"; this
    # teacher runs unsandboxed, whose message is the exception alone)
    report = r.stdout.splitlines()
    assert report[1].startswith("stage 1 (ta): questioner.crashed") and cause in report[2], r.stdout


def test_a_student_chooses_its_teachers_by_their_cards(tmp_path):
    """Issue 13.5: with several teachers alive the student met all, sorted by name; now it
    meets those with new classes first, skips one that teaches nothing new, honours --exclude."""
    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 100, 100, 10), np.repeat([3, 7], 50), seed=0)
    student.save(tmp_path / "s0.pt")
    ports = [free_port() for _ in range(4)]
    teachers = [("ta", "prototype:1:3,7"), ("tb", "prototype:2:11,19,23"), ("tc", "prototype:3:11,29"),
                ("td", "prototype:4:31,37,41,43")]
    procs = [TeacherProcess(n, p, tmp_path / f"{n}.db", model=m) for (n, m), p in zip(teachers, ports)]
    for t in procs:
        t.start()
    try:
        r = subprocess.run(
            [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
             "itest", "--model", "s0.pt", "--discover", "4", "--exclude", "td", "--questioner", "rr",
             "--max-per-class", "2", "--max-questions", "300", "--epochs", "1", "--no-save",
             "--format", "json", *[a for p in ports for a in ("-e", endpoint(p))],
             "--no-multicast-scouting"], capture_output=True, text=True, timeout=200, cwd=tmp_path)
    finally:
        for t in procs:
            t.stop()
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert [st["teacher"] for st in out["stages"]] == ["tb", "tc"]  # 3 new classes, then 1 new
    assert "ta: skipped, its 2 classes are all known" in r.stderr
    assert "tb: met 1, 3 new classes of 3" in r.stderr and "tc: met 2, 1 new class of 2" in r.stderr
    assert "td" not in [st["teacher"] for st in out["stages"]]


def _lines_until(proc, needle: str, seen: list[str], timeout: float = 90.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            raise AssertionError(f"student exited before {needle!r}: {''.join(seen[-20:])}")
        seen.append(line)
        if needle in line:
            return
    raise AssertionError(f"no {needle!r} within {timeout} s: {''.join(seen[-20:])}")


def _drive(cmd, cwd, steps, sig):
    """Run ``cmd``; wait for each stderr line of ``steps`` (or call it), then send ``sig``.
    Returns (exit code, stdout, the rest of stderr, the stderr lines seen)."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    try:
        for step in steps:
            if isinstance(step, str):
                _lines_until(proc, step, seen)
            else:
                step()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err, seen


def test_a_following_student_meets_teachers_as_they_appear_and_resumes_without_rebuying(tmp_path):
    """Issue 13.3: --follow keeps discovering teachers, learns from each card once, survives
    its own restart (state from its model's lineage) and stops cleanly on SIGTERM."""
    import signal

    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 100, 100, 10), np.repeat([3, 7], 50), seed=0)
    student.save(tmp_path / "s0.pt")
    pa, pb = free_port(), free_port()
    cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
           "itest", "--model", "s0.pt", "--follow", "--discover", "1", "--questioner", "rr",
           "--max-per-class", "2", "--max-questions", "300", "--epochs", "1", "--format", "json",
           "-e", endpoint(pa), "-e", endpoint(pb), "--no-multicast-scouting"]
    ta = TeacherProcess("ta", pa, tmp_path / "ta.db", model="prototype:1:11,19")
    tb = TeacherProcess("tb", pb, tmp_path / "tb.db", model="prototype:2:23,29")
    with ta:
        try:  # a teacher that appears later is met too
            rc, out, err, seen = _drive(cmd, tmp_path, ["following fleet", tb.start, "[stage 2]   model saved"],
                                        signal.SIGTERM)
        finally:
            tb.stop()
        assert rc == 0, err[-2000:]
        assert any("[stage 1]   model saved" in line for line in seen)
        assert [st["teacher"] for st in json.loads(out)["stages"]] == ["ta", "tb"]
        assert [st["teacher"] for st in MLPLocalizer.load(tmp_path / "s.latest.pt").meta.extra["stages"]] \
            == ["ta", "tb"]
        # restarted with both teachers alive: it resumes and buys nothing again
        with tb:
            rc, out, err, seen = _drive([*cmd[:-1], "--discover", "2", cmd[-1]], tmp_path,
                                        ["resuming from s.latest.pt: 2 stage(s) learned (ta, tb)",
                                         "following fleet"], signal.SIGINT)
    assert rc == 0, err[-2000:]
    assert json.loads(out)["stages"] == []
    said = "".join(seen) + err  # each teacher is passed over, by its card or by the lineage
    for t in ("ta", "tb"):
        assert (f"{t}: already learned from this card; not bought again" in said
                or f"{t}: skipped, its 2 classes are all known" in said), said[-2000:]
    with Ledger(tmp_path / "s.ledger.db", readonly=True) as led:
        # bought once each (each transfer's newest row: the verdict on its delivery)
        assert [e.teacher_id for e in led.states("student").values()] == ["ta", "tb"]


def test_a_student_becomes_a_teacher_with_its_lineage_on_the_card(tmp_path):
    """Issue 13.4: the paper's recursion over the mesh: s learns from ta, then serves; a third
    robot reads s's card (learned classes, lineage) and buys samples of ta's places from s."""
    import signal

    from owdl_mesh.mesh import Discovery, ZenohTeacher
    from owdl_mesh.perception.rrf import random_rr
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import load_questioner

    from mesh_peers import FLEET, session

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 100, 100, 10), np.repeat([3, 7], 50), seed=0)
    student.save(tmp_path / "s0.pt")
    pa, ps = free_port(), free_port()
    with TeacherProcess("ta", pa, tmp_path / "ta.db", model="prototype:1:11,19"):
        proc = subprocess.Popen(
            [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
             FLEET, "--model", "s0.pt", "--teachers", "ta", "--questioner", "rr", "--max-per-class", "5",
             "--max-questions", "1000", "--epochs", "5", "--serve", "--format", "json",
             "-e", endpoint(pa), "-l", endpoint(ps), "--no-multicast-scouting"],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            learned = json.loads(proc.stdout.readline())  # the learning report comes first
            assert [st["teacher"] for st in learned["stages"]] == ["ta"] and learned["stages"][0]["ok"]
            with session(connect=[endpoint(ps)]) as ss, Discovery(ss, FLEET) as disc:
                disc.wait_for(["s"], timeout=60)
                link = ZenohTeacher(ss, FLEET, "s", requester="next-robot", timeout=30)
                card = link.card()
                assert card.lineage[0] == "supervised" and card.lineage[-1] == "stage1:rr@ta:accept"
                assert {11, 19} <= set(card.classes)
                r = link.transfer(load_questioner("rr"), Budget(max_questions=500, max_per_class=3,
                                                                max_total=30))
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert r.ok and "seccomp" in r.layers  # a stranger's questioner runs in the sandbox
    assert len(r.samples) > 0  # (which places a random question lands on is this toy model's business)
    with Ledger(tmp_path / "s.ledger.db", readonly=True) as led:  # both roles, one book
        rows = [(e.role, e.teacher_id) for e in led.entries() if e.verdict is None]
        assert [e.verdict for e in led.entries() if e.role == "student"] == [None, "accept"]
    # the teacher's rows of one transfer: served, then delivered once the receipt came
    assert [r for r in rows if r[0] == "student"] == [("student", "ta")]
    assert rows[0] == ("student", "ta") and set(rows[1:]) == {("teacher", "s")}, rows


def test_a_following_student_serves_and_reserves_after_each_stage(tmp_path):
    """``--serve --follow`` was refused. Now the student teaches from the start, and after
    each stage it learns it serves the new model: a new card digest, the stage in its lineage."""
    import signal

    from owdl_mesh.mesh import Discovery, ZenohTeacher
    from owdl_mesh.perception.rrf import random_rr
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import load_questioner

    from mesh_peers import FLEET, session

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 100, 100, 10), np.repeat([3, 7], 50), seed=0)
    student.save(tmp_path / "s0.pt")
    pa, pb, ps = free_port(), free_port(), free_port()
    cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
           FLEET, "--model", "s0.pt", "--follow", "--serve", "--questioner", "rr", "--max-per-class",
           "3", "--max-questions", "500", "--epochs", "2", "--format", "json", "-e", endpoint(pa),
           "-e", endpoint(pb), "-l", endpoint(ps), "--no-multicast-scouting"]
    tb = TeacherProcess("tb", pb, tmp_path / "tb.db", model="prototype:2:23,29")
    cards: list = []
    bought: list = []

    def card_now(expect_last: str) -> None:
        with session(connect=[endpoint(ps)]) as ss, Discovery(ss, FLEET) as disc:
            disc.wait_for(["s"], timeout=60)
            link = ZenohTeacher(ss, FLEET, "s", requester="next-robot", timeout=30)
            card = link.card()
            assert card.lineage[-1] == expect_last, card.lineage
            cards.append(card)
            if len(cards) == 2:  # the next robot buys from the re-served student
                bought.append(link.transfer(load_questioner("rr"), Budget(max_questions=300, max_per_class=2,
                                                                          max_total=20)))

    with TeacherProcess("ta", pa, tmp_path / "ta.db", model="prototype:1:11,19"):
        try:
            rc, out, err, seen = _drive(cmd, tmp_path, [
                "now teaches 2 classes", "[stage 1]   model saved", "again teaches", "following fleet",
                lambda: card_now("stage1:rr@ta:accept"), tb.start, "[stage 2]   model saved", "again teaches",
                lambda: card_now("stage2:rr@tb:accept")], signal.SIGTERM)
        finally:
            tb.stop()
    assert rc == 0, err[-2000:]
    assert [st["teacher"] for st in json.loads(out)["stages"]] == ["ta", "tb"]
    first, second = cards
    assert first.digest() != second.digest()
    assert {11, 19} <= set(first.classes) and {23, 29} <= set(second.classes)
    (r,) = bought
    assert r.ok and len(r.samples) > 0 and "seccomp" in r.layers
    with Ledger(tmp_path / "s.ledger.db", readonly=True) as led:  # learned twice, then taught
        rows = [(e.role, e.teacher_id, e.student_id) for e in led.entries() if e.verdict is None]
    assert [r[1] for r in rows if r[0] == "student"] == ["ta", "tb"]
    assert {r for r in rows if r[0] == "teacher"} == {("teacher", "s", "next-robot")}


def test_a_student_that_learns_from_no_teacher_exits_2_with_the_reason(tmp_path):
    """It used to exit 0 when its only stage failed (issue 11: lost to mesh.busy, exit 0)."""
    _stage0_model(tmp_path / "s0.pt")
    (tmp_path / "deny.toml").write_text("[policy.default]\nsamples_per_window = 0\n")
    pa = free_port()
    with TeacherProcess("ta", pa, tmp_path / "ta.db", extra=("--policy", str(tmp_path / "deny.toml"))):
        r = subprocess.run(
            [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s", "--fleet",
             "itest", "--model", str(tmp_path / "s0.pt"), "--teachers", "ta", "--questioner", "rr",
             "--max-per-class", "5", "--max-questions", "500", "--ledger", str(tmp_path / "s.db"),
             "--epochs", "1", "--format", "json", "-e", endpoint(pa), "--no-multicast-scouting"],
            capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "learned from none of the 1 teacher(s) it met (ta: budget.exceeded)" in r.stderr
    assert json.loads(r.stdout)["stages"][0]["ok"] is False  # the report is still printed


@pytest.mark.slow
def test_a_student_killed_between_delivery_and_learning_does_not_buy_again(tmp_path):
    """Issue 11: delivered but not learned before a crash used to be bought again."""
    import os
    import signal

    _stage0_model(tmp_path / "s0.pt")
    pa = free_port()
    cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", "s",
           "--fleet", "itest", "--model", str(tmp_path / "s0.pt"), "--teachers", "ta",
           "--questioner", "rr", "--max-per-class", "5", "--max-questions", "500", "--ledger",
           str(tmp_path / "s.db"), "--epochs", "1", "--format", "json", "-e", endpoint(pa),
           "--no-multicast-scouting"]
    with TeacherProcess("ta", pa, tmp_path / "ta.db", model="prototype:2:11,19"):
        # killed right after its receipt was acknowledged: delivered, recorded, not learned
        died = subprocess.run(cmd, capture_output=True, text=True, timeout=200, cwd=tmp_path,
                              env=dict(os.environ, OWDL_FAULTS="student.after_receipt=kill"))
        assert died.returncode == -signal.SIGKILL, died.stderr[-2000:]
        assert not (tmp_path / "s.latest.pt").exists()
        assert len(list((tmp_path / "s.latest.pt.inbox").glob("*.owdl"))) == 1
        again = subprocess.run(cmd, capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "received but not learned" in again.stderr
    # it did not buy again, and does not say it did (it said "30 samples bought")
    assert "learned from kept samples, nothing bought" in again.stderr, again.stderr[-2000:]
    (stage,) = json.loads(again.stdout)["stages"]
    assert stage["ok"] and stage["bought"] == 0 and stage["learned_from_kept"] > 0
    assert (tmp_path / "s.latest.pt").is_file()
    with Ledger(tmp_path / "ta.db", readonly=True) as ta, Ledger(tmp_path / "s.db", readonly=True) as sl:
        assert [e.outcome for e in ta.states().values()] == ["delivered"]  # bought once
        bought = list(sl.states())
    assert len(bought) == 1
    learned = MLPLocalizer.load(tmp_path / "s.latest.pt").meta.extra["stages"]
    assert [st["transfer_id"] for st in learned] == bought
    assert not (tmp_path / "s.latest.pt.inbox").exists()  # learned: dropped, folder and all


def _stage0_model(path) -> None:
    """A small stage-0 student (own places 3 and 7) saved at ``path``."""
    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 200, 100, 10), np.repeat([3, 7], 100), seed=0)
    student.save(path)
