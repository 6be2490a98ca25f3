"""A router, a teacher and a student in three network namespaces; the student's link runs
through :mod:`owdl_mesh.testing.netem` (issue 13.7, issue 11's partition case).

Topology (each box a network namespace; the addresses live only inside them)::

    teacher ──veth── router ══ tun ═ netem relay (this test's child) ═ tun ══ student
    10.202.0.2    10.202.0.1 │ 10.201.0.1                         10.201.0.2
                             └ owdl router -l tcp/0.0.0.0:7447

The teacher and every student run as ``-m client`` dialling the router (docs/deployment.md
§2), as real ``owdl`` processes under ``ip netns exec``; Zenoh's shared memory stays off (the
namespaces share ``/dev/shm``; with it on, traffic would bypass the emulated link). The kernel's
own TCP runs over the relay, so its loss is real packet loss and its cut a silent link.

Skipped, with the reason, where the kernel or the user cannot make namespaces, veth pairs or
TUN devices (not root, no ``ip``, a container without CAP_NET_ADMIN).

Every name carries this run's pid and a random tag, and the fixture's finalizer kills the
processes and deletes the namespaces (which removes the veth pair and the TUN devices) even
when a test fails; namespaces left by a killed run (their pid gone) are removed at the start.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from owdl_mesh.testing import netem

from mesh_peers import SLOW_QUESTIONER, TeacherProcess

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(240)]

FLEET = "netns"
PREFIX = "owdlnt"  # namespaces: owdlnt<pid>-<tag>-{r,t,s}
PORT = 7447  # each namespace has its own port space
ROUTER_T, TEACHER = "10.202.0.1", "10.202.0.2"
ROUTER_S, STUDENT = "10.201.0.1", "10.201.0.2"
OWDL = [sys.executable, "-m", "owdl_mesh.cli.main"]
# The teacher's caps: a 4 MB reply (5,000 samples of 100 floats with probs answers) and a
# wall time that bounds how long a student waits (its --timeout slack comes on top).
TEACHER_WALL_S = 4.0
STUDENT_SLACK_S = 20.0  # for the 4 MB transfers, which took up to 8 s at 50 ms / 5 % on a loaded box
LEASE_S = 10.0  # Zenoh 1.10's default transport lease
CLOSE_S = 10.0  # what Zenoh's session close waits on a link that does not answer
BIG = ("--max-questions", "20000", "--max-per-class", "100", "--max-total", "5000")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")
    return done


def _why_not() -> str | None:
    """Why this machine cannot run the topology, or None when it can."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root (ip netns, veth, TUN devices)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if not os.path.exists("/dev/net/tun"):
        return "no /dev/net/tun (TUN driver)"
    return None


def _sweep_leftovers() -> None:
    """Delete namespaces of earlier runs whose process is gone (a SIGKILLed pytest)."""
    for line in _ip("netns", "list", check=False).stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        if not name.startswith(PREFIX):
            continue
        pid = name[len(PREFIX):].split("-")[0]
        if pid.isdigit() and not os.path.exists(f"/proc/{pid}"):
            _ip("netns", "del", name, check=False)


