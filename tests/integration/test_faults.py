"""Fault injection (issue 11): kill the teacher, the student or the router at each step of a
transfer, with real processes, and check that `owdl audit --against` tells the truth.

Each case arms one fault point (`owdl_mesh.faults`, `OWDL_FAULTS=POINT=kill|pause:FILE`) in
a real `owdl peer teacher` or `owdl transfer` process, lets the transfer run into it, and
then audits both ledgers with the real CLI: delivered rows on both sides agree, everything
else carries its label — "sent, not acknowledged", "receipt lost", "failed only on one
side" — and never reads as tampering or a disagreement. The teacher is then restarted on
the same ledger and must serve again.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from owdl_mesh.errors import LedgerError

from mesh_peers import FLEET, endpoint, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

OWDL = [sys.executable, "-m", "owdl_mesh.cli.main"]
MODEL = "prototype:0:3,7,11,19"


class Proc:
    """An owdl process; ``ready()`` waits for its ``{"event": "ready"}`` line."""

    def __init__(self, args: list[str], *, faults: str = "", cwd: Path) -> None:
        env = dict(os.environ, OWDL_FAULTS=faults)
        self.p = subprocess.Popen([*OWDL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=env, cwd=cwd)

    def ready(self) -> Proc:
        line = self.p.stdout.readline()
        assert line.startswith("{"), f"did not start: {line!r} {self.p.stderr.read()[-2000:]}"
        return self

    def finish(self, timeout: float = 90) -> tuple[int, str, str]:
        out, err = self.p.communicate(timeout=timeout)
        return self.p.returncode, out, err

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=20)
        for s in (self.p.stdout, self.p.stderr):
            if s and not s.closed:
                s.close()


def _teacher(tmp: Path, port: int, *, faults: str = "", via_router: int | None = None,
             extra: tuple[str, ...] = (), fleet: str = FLEET) -> Proc:
    net = (["-m", "client", "-e", endpoint(via_router)] if via_router is not None
           else ["-l", endpoint(port)])
    return Proc(["peer", "teacher", "--robot", "t1", "--fleet", fleet, "--model", MODEL,
                 "--ledger", str(tmp / "t1.db"), "--unsandboxed", "--no-multicast-scouting",
                 "--max-per-class", "2500", "--max-total", "10000", "--max-questions", "20000",
                 *net, *extra], faults=faults, cwd=tmp).ready()


def _student(tmp: Path, port: int, *, faults: str = "", big: bool = False,
             via_router: bool = False) -> Proc:
    # big: ~4 MB of samples, several reply frames (CHUNK_BYTES = 1 MiB), so mid-reply exists
    size = ["--max-per-class", "2500", "--max-total", "10000", "--max-questions", "20000"] if big \
        else ["--max-per-class", "3", "--max-questions", "400"]
    return Proc(["transfer", "--from", "t1", "--questioner", "rr", "--robot", "s1", "--fleet",
                 FLEET, "--ledger", str(tmp / "s1.db"), "--timeout", "4", "--retries", "0",
                 "--wait", "20", "--format", "json", "--no-multicast-scouting",
                 *(["-m", "client"] if via_router else []), "-e", endpoint(port), *size],
                faults=faults, cwd=tmp)


def _audit(tmp: Path) -> tuple[int, dict, str]:
    r = subprocess.run([*OWDL, "audit", "t1.db", "--against", "s1.db", "--teacher-id", "t1",
                        "--student-id", "s1", "--format", "json"], capture_output=True, text=True,
                       cwd=tmp, timeout=60)
    return r.returncode, (json.loads(r.stdout) if r.stdout.strip() else {}), r.stderr


def _states(tmp: Path, name: str) -> list[str]:
    from owdl_mesh.errors import LedgerTampered
    from owdl_mesh.ledger import Ledger

    path = tmp / name
    if not path.exists():
        return []
    try:
        led = Ledger(path, readonly=True)
    except LedgerTampered:
        raise
    except LedgerError:  # its writer is creating it this instant (no tables yet)
        return []
    with led:
        led.verify()
        return [e.outcome for e in led.states().values()]


def _serves_again(tmp: Path, port: int) -> None:
    """A teacher restarted on the same ledger verifies it, serves, and both sides deliver."""
    with Closing(_teacher(tmp, port)):
        rc, out, err = _student(tmp, port).finish()
        assert rc == 0, err[-1500:]
        assert json.loads(out)["receipt"] == "acknowledged"
    rc, rep, err = _audit(tmp)
    assert rc == 0, err


class Closing:
    def __init__(self, p: Proc) -> None:
        self.p = p

    def __enter__(self) -> Proc:
        return self.p

    def __exit__(self, *exc: object) -> None:
        self.p.stop()


# (fault, which process carries it, big reply, teacher state, student state, reconciliation key)
CASES = [
    ("teacher.before_ledger", "teacher", False, [], ["error"], "failed_only_student"),
    ("teacher.after_served", "teacher", False, ["served"], ["error"], "unacknowledged"),
    ("teacher.mid_reply", "teacher", True, ["served"], ["error"], "unacknowledged"),
    ("teacher.on_receipt", "teacher", False, ["served"], ["delivered"], "receipt_lost"),
    ("student.before_ledger", "student", False, ["served"], [], "unacknowledged"),
    ("student.before_receipt", "student", False, ["served"], ["delivered"], "receipt_lost"),
    ("student.after_receipt", "student", False, ["delivered"], ["delivered"], "matched"),
]


@pytest.mark.slow
@pytest.mark.parametrize("fault,who,big,t_state,s_state,label", CASES, ids=[c[0] for c in CASES])
# pytest hands the parametrized case's fields in as arguments, by name.
def test_a_kill_at_each_step_leaves_ledgers_that_tell_the_truth(tmp_path, fault, who, big,  # noqa: PLR0917
                                                                t_state, s_state, label):
    port = free_port()
    teacher = _teacher(tmp_path, port, faults=f"{fault}=kill" if who == "teacher" else "")
    with Closing(teacher):
        student = _student(tmp_path, port, big=big, faults=f"{fault}=kill" if who == "student" else "")
        rc, out, err = student.finish()
        if who == "teacher":
            teacher.p.wait(timeout=30)  # it killed itself at the fault point
            assert teacher.p.returncode == -signal.SIGKILL
        if who == "student":
            assert rc == -signal.SIGKILL, err[-1500:]
        elif s_state == ["error"]:
            assert rc == 2 and json.loads(out)["error_code"] in ("mesh.unavailable", "mesh.timeout")
        else:  # delivered, but the teacher died before it recorded the receipt
            assert rc == 0 and json.loads(out)["receipt"].startswith("failed [mesh.")
    assert _states(tmp_path, "t1.db") == t_state
    assert _states(tmp_path, "s1.db") == s_state
    rc, rep, err = _audit(tmp_path)
    assert rc == 0, f"audit after {fault}: {err}"  # a fault is labelled, never a disagreement
    rec = rep["reconciliation"]
    if label == "matched":
        assert rec["matched"] == 1
    else:
        assert len(rec[label]) == 1, json.dumps(rec)
    # totals never count an unacknowledged reply as delivered
    delivered = sum(t["transfers"] for t in rep["per_peer"].values())
    assert delivered == (1 if t_state == ["delivered"] else 0)
    _serves_again(tmp_path, port)


ROUTER_CASES = [
    # (fault point held while the router dies, in which process, big reply, label)
    # before its ledger the teacher may first see the student's token go with the router:
    # then it records the transfer cancelled, not served (labelled either way, never a
    # disagreement; one whole-suite run in several takes that path)
    ("teacher.before_ledger", "teacher", False, ("unacknowledged", "cancelled")),
    ("teacher.after_served", "teacher", False, "unacknowledged"),
    ("teacher.mid_reply", "teacher", True, "unacknowledged"),
    ("student.before_receipt", "student", False, "receipt_lost"),
]


@pytest.mark.slow
@pytest.mark.parametrize("fault,who,big,label", ROUTER_CASES, ids=[c[0] for c in ROUTER_CASES])
def test_a_router_killed_at_each_step_is_labelled_and_the_next_transfer_delivers(tmp_path, fault,
                                                                                 who, big, label):
    rport = free_port()
    router_args = ["router", "-l", endpoint(rport), "--no-multicast-scouting"]
    router = Proc(router_args, cwd=tmp_path).ready()
    gate = tmp_path / "go"
    pause = f"{fault}=pause:{gate}"
    teacher = _teacher(tmp_path, 0, faults=pause if who == "teacher" else "", via_router=rport)
    try:
        student = _student(tmp_path, rport, via_router=True, big=big,
                           faults=pause if who == "student" else "")
        deadline = time.monotonic() + 60
        while not _reached(tmp_path, fault, teacher):
            assert time.monotonic() < deadline, f"never reached {fault}"
            time.sleep(0.1)
        router.stop()  # the only path between the two is gone
        gate.touch()  # the held process goes on into a dead network
        rc, out, err = student.finish()
        if who == "student":  # it has the samples; its receipt could not reach the teacher
            assert rc == 0 and json.loads(out)["receipt"].startswith("failed [mesh."), err[-1500:]
        else:
            assert rc == 2 and json.loads(out)["error_code"] in ("mesh.unavailable", "mesh.timeout")
        router = Proc(router_args, cwd=tmp_path).ready()
        rc, rep, err = _audit(tmp_path)
        assert rc == 0, err
        labels = label if isinstance(label, tuple) else (label,)
        assert sum(len(rep["reconciliation"][x]) for x in labels) == 1, json.dumps(rep["reconciliation"])
        # the same teacher process, reconnected through the restarted router, delivers (the
        # gate stays open: its fault point is armed for the process's life)
        deadline = time.monotonic() + 40
        while True:
            rc, out, err = _student(tmp_path, rport, via_router=True).finish()
            if rc == 0 or time.monotonic() > deadline:
                break
            time.sleep(1)  # the client peers reconnect to the new router on their own schedule
        assert rc == 0, err[-1500:]
        assert json.loads(out)["receipt"] == "acknowledged"
        rc, rep, err = _audit(tmp_path)
        assert rc == 0 and rep["reconciliation"]["matched"] == 1, err
    finally:
        teacher.stop()
        router.stop()


def _reached(tmp: Path, fault: str, teacher: Proc) -> bool:
    """Whether the transfer is held at ``fault`` (judged from the ledgers it has written)."""
    t, s = _states(tmp, "t1.db"), _states(tmp, "s1.db")
    if fault == "teacher.before_ledger":  # the questioner ran; nothing recorded: give it time
        return _log_has(teacher, "started")
    if fault == "student.before_receipt":
        return s == ["delivered"]
    return t == ["served"]


def _log_has(p: Proc, needle: str) -> bool:
    """Whether the teacher logged ``needle`` (its stderr is read without blocking)."""
    import select

    buf = getattr(p, "_log", "")
    fd = p.p.stderr.fileno()
    while select.select([fd], [], [], 0)[0]:  # the fd itself: no lines hidden in a buffer
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        buf += chunk.decode("utf-8", "replace")
    p._log = buf  # type: ignore[attr-defined]
    return needle in buf


# -- issue 19: the student's restart, a fault mid-questioner, floods, the inbox, the file ----

def _stage0_model(path: Path) -> None:
    """A small stage-0 student (own places 3 and 7) saved at ``path``."""
    import numpy as np

    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 200, 100, 10), np.repeat([3, 7], 100), seed=0)
    student.save(path)


def _peer_student(tmp: Path, port: int, *, faults: str = "", out: str = "s1.pt",
                  wrap: list[str] | None = None) -> subprocess.CompletedProcess[str]:
    """``owdl peer student`` s1 meeting t1 once (rr, T = 5), its model at ``out``."""
    if not (tmp / "s0.pt").exists():
        _stage0_model(tmp / "s0.pt")
    cmd = [*OWDL, "peer", "student", "--robot", "s1", "--fleet", FLEET, "--model",
           str(tmp / "s0.pt"), "--teachers", "t1", "--questioner", "rr", "--max-per-class", "5",
           "--max-questions", "500", "--ledger", str(tmp / "s1.db"), "--out", str(tmp / out),
           "--epochs", "1", "--format", "json", "-e", endpoint(port), "--no-multicast-scouting",
           "--wait", "20"]
    return subprocess.run([*(wrap or []), *cmd], capture_output=True, text=True, timeout=200,
                          cwd=tmp, env=dict(os.environ, OWDL_FAULTS=faults))


def _learned(model: Path) -> list[str]:
    from owdl_mesh.localizers.mlp import MLPLocalizer

    return [st["transfer_id"] for st in MLPLocalizer.load(model).meta.extra["stages"]]


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["student.after_inbox", "student.before_receipt"])
def test_a_student_killed_before_its_row_or_its_receipt_records_and_acknowledges_on_restart(
        tmp_path, fault):
    """Findings 1 and 2: killed after its inbox write and before its ``delivered`` row (or
    after the row, before the receipt), the restart learned from the inbox with no row of
    its own and never sent the receipt: the teacher ended "sent, not acknowledged" for a
    transfer the student's model lists as learned. Now the restart writes the missing row
    from the authenticated inbox record, sends the owed receipt, and both sides say
    delivered."""
    port = free_port()
    with Closing(_teacher(tmp_path, port)):
        died = _peer_student(tmp_path, port, faults=f"{fault}=kill")
        assert died.returncode == -signal.SIGKILL, died.stderr[-2000:]
        assert _states(tmp_path, "s1.db") == ([] if fault == "student.after_inbox" else ["delivered"])
        assert _states(tmp_path, "t1.db") == ["served"]
        again = _peer_student(tmp_path, port)
        assert again.returncode == 0, again.stderr[-2000:]
        assert "received but not learned" in again.stderr
    assert _states(tmp_path, "s1.db") == ["delivered"]
    assert _states(tmp_path, "t1.db") == ["delivered"]  # the owed receipt arrived: bought once
    from owdl_mesh.ledger import Ledger

    with Ledger(tmp_path / "s1.db", readonly=True) as led:
        assert _learned(tmp_path / "s1.pt") == list(led.states())  # learned what it recorded
    rc, rep, err = _audit(tmp_path)
    assert rc == 0 and rep["reconciliation"]["matched"] == 1, (err, rep.get("reconciliation"))
    assert sum(t["transfers"] for t in rep["per_peer"].values()) == 1


SLOW_WORK_QUESTIONER = '''
"""One question at a time, with some arithmetic between: a questioner that is still running
when the test cuts the path (it stops at its next ask once the teacher cancels it)."""
import numpy as np

NAME = "slowwork"
ACCEPTS = ("label", "probs", "ranks")
USES_REPLAY = False


def run(teacher, rng):
    m = rng.standard_normal((120, 120))
    for _ in range(teacher.questions_left):
        m = np.linalg.inv(m + 120 * np.eye(120))
        x = np.zeros((1, teacher.n_inputs), np.float32)
        x[0, rng.integers(teacher.n_inputs)] = 1.0
        teacher.ask(x)
    return {"history": [0]}
'''


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["router killed", "teacher stopped"])
def test_a_fault_while_the_questioner_runs_reconciles_as_cancelled_by_a_fault(tmp_path, fault):
    """Finding 3: the teacher records ``mesh.cancelled`` with the budget it granted (its
    student's token went with the router, or the student gave up on a SIGSTOPped teacher),
    the student ``mesh.unavailable``/``timeout`` with no grant and 0 bytes. The audit used
    to exit 2 with "1 mismatching" — the verdict the docs keep for a lost or altered file.
    Now it is labelled and exits 0."""
    rport = free_port()
    router_args = ["router", "-l", endpoint(rport), "--no-multicast-scouting"]
    router = Proc(router_args, cwd=tmp_path).ready()
    (tmp_path / "slow.py").write_text(SLOW_WORK_QUESTIONER)
    # stopped: a short wall time, so the student gives up (its deadline) while it is stopped.
    # A fleet of its own: a t1 another test left reconnecting to a reused port must not
    # answer too. (The mesh.duplicate this test saw twice in whole-suite runs was not that:
    # Zenoh's own timeouts from two runtimes on the stalled path were counted as robots;
    # tests/unit/test_mesh_repliers.py.)
    fleet = f"faults-{tmp_path.name[-24:]}".replace("_", "-")
    teacher = _teacher(tmp_path, 0, via_router=rport, fleet=fleet,
                       extra=("--wall-time", "3") if fault == "teacher stopped" else ())
    try:
        student = Proc(["transfer", "--from", "t1", "--questioner", str(tmp_path / "slow.py"),
                        "--kind", "label", "--robot", "s1", "--fleet", fleet, "--ledger",
                        str(tmp_path / "s1.db"), "--timeout", "4", "--retries", "0", "--wait",
                        "20", "--format", "json", "--no-multicast-scouting", "-m", "client",
                        "-e", endpoint(rport), "--max-questions", "20000"], cwd=tmp_path)
        deadline = time.monotonic() + 60
        while not _log_has(teacher, "started"):
            assert time.monotonic() < deadline, "the transfer never started"
            time.sleep(0.05)
        if fault == "router killed":
            router.stop()  # the only path between the two is gone while the questioner runs
        else:
            teacher.p.send_signal(signal.SIGSTOP)
        rc, out, err = student.finish()
        assert rc == 2 and json.loads(out)["error_code"] in ("mesh.unavailable", "mesh.timeout")
        if fault == "teacher stopped":
            teacher.p.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + 60
        while _states(tmp_path, "t1.db") != ["error"]:  # the cancelled questioner's row
            assert time.monotonic() < deadline, _states(tmp_path, "t1.db")
            time.sleep(0.1)
    finally:
        teacher.stop()
        router.stop()
    from owdl_mesh.ledger import Ledger

    with Ledger(tmp_path / "t1.db", readonly=True) as t:
        (row,) = t.states("teacher").values()
    assert row.granted, row  # it had granted a budget and begun
    if fault == "router killed":
        assert row.error_code == "mesh.cancelled", row
    rc, rep, err = _audit(tmp_path)
    assert rc == 0, err  # an ordinary fault is labelled, never a disagreement
    assert rep["reconciliation"]["cancelled"] == [row.transfer_id], rep["reconciliation"]
    text = subprocess.run([*OWDL, "audit", "t1.db", "--against", "s1.db"], capture_output=True,
                          text=True, cwd=tmp_path, timeout=60)
    assert text.returncode == 0 and "failed on both sides, cancelled by a fault" in text.stdout


FLOODER = '''
"""Receipts for made-up transfer ids under {n} made-up requester ids, as fast as one
process sends them, for {seconds} s; prints how many it sent and how many answers came."""
import sys, threading, time, uuid
from owdl_mesh.mesh import ZenohOptions, keys, open_session
from owdl_mesh.service.envelope import encode_request

session = open_session(ZenohOptions.loopback(connect=[sys.argv[1]]))
answers = [0]
lock = threading.Lock()

def on_reply(reply):
    with lock:
        answers[0] += 1

sent = 0
end = time.monotonic() + {seconds}
while time.monotonic() < end:
    who = f"flood{{sent % {n}}}"
    payload = encode_request("receipt", request_id=uuid.uuid4().hex, requester=who,
                             body={{"transfer_id": uuid.uuid4().hex, "reply_sha256": "0" * 64}})
    session.get(keys.op_key("{fleet}", "t1", "receipt", who), on_reply, payload=payload,
                timeout=2.0)
    sent += 1
    if sent % 200 == 0:
        time.sleep(0.001)  # let the replies in
print(sent, answers[0], flush=True)
session.close()
'''


@pytest.mark.slow
def test_a_receipt_flood_under_made_up_ids_does_not_cost_an_honest_delivery(tmp_path):
    """Finding 4: thousands of receipts a second for unknown transfer ids under 16 made-up
    requesters kept the teacher's one receipt worker busy and its queue full; an honest
    receipt got ``mesh.busy``, was not retried, and a delivered transfer was ledgered
    ``abandoned``. Now unknown ids are refused from memory in the callback (never queued),
    per requester at most 20 answers a second, and a busy receipt is retried inside the
    receipt window: the honest transfer ends delivered on both sides, the audit exits 0."""
    port = free_port()
    with Closing(_teacher(tmp_path, port)) as teacher:
        (tmp_path / "flood.py").write_text(FLOODER.format(n=16, seconds=12, fleet=FLEET))
        flood = subprocess.Popen([sys.executable, str(tmp_path / "flood.py"), endpoint(port)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(2)  # the flood is running (a load, not a readiness wait)
            results = [_student(tmp_path, port).finish() for _ in range(3)]
            out, err = flood.communicate(timeout=60)
        finally:
            if flood.poll() is None:
                flood.kill()
                flood.wait()
        sent, answered = map(int, out.split())
        assert sent > 2000, (out, err[-1500:])  # it did flood
        for rc, out, err in results:
            assert rc == 0 and json.loads(out)["receipt"] == "acknowledged", err[-1500:]
        assert teacher.p.poll() is None  # still serving
        teacher.p.terminate()
        log = getattr(teacher, "_log", "") + teacher.p.stderr.read()
    # charged to the ids that sent it, in the teacher's log (every 10 s)
    assert "receipt(s) for transfers it is not waiting on from 16 requester(s)" in log, log[-3000:]
    assert _states(tmp_path, "t1.db") == ["delivered"] * 3
    rc, rep, err = _audit(tmp_path)
    assert rc == 0 and rep["reconciliation"]["matched"] == 3, err


@pytest.mark.slow
def test_a_receipt_mismatch_does_not_tell_the_hash_of_the_reply(tmp_path):
    """Finding 5: ``receipt.mismatch`` echoed the first 12 hex digits of the real sha256 —
    an oracle for whoever guesses receipts. Now it says only that they differ."""
    from owdl_mesh.errors import ReceiptMismatch
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.mesh import MeshClient, ZenohOptions, open_session

    port = free_port()
    with Closing(_teacher(tmp_path, port)):
        rc, out, err = _student(tmp_path, port).finish()
        assert rc == 0, err
        tid = json.loads(out)["transfer_id"]
        with Ledger(tmp_path / "t1.db", readonly=True) as t:
            real = t.state(tid, "teacher").reply_sha256
        session = open_session(ZenohOptions.loopback(connect=[endpoint(port)]))
        try:
            client = MeshClient(session, FLEET, "s1", timeout=10)
            for tries in ("0" * 64, real[:12] + "0" * 52):  # acknowledged, then a guess
                with pytest.raises(ReceiptMismatch) as caught:
                    client.request("t1", "receipt", {"transfer_id": tid, "reply_sha256": tries})
                assert real[:6] not in str(caught.value), str(caught.value)
        finally:
            session.close()
    assert _states(tmp_path, "t1.db") == ["delivered"]
    assert _audit(tmp_path)[0] == 0


def _edit_record(path: Path, how: str) -> None:
    """Change one kept inbox record the way finding 7's probe did."""
    text = path.read_text()
    if how == "key renamed":  # one byte: "teacher" → "teachez"
        assert '"teacher":' in text
        path.write_text(text.replace('"teacher":', '"teachez":', 1))
    else:  # the granted T raised, 5 → 90 (the probe: 10 → 90)
        doc = json.loads(text)
        doc.get("row", doc)["granted"]["max_per_class"] = 90  # (older records have no "row")
        path.write_text(json.dumps(doc, sort_keys=True))


@pytest.mark.slow
@pytest.mark.parametrize("how", ["key renamed", "granted T raised"])
def test_an_edited_inbox_record_is_moved_aside_with_one_line_and_never_learned(tmp_path, how):
    """Finding 7: a one-byte key rename in an inbox record crashed ``owdl peer student``
    with a KeyError traceback (exit 1) and the entry stayed; a raised grant was used
    unchecked and the lineage recorded it. Now the record fails its authentication (an
    HMAC with a key in the student's ledger), is moved to ``rejected/`` with one line, and
    the student buys again; both ledgers reconcile."""
    port = free_port()
    with Closing(_teacher(tmp_path, port)):
        died = _peer_student(tmp_path, port, faults="student.after_receipt=kill")
        assert died.returncode == -signal.SIGKILL, died.stderr[-2000:]
        inbox = tmp_path / "s1.pt.inbox"
        (record,) = inbox.glob("*.json")
        _edit_record(record, how)
        again = _peer_student(tmp_path, port)
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr[-3000:]
    assert f"entry {record.stem} is not used: its record does not authenticate" in again.stderr
    assert (inbox / "rejected" / record.name).is_file() and not record.exists()
    (stage,) = json.loads(again.stdout)["stages"]
    assert stage["ok"] and stage["bought"] == 20  # bought again, at the granted T = 5
    from owdl_mesh.localizers.mlp import MLPLocalizer

    (learned,) = MLPLocalizer.load(tmp_path / "s1.pt").meta.extra["stages"]
    assert learned["transfer_id"] != record.stem
    rc, rep, err = _audit(tmp_path)
    assert rc == 0 and rep["reconciliation"]["matched"] == 2, err


@pytest.mark.slow
def test_a_full_disk_during_the_inbox_write_leaves_no_temp_file_and_no_traceback(tmp_path):
    """Finding 7: a full disk during the inbox write left a partial ``.<tid>.owdl.tmp`` that
    kept the disk full; the model save then failed with a raw traceback. Now the temp file
    is removed, the failure is one line, and the transfer is still recorded and
    acknowledged. The student's --out folder is a 64 KiB tmpfs of its own mount namespace
    (``unshare -rm``), nearly filled before it starts."""
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-rm", "true"], capture_output=True).returncode != 0:
        pytest.skip("cannot make a mount namespace here (unshare -rm)")
    small = tmp_path / "small"
    small.mkdir()
    listing = tmp_path / "listing.txt"
    script = (f"mount -t tmpfs -o size=64k tmpfs {small} && "
              f"head -c 60000 /dev/zero > {small}/filler && \"$@\"; rc=$?; "
              f"ls -a {small} {small}/s1.pt.inbox > {listing} 2>&1; exit $rc")
    port = free_port()
    with Closing(_teacher(tmp_path, port)):
        r = _peer_student(tmp_path, port, out="small/s1.pt",
                          wrap=["unshare", "-rm", "sh", "-c", script, "sh"])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.returncode in (0, 2), r.stderr[-3000:]
    assert "could not keep transfer" in r.stderr and "No space left on device" in r.stderr
    left = listing.read_text()
    assert ".tmp" not in left, left  # nothing partial keeps the disk full
    if r.returncode == 2:  # the model did not fit either: one line, not a traceback
        assert "owdl: error [model]: stage 1: cannot save the model" in r.stderr
        assert "No space left on device" in r.stderr.split("[model]")[1]
    assert _states(tmp_path, "s1.db") == ["delivered"]
    assert _states(tmp_path, "t1.db") == ["delivered"]
    rc, rep, err = _audit(tmp_path)
    assert rc == 0 and rep["reconciliation"]["matched"] == 1, err


def _flip_in_index(db: Path, transfer_id: str) -> None:
    """Change one hex digit of ``transfer_id`` where the ``transfers_tid`` index holds it."""
    import sqlite3

    con = sqlite3.connect(db)
    try:
        page_size = con.execute("PRAGMA page_size").fetchone()[0]
        (root,) = con.execute("SELECT rootpage FROM sqlite_master WHERE name = 'transfers_tid'"
                              ).fetchone()
    finally:
        con.close()
    data = bytearray(db.read_bytes())
    start = (root - 1) * page_size
    at = data.find(transfer_id.encode(), start, start + page_size)
    assert at >= 0, "the id is not in the index's root page"
    data[at] = ord("0") if data[at] != ord("0") else ord("1")
    db.write_bytes(bytes(data))


@pytest.mark.slow
def test_a_flipped_byte_in_the_ledger_index_fails_the_audit_and_the_open(tmp_path):
    """Finding 8: a byte flipped in the ``transfers_tid`` index passed ``owdl audit`` ("chain
    verified") while lookups by transfer id returned the wrong row. Now the audit and the
    open for writing run SQLite's integrity check and stop with ``[ledger.corrupt]``."""
    port = free_port()
    with Closing(_teacher(tmp_path, port)):
        outs = [_student(tmp_path, port).finish() for _ in range(2)]
    assert all(rc == 0 for rc, _, _ in outs)
    tid = json.loads(outs[0][1])["transfer_id"]
    _flip_in_index(tmp_path / "t1.db", tid)
    r = subprocess.run([*OWDL, "audit", "t1.db"], capture_output=True, text=True, cwd=tmp_path,
                       timeout=60)
    assert r.returncode == 2 and "owdl: error [ledger.corrupt]" in r.stderr, (r.stdout, r.stderr)
    assert "transfers_tid" in r.stderr and "Traceback" not in r.stderr
    rc, rep, err = _audit(tmp_path)
    assert rc == 2 and "[ledger.corrupt]" in err  # the file was altered: the one exit-2 case
    teacher = Proc(["peer", "teacher", "--robot", "t1", "--fleet", FLEET, "--model", MODEL,
                    "--ledger", str(tmp_path / "t1.db"), "--unsandboxed",
                    "--no-multicast-scouting", "-l", endpoint(free_port())], cwd=tmp_path)
    rc, out, err = teacher.finish(timeout=60)
    assert rc == 2 and "[ledger.corrupt]" in err and "refusing to append" in err, err[-2000:]


@pytest.mark.slow
# One scenario told from start to end (the load, the refusal, the line, the counts): split,
# it would read as pieces of a story the reader has to put back together.
def test_a_student_refused_busy_holds_its_place_in_line_against_newcomers(tmp_path):  # noqa: PLR0915
    """Finding 6: under steady load a refused student's retry raced every other student's
    for the room that freed up, so some got 18 transfers and others 1 in the same minute.
    Now a busy reply gives the refused student a place in line (``position``) that is held
    for it: the room that frees up is its own, whoever asks first."""
    from owdl_mesh.errors import Busy
    from owdl_mesh.mesh import MeshClient, ZenohOptions, open_session
    from owdl_mesh.service.client import new_transfer_id, transfer_body
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram

    port = free_port()
    slow = QuestionerProgram.from_source(SLOW_WORK_QUESTIONER, origin="slow.py")
    teacher = Proc(["peer", "teacher", "--robot", "t1", "--fleet", FLEET, "--model", MODEL,
                    "--ledger", str(tmp_path / "t1.db"), "--unsandboxed",
                    "--no-multicast-scouting", "-l", endpoint(port), "--transfer-workers", "1",
                    "--queue-size", "1", "--wall-time", "4"], cwd=tmp_path).ready()
    session = open_session(ZenohOptions.loopback(connect=[endpoint(port)]))
    try:
        def client(who: str) -> MeshClient:
            return MeshClient(session, FLEET, who, timeout=30)

        def body() -> dict:
            return transfer_body(slow, Budget(max_questions=20000, max_per_class=2,
                                              kind="label"), transfer_id=new_transfer_id())

        def ask(who: str) -> int | None:
            """None: admitted (and served); else its place in line."""
            try:
                client(who).request("t1", "transfer", body(), timeout=30)
            except Busy as exc:
                assert exc.detail["retry_after_s"] > 0, exc.detail
                return exc.detail.get("position", -1)
            return None

        import threading

        served: dict[str, int | None] = {}
        runs = [threading.Thread(target=lambda w=w: served.__setitem__(w, ask(w)))
                for w in ("a", "b")]
        runs[0].start()
        deadline = time.monotonic() + 30
        while not _log_has(teacher, "from a started"):  # a holds the one worker
            assert time.monotonic() < deadline
            time.sleep(0.05)
        runs[1].start()  # b takes the one queue slot
        deadline = time.monotonic() + 30
        # wait until b really waits in the queue (the load the teacher announces beside its
        # card), or c could take the slot itself and be served instead of placed in line
        while client("probe").request("t1", "card", {}, timeout=10).get(
                "load", {}).get("queued", 0) < 1:
            assert time.monotonic() < deadline, "b never waited in the queue"
            time.sleep(0.05)
        while True:
            first = ask("c")
            if first is not None and first >= 0:  # queue full: c is in line
                break
            assert time.monotonic() < deadline, "c was never given a place in line"
            time.sleep(0.05)
        assert first == 0
        assert ask("d") == 1 and ask("c") == 0  # places are kept in order, asked again
        places: list[int | None] = []

        def c_comes_back() -> None:  # as a student told to come back soon does
            while True:
                places.append(ask("c"))
                if places[-1] is None:
                    return
                time.sleep(0.1)

        late = threading.Thread(target=c_comes_back)
        late.start()
        deadline = time.monotonic() + 30
        while not _log_has(teacher, "from b started"):  # a is done: b runs, a slot is free
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert ask("d") is not None  # the free slot is c's, whoever asks first
        for t in (*runs, late):
            t.join(timeout=60)
        assert served == {"a": None, "b": None}, served
        assert places[-1] is None and set(places[:-1]) <= {0}, places  # c: first in line, served
    finally:
        session.close()
        teacher.stop()
    assert _audit(tmp_path)[0] in (0, 2)  # (raw requests send no receipts: not audited here)
