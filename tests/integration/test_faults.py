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


def _teacher(tmp: Path, port: int, *, faults: str = "", via_router: int | None = None) -> Proc:
    net = (["-m", "client", "-e", endpoint(via_router)] if via_router is not None
           else ["-l", endpoint(port)])
    return Proc(["peer", "teacher", "--robot", "t1", "--fleet", FLEET, "--model", MODEL,
                 "--ledger", str(tmp / "t1.db"), "--unsandboxed", "--no-multicast-scouting",
                 "--max-per-class", "2500", "--max-total", "10000", "--max-questions", "20000",
                 *net], faults=faults, cwd=tmp).ready()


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
def test_a_kill_at_each_step_leaves_ledgers_that_tell_the_truth(tmp_path, fault, who, big,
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
    ("teacher.before_ledger", "teacher", False, "unacknowledged"),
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
        assert len(rep["reconciliation"][label]) == 1, json.dumps(rep["reconciliation"])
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
    while select.select([p.p.stderr], [], [], 0)[0]:
        line = p.p.stderr.readline()
        if not line:
            break
        buf += line
    p._log = buf  # type: ignore[attr-defined]
    return needle in buf