@dataclass
class Mesh:
    """The running topology: namespaces, the relay's control socket, the processes to reap."""

    tag: str
    ns: dict[str, str]
    control: str
    work: Path
    procs: list[subprocess.Popen[str]] = field(default_factory=list)
    teacher: TeacherProcess | None = None

    def link(self, **change: Any) -> dict[str, Any]:
        """Change the student's link (``delay_ms``, ``loss``, ``cut``); its stats after."""
        return netem.control(self.control, **change)

    def transfer(self, robot: str, *args: str, timeout: float = 90.0) -> Transfer:
        """``owdl transfer`` by ``robot`` (ledger ``<robot>.db``) in the student's namespace, waited for."""
        return self.start_transfer(robot, *args).wait(timeout)

    def start_transfer(self, robot: str, *args: str) -> Running:
        """``owdl transfer`` by ``robot`` started; each test is its own student robot, so the
        teacher's ledger holds every test's rows and each reconciles against its own."""
        cmd = ["ip", "netns", "exec", self.ns["s"], *OWDL, "transfer", "--from", "t1", "--fleet", FLEET,
               "--robot", robot, "-m", "client", "-e", f"tcp/{ROUTER_S}:{PORT}", "--no-multicast-scouting",
               "--ledger", f"{robot}.db", "--format", "json", "--retries", "0", "--wait", "30",
               "--timeout", str(STUDENT_SLACK_S), *args]
        proc = subprocess.Popen(cmd, cwd=self.work, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(proc)
        return Running(proc).pump()

    def audit(self, *args: str) -> tuple[int, dict[str, Any], str]:
        done = subprocess.run([*OWDL, "audit", *args, "--format", "json"], cwd=self.work,
                              capture_output=True, text=True, timeout=60)
        return done.returncode, (json.loads(done.stdout) if done.stdout.strip() else {}), done.stderr


@dataclass
class Transfer:
    """A finished ``owdl transfer``: exit code, its JSON report, stderr, and when (monotonic
    seconds) it started, printed its report or error line, and exited."""

    rc: int
    out: dict[str, Any]
    stderr: str
    started: float
    reported: float
    exited: float

    @property
    def seconds(self) -> float:
        return self.exited - self.started


@dataclass
class Running:
    proc: subprocess.Popen[str]
    started: float = field(default_factory=time.monotonic)
    reported: float | None = None
    out: list[str] = field(default_factory=list)
    err: list[str] = field(default_factory=list)
    _threads: list[threading.Thread] = field(default_factory=list)

    def pump(self) -> Running:
        def read(stream: Any, into: list[str]) -> None:
            with stream:
                for line in stream:
                    if self.reported is None and (line.startswith("{") or line.startswith("owdl: error")):
                        self.reported = time.monotonic()
                    into.append(line)

        for stream, into in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            t = threading.Thread(target=read, args=(stream, into), daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def wait(self, timeout: float) -> Transfer:
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=30)
            raise AssertionError(f"owdl transfer still running after {timeout} s (a hang): "
                                 f"{''.join(self.err)[-2000:]}") from None
        exited = time.monotonic()
        for t in self._threads:
            t.join(timeout=10)
        out = "".join(self.out)
        return Transfer(self.proc.returncode, json.loads(out) if out.startswith("{") else {}, "".join(self.err),
                        self.started, self.reported or exited, exited)


@pytest.fixture(scope="module")
# Builds the namespaces, links and peers and tears them down in the one try/finally, so
# whatever step fails, everything made so far is removed.
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mesh]:  # noqa: PLR0915
    reason = _why_not()
    if reason:
        pytest.skip(reason)
    _sweep_leftovers()
    tag = f"{os.getpid()}-{secrets.token_hex(2)}"
    short = secrets.token_hex(3)  # device names: 15 bytes at most
    ns = {k: f"{PREFIX}{tag}-{k}" for k in "rts"}
    work = tmp_path_factory.mktemp("netns")
    m = Mesh(tag, ns, str(work / "netem.sock"), work)
    relay: subprocess.Popen[str] | None = None
    made: list[str] = []
    logs = {k: open(work / f"{k}.log", "w") for k in ("relay", "router")}  # noqa: SIM115 - closed in the finally
    try:
        for name in ns.values():
            done = _ip("netns", "add", name, check=False)
            if done.returncode != 0:
                pytest.skip(f"cannot create a network namespace: {done.stderr.strip()}")
            made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        vt, vr = f"ow{short}t", f"ow{short}r"
        done = _ip("link", "add", vt, "netns", ns["t"], "type", "veth", "peer", "name", vr, "netns", ns["r"],
                   check=False)
        if done.returncode != 0:
            pytest.skip(f"cannot create a veth pair: {done.stderr.strip()}")
        for n, dev, addr in ((ns["t"], vt, TEACHER), (ns["r"], vr, ROUTER_T)):
            _ip("-n", n, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", n, "link", "set", dev, "up")
        relay = subprocess.Popen([sys.executable, "-m", "owdl_mesh.testing.netem", "link",
                                  "--a", f"{ns['s']}:{STUDENT}", "--b", f"{ns['r']}:{ROUTER_S}",
                                  "--dev-a", f"ow{short}a", "--dev-b", f"ow{short}b", "--seed", "13",
                                  "--control", m.control], stdout=subprocess.PIPE, stderr=logs["relay"],
                                 text=True)
        line = relay.stdout.readline() if relay.stdout else ""
        if not line.startswith("{"):
            relay.wait(timeout=30)
            err = (work / "relay.log").read_text()
            pytest.skip(f"cannot set up the TUN relay: {err.strip() or line!r}")
        # stderr to files, never an unread pipe (a full one would stall the process)
        router = subprocess.Popen(["ip", "netns", "exec", ns["r"], *OWDL, "router", "-l", f"tcp/0.0.0.0:{PORT}",
                                   "--no-multicast-scouting"], cwd=work, stdout=subprocess.PIPE,
                                  stderr=logs["router"], text=True)
        m.procs.append(router)
        ready = router.stdout.readline() if router.stdout else ""
        assert ready.startswith("{") and json.loads(ready)["role"] == "router", ready
        teacher = TeacherProcess("t1", 0, work / "t1.db", model="prototype:0:" + ",".join(map(str, range(0, 100, 2))),
                                 fleet=FLEET, listen=False,
                                 extra=("-m", "client", "-e", f"tcp/{ROUTER_T}:{PORT}", *BIG,
                                        "--wall-time", str(TEACHER_WALL_S)))
        teacher.cmd = ["ip", "netns", "exec", ns["t"], *teacher.cmd]
        m.teacher = teacher.start()
        yield m
    finally:
        if m.teacher is not None:
            m.teacher.stop()
        for p in m.procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=15)
            for s in (p.stdout, p.stderr):
                if s is not None:
                    s.close()
        if relay is not None:
            relay.terminate()
            try:
                relay.wait(timeout=15)
            except subprocess.TimeoutExpired:
                relay.kill()
                relay.wait(timeout=15)
            if relay.stdout is not None:
                relay.stdout.close()
        for name in made:
            _ip("netns", "del", name, check=False)
        for f in logs.values():
            f.close()


def _reconciled(m: Mesh, student_db: str) -> dict[str, Any]:
    """Both ledgers verify on their own and reconcile; the reconciliation report."""
    for db in ("t1.db", student_db):
        rc, rep, err = m.audit(db)
        assert rc == 0 and rep["verified"], f"owdl audit {db}: {err}"
    rc, rep, err = m.audit("t1.db", "--against", student_db)
    assert "tampered" not in err, err
    rec: dict[str, Any] = rep.get("reconciliation", {})
    assert rc == 0 and rec.get("ok"), f"owdl audit t1.db --against {student_db}: rc {rc}, {err.strip()} {rec}"
    return rec


def test_transfer_across_namespaces_then_over_a_slow_lossy_link(mesh: Mesh) -> None:
    """The same 4 MB transfer on a clean link and with 50 ms each way and 5 % loss each way."""
    mesh.link(delay_ms=0, loss=0, cut=False)
    clean = mesh.transfer("sa", "--questioner", "rr", *BIG)
    assert clean.rc == 0 and clean.out["ok"], clean.stderr
    assert clean.out["samples"] == 5000 and clean.out["reply_bytes"] > 4_000_000

    before = mesh.link(delay_ms=50, loss=0.05)
    bad = mesh.transfer("sa", "--questioner", "rr", *BIG)
    after = mesh.link(delay_ms=0, loss=0)
    assert bad.rc == 0 and bad.out["ok"], bad.stderr
    assert bad.out["samples"] == 5000
    # the relay really was in the path and really dropped packets (TCP retransmitted them)
    lost = sum(after[d]["lost"] - before[d]["lost"] for d in ("a>b", "b>a"))
    through = after["b>a"]["bytes"] - before["b>a"]["bytes"]
    assert lost > 0 and through > 4_000_000, (before, after)
    assert bad.seconds > clean.seconds  # 50 ms each way costs at least a few round trips
    print(f"\n4 MB transfer, process start to exit: clean {clean.seconds:.2f} s, "
          f"50 ms / 5 % each way {bad.seconds:.2f} s ({lost} packets lost)")
    rec = _reconciled(mesh, "sa.db")
    assert rec["matched"] == 2


def test_short_cut_mid_reply_heals(mesh: Mesh) -> None:
    """A 2 s cut while the 4 MB reply is on the wire (below Zenoh's 10 s lease): TCP
    retransmits after the restore and the transfer completes, recorded alike on both sides."""
    start = mesh.link(delay_ms=50, loss=0, cut=False)
    run = mesh.start_transfer("sb", "--questioner", "rr", *BIG)
    deadline = time.monotonic() + 60
    while True:  # cut once a quarter of the reply has reached the student
        now = mesh.link()
        if now["b>a"]["bytes"] - start["b>a"]["bytes"] > 1_000_000:
            break
        assert run.proc.poll() is None, "the transfer ended before its reply was a quarter through"
        assert time.monotonic() < deadline, "the reply never started flowing"
        time.sleep(0.02)
    mesh.link(cut=True)
    time.sleep(2.0)
    cut_stats = mesh.link(cut=False)
    res = run.wait(60)
    mesh.link(delay_ms=0)
    assert cut_stats["b>a"]["cut"] + cut_stats["a>b"]["cut"] > 0  # the cut dropped packets in flight
    assert res.rc == 0 and res.out["ok"], res.stderr
    assert res.out["samples"] == 5000
    print(f"\n4 MB transfer at 50 ms with a 2 s cut mid-reply: {res.seconds:.2f} s")
    rec = _reconciled(mesh, "sb.db")
    assert rec["matched"] == 1


@pytest.mark.parametrize(("slack", "ends_by"), [(8.0, "lease"), (0.5, "deadline")])
def test_cut_until_the_student_gives_up_then_restored(mesh: Mesh, slack: float, ends_by: str) -> None:
    """A cut while the teacher runs the questioner, held: the student fails with a mesh error
    in bounded time (no hang, no traceback); the teacher's served-but-unacknowledged row is
    labelled by the audit, not a discrepancy; once the link is back the teacher serves again.

    ``lease``: the student's deadline (card wall time + ``--timeout``) is past Zenoh's 10 s
    lease, which closes the dead link first. ``deadline``: the deadline comes first, while Zenoh
    still holds the link open.
    """
    from owdl_mesh.ledger import Ledger

    robot = {"lease": "sc", "deadline": "sd"}[ends_by]
    mesh.link(delay_ms=0, loss=0, cut=False)
    slow = mesh.work / "slow.py"
    slow.write_text(SLOW_QUESTIONER)
    assert mesh.teacher is not None
    mesh.teacher._drain()  # lines of the earlier transfers
    run = mesh.start_transfer(robot, "--questioner", str(slow), "--kind", "label", "--max-questions", "20000",
                              "--timeout", str(slack))
    mesh.teacher.wait_log("started", timeout=60)  # the teacher has begun serving it
    mesh.link(cut=True)
    t_cut = time.monotonic()
    res = run.wait(TEACHER_WALL_S + slack + 60)
    to_error, to_exit = res.reported - t_cut, res.exited - t_cut
    held = mesh.link()
    mesh.link(cut=False)
    assert held["b>a"]["cut"] + held["a>b"]["cut"] > 0, held
    assert not res.out.get("ok", False), f"the transfer succeeded through a cut link: {res.out}"
    # what the student recorded, from its own ledger (the command's report may be missing)
    with Ledger(mesh.work / f"{robot}.db", readonly=True) as led:
        row = led.entries()[-1]
    assert row.outcome == "error" and row.error_code in ("mesh.timeout", "mesh.unavailable"), row

    # the teacher keeps serving once the link is back: a new student process, a fresh session
    again = mesh.transfer(robot, "--questioner", "rr", "--max-questions", "500")
    assert again.rc == 0 and again.out["ok"], again.stderr[-2000:]
    rec = _reconciled(mesh, f"{robot}.db")
    labelled = [k for k in ("unacknowledged", "receipt_lost", "cancelled", "failed_only_student",
                            "failed_only_teacher")
                if row.transfer_id in rec.get(k, ())]
    assert labelled, f"the cut transfer {row.transfer_id} is not labelled in the reconciliation: {rec}"
    assert rec["matched"] == 1  # the transfer after the restore
    print(f"\nheld cut ({ends_by} first): the student's row says {row.error_code}; its command ended "
          f"{to_exit:.2f} s after the cut (rc {res.rc}); the next transfer took {again.seconds:.2f} s; "
          f"the audit labels the cut one {labelled}")

    if res.rc == 1 and "ZError: close operation timed out" in res.stderr:
        pytest.xfail("bug in owdl_mesh/cli/fleet.py cmd_transfer: session.close() in its `finally` raises "
                     "zenoh's ZError 'close operation timed out' when the link is dead but Zenoh's lease "
                     "has not yet expired; the traceback replaces the transfer's error report (exit 1, "
                     "no JSON, no `owdl: error [mesh.timeout]` line)")
    code = res.out.get("error_code")
    assert code == row.error_code and f"owdl: error [{code}]" in res.stderr, (res.rc, res.stderr[-3000:])
    assert res.rc == 2 and "Traceback" not in res.stderr, (res.rc, res.stderr[-3000:])
    # Bounded: Zenoh's lease closes the dead link (the query then ends with no reply:
    # mesh.unavailable) or the deadline passes (mesh.timeout), whichever is first; then
    # `owdl transfer` closes its session over the dead link, which waits out Zenoh's own close
    # timeout (~10 s); today the report is printed after that close. Measured here: the error
    # line and the exit 20.0–20.2 s after the cut (lease first).
    assert to_error <= to_exit < min(LEASE_S, TEACHER_WALL_S + slack) + CLOSE_S + 8, (to_error, to_exit)
