"""Fleet: N robots as separate processes on one box, in three topologies (issue 13.6).

Every robot is a real ``owdl`` child process (its own interpreter, ``tcp/127.0.0.1``,
multicast scouting off, explicit endpoints). Half of them (``--teacher-share``) are
``owdl peer teacher --model prototype:SEED:C1,C2,C3`` (light numpy models, three classes
each, every teacher's classes new to the students); the rest are ``owdl peer student`` with
a tiny MLP (``MLPLocalizer(100, 100, 32)`` trained on a few ``random_rr`` views of classes
0–9), ``--discover`` = every teacher, ``--max-teachers`` of them chosen by their cards,
``--epochs 1``, a small T′. Topologies:

* ``p2p`` — peers, no router: every robot listens on its own port; each student and the
  benchmark's probe connect to *every* teacher's endpoint (teachers connect to nobody;
  Zenoh's gossip may add student–student links on its own).
* ``router`` — every robot a client of one ``owdl router``.
* ``2routers`` — two routers connected to each other; teachers are clients of the first,
  students and the probe of the second, so every transfer crosses the router link.

Per N × topology: discovery time (from the first robot's start until the probe's
:class:`~owdl_mesh.mesh.Discovery` sees every teacher; and until the slowest student logs
its choice of teachers, read from its stderr), transfers completed per minute (students'
ledgers, over the time from the first student's start to the last student's exit), teacher
CPU per transfer (Σ utime + stime from ``/proc/<pid>/stat`` of the teacher processes
between their ready lines and the last student's exit, so start-up is not counted; start-up
CPU is its own column), peak RSS (``VmHWM``) of a teacher and
a student, bytes (``bytes`` of the students' ok ledger rows), busy refusals (student ledger
rows with code ``mesh.busy``). Students are not evaluated (no test set: a random-view student's
accuracy says nothing, and it would cost the time budget).

Readiness is by the teachers' and routers' ``ready`` line and by liveliness, never sleep.
Before each N the box's memory is checked against the RSS measured at the previous N; an N
that would not fit, or would blow ``--budget-s``, is printed as a skipped row with the
reason, never estimated into a number.

Run: ``.venv/bin/python benchmarks/bench_fleet.py [--robots 10,25,50]
[--topologies p2p,router,2routers] [--format json]``
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from owdl_mesh.ledger import Ledger
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.mesh import Discovery, ZenohOptions, open_session
from owdl_mesh.perception.rrf import random_rr

FLEET = "fleet"
OWDL = [sys.executable, "-m", "owdl_mesh.cli.main"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
TICK = os.sysconf("SC_CLK_TCK")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    """User plus system CPU time (utime + stime) of a live process, seconds (fields 14, 15 of /proc/<pid>/stat)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def _hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _mem_available_mb() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024
    return 0.0


@dataclass
class Row:
    """What one N × topology run measured."""

    robots: int
    topology: str
    teachers: int
    students: int
    skipped: str | None = None
    probe_discovery_s: float | None = None
    student_choice_max_s: float | None = None
    wall_s: float = 0.0
    transfers_ok: int = 0
    busy_refusals: int = 0
    refusals: dict[str, int] = field(default_factory=dict)
    transfers_per_min: float = 0.0
    teacher_cpu_s: float = 0.0
    teacher_startup_cpu_s: float = 0.0
    teacher_cpu_per_transfer_s: float | None = None
    bytes: int = 0
    teachers_used: int = 0
    teacher_rss_mb: float = 0.0
    student_rss_mb: float = 0.0
    student_exit_codes: dict[str, int] = field(default_factory=dict)
    student_errors: list[str] = field(default_factory=list)
    peak_load: float = 0.0


class _Proc:
    """A child process whose stderr is drained by a thread (timestamped), so it never blocks."""

    def __init__(self, name: str, cmd: list[str]) -> None:
        self.name = name
        self.t0 = time.perf_counter()
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=ENV)
        self.err: list[tuple[float, str]] = []
        self.hwm = 0.0
        self._drain = threading.Thread(target=self._read_err, daemon=True)
        self._drain.start()

    def _read_err(self) -> None:
        for line in self.p.stderr:
            self.err.append((time.perf_counter(), line.rstrip()))

    def ready(self, timeout: float = 120) -> dict:
        line = self.p.stdout.readline()  # the ready line; blocks until the child is up
        if not line:
            self.p.wait(timeout=timeout)
            tail = "; ".join(m for _, m in self.err[-3:])
            raise RuntimeError(f"{self.name} exited ({self.p.returncode}) before ready: {tail}")
        return json.loads(line)

    def sample_hwm(self) -> None:
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):  # it has exited
            self.hwm = max(self.hwm, _hwm_mb(self.p.pid))

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=20)
        for f in (self.p.stdout, self.p.stderr):
            if f is not None:
                f.close()


def _student_model(path: Path) -> None:
    model = MLPLocalizer(100, 100, 32, seed=0)
    rng = np.random.default_rng(0)
    model.train_supervised(random_rr(rng, 300, 100, 10), rng.integers(0, 10, 300), seed=0)
    model.save(path)


def _classes(i: int) -> str:
    return ",".join(str(10 + (3 * i + k) % 90) for k in range(3))


def fleet(n: int, topology: str, a: argparse.Namespace, tmp: Path) -> Row:
    n_t = max(1, round(n * a.teacher_share))
    n_s = max(1, n - n_t)
    row = Row(robots=n, topology=topology, teachers=n_t, students=n_s)
    d = tmp / f"{topology}-{n}"
    d.mkdir()
    procs: list[_Proc] = []
    teachers: list[_Proc] = []
    students: list[_Proc] = []
    probe = None
    z = ["--no-multicast-scouting"]
    try:
        t_start = time.perf_counter()
        routers: list[str] = []
        for r in range({"p2p": 0, "router": 1, "2routers": 2}[topology]):
            ep = f"tcp/127.0.0.1:{_port()}"
            cmd = OWDL + ["router", "-l", ep] + z + [x for e in routers for x in ("-e", e)]
            procs.append(_Proc(f"router-{r}", cmd))
            procs[-1].ready()
            routers.append(ep)
        t_eps = [f"tcp/127.0.0.1:{_port()}" for _ in range(n_t)]
        for i in range(n_t):
            cmd = OWDL + ["peer", "teacher", "--robot", f"t{i}", "--fleet", FLEET,
                          "--model", f"prototype:{i}:{_classes(i)}", "--ledger", str(d / f"t{i}.db"),
                          "--max-questions", str(a.questions), "--max-per-class", str(a.per_class),
                          "--format", "json", "--unsandboxed"] + z
            cmd += ["-l", t_eps[i]] if topology == "p2p" else ["-m", "client", "-e", routers[0]]
            teachers.append(_Proc(f"t{i}", cmd))
        procs += teachers
        student_side = (["-e", routers[-1]] if routers
                        else [x for e in t_eps for x in ("-e", e)])
        opts = (ZenohOptions.loopback(connect=[routers[-1]], mode="client") if routers
                else ZenohOptions.loopback(connect=t_eps))
        for t in teachers:
            t.ready()
        probe = open_session(opts)
        with Discovery(probe, FLEET) as disc:  # readiness by liveliness, never sleep
            disc.wait_for([f"t{i}" for i in range(n_t)], timeout=a.wait)
            row.probe_discovery_s = time.perf_counter() - t_start
        cpu_ready = sum(_cpu_s(t.p.pid) for t in teachers)  # start-up, not serving
        row.teacher_startup_cpu_s = cpu_ready / n_t
        s_start = time.perf_counter()
        for i in range(n_s):
            cmd = OWDL + ["peer", "student", "--robot", f"s{i}", "--fleet", FLEET,
                          "--model", str(tmp / "student.pt"), "--ledger", str(d / f"s{i}.db"),
                          "--discover", str(n_t), "--max-teachers", str(a.max_teachers),
                          "--max-questions", str(a.questions), "--max-per-class", str(a.per_class),
                          "--epochs", "1", "--no-save", "--format", "json",
                          "--wait", str(a.wait)] + z + student_side
            if topology == "p2p":
                cmd += ["-l", f"tcp/127.0.0.1:{_port()}"]
            else:
                cmd += ["-m", "client"]
            students.append(_Proc(f"s{i}", cmd))
        procs += students
        deadline = s_start + a.run_timeout
        while any(s.p.poll() is None for s in students):
            for p in procs:
                p.sample_hwm()
            row.peak_load = max(row.peak_load, os.getloadavg()[0])
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            for s in students:  # blocks on the processes themselves, not on a sleep
                try:
                    s.p.wait(timeout=min(1.0, left))
                except subprocess.TimeoutExpired:
                    break
        row.wall_s = time.perf_counter() - s_start
        for t in teachers:
            t.sample_hwm()
            row.teacher_cpu_s += _cpu_s(t.p.pid)
        row.teacher_cpu_s -= cpu_ready
    finally:
        if probe is not None:
            probe.close()
        for p in reversed(procs):
            p.stop()

    choice = []
    used: set[str] = set()
    for s in students:
        code = s.p.returncode
        row.student_exit_codes[str(code)] = row.student_exit_codes.get(str(code), 0) + 1
        if code != 0:
            row.student_errors.append(f"{s.name}: " + " | ".join(m for _, m in s.err[-2:]))
        met = [t for t, m in s.err if m.startswith("[stage")]
        if met:
            choice.append(met[0] - s_start)
        ledger = Ledger(d / f"{s.name}.db", readonly=True)
        try:
            for e in ledger.entries():  # the student's ledger: one row per attempt
                if e.delivered:
                    row.transfers_ok += 1
                    row.bytes += e.bytes
                    used.add(e.teacher_id)
                else:
                    row.refusals[e.error_code] = row.refusals.get(e.error_code, 0) + 1
        finally:
            ledger.close()
    row.teachers_used = len(used)
    row.busy_refusals = row.refusals.get("mesh.busy", 0)
    row.student_choice_max_s = max(choice) if len(choice) == n_s else None
    row.transfers_per_min = row.transfers_ok / row.wall_s * 60 if row.wall_s else 0.0
    row.teacher_cpu_per_transfer_s = (row.teacher_cpu_s / row.transfers_ok
                                      if row.transfers_ok else None)
    row.teacher_rss_mb = max((t.hwm for t in teachers), default=0.0)
    row.student_rss_mb = max((s.hwm for s in students), default=0.0)
    return row


def _fmt(v: Any, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="10,25,50", help="fleet sizes N (comma-separated)")
    ap.add_argument("--topologies", default="p2p,router,2routers")
    ap.add_argument("--teacher-share", type=float, default=0.5, help="share of N that teach")
    ap.add_argument("--max-teachers", type=int, default=2, help="teachers each student meets")
    ap.add_argument("--questions", type=int, default=100, help="T′ of each transfer")
    ap.add_argument("--per-class", type=int, default=5, help="T of each transfer")
    ap.add_argument("--wait", type=float, default=120, help="discovery timeout, s")
    ap.add_argument("--run-timeout", type=float, default=150, help="students' time limit, s")
    ap.add_argument("--budget-s", type=float, default=300,
                    help="skip an N whose projected runtime would end the benchmark past this")
    ap.add_argument("--format", choices=("text", "json"), default="text")
    a = ap.parse_args()
    sizes = [int(x) for x in a.robots.split(",") if x]
    topologies = [t for t in a.topologies.split(",") if t]
    if any(t not in ("p2p", "router", "2routers") for t in topologies) or not sizes:
        ap.error("--topologies takes p2p,router,2routers; --robots at least one N")
    load0 = os.getloadavg()
    t_bench = time.perf_counter()
    rows: list[Row] = []
    tmp = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    _student_model(tmp / "student.pt")
    per_robot_mb = 0.0
    per_robot_s = 0.0
    for n in sizes:
        need_mb = per_robot_mb * n
        avail = _mem_available_mb()
        spent = time.perf_counter() - t_bench
        projected = per_robot_s * n * len(topologies)
        reason = None
        if per_robot_mb and need_mb > 0.8 * avail:
            reason = (f"needs ≈ {need_mb:.0f} MB ({per_robot_mb:.0f} MB peak RSS a robot, "
                      f"measured) of {avail:.0f} MB available")
        elif per_robot_s and spent + projected > a.budget_s:
            reason = (f"projected {projected:.0f} s ({per_robot_s:.1f} s a robot per topology, "
                      f"measured, CPU-bound on {os.cpu_count()} cores) after {spent:.0f} s spent "
                      f"would pass the {a.budget_s:.0f} s budget; RAM would fit "
                      f"(≈ {need_mb:.0f} of {avail:.0f} MB)")
        for topo in topologies:
            if reason:
                rows.append(Row(robots=n, topology=topo, teachers=0, students=0, skipped=reason))
                continue
            t0 = time.perf_counter()
            row = fleet(n, topo, a, tmp)
            rows.append(row)
            per_robot_s = max(per_robot_s, (time.perf_counter() - t0) / n)
            mb = (row.teacher_rss_mb * row.teachers + row.student_rss_mb * row.students) / n
            per_robot_mb = max(per_robot_mb, mb)
    load1 = os.getloadavg()
    meta = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
            "python": platform.python_version(), "load_before": load0, "load_after": load1,
            "mem_available_mb": _mem_available_mb(), "bench_wall_s": time.perf_counter() - t_bench,
            "runner": "in-process (--unsandboxed)", "questions": a.questions,
            "per_class": a.per_class, "max_teachers": a.max_teachers, "epochs": 1}
    if a.format == "json":
        print(json.dumps({"meta": meta, "rows": [asdict(r) for r in rows]}, indent=2))
        return
    print(f"bench_fleet: N robots as processes ({a.teacher_share:.0%} `owdl peer teacher "
          f"--model prototype:…` with 3 classes each, UNSANDBOXED: questioners run in the teacher "
          f"process — N/2 teachers × a sandbox pool would not fit this box; the rest "
          f"`owdl peer student` with an MLP(100, 100, 32), --epochs 1, --max-teachers "
          f"{a.max_teachers}, T′={a.questions}, T={a.per_class}); {meta['cpus']} CPUs, load "
          f"average {load0[0]:.1f} → {load1[0]:.1f}, {meta['bench_wall_s']:.0f} s in all; "
          f"students not evaluated (no test set)")
    print("p2p: each student connects to every teacher's port; router: all clients of one "
          "router; 2routers: teachers on router 1, students on router 2. Ratio: transfers/min "
          "against p2p at the same N.")
    hdr = (f"{'N':>3} {'topology':<9} {'T/S':>6} {'disc s':>7} {'choice s':>8} {'ok':>4} "
           f"{'busy':>4} {'other ref':>9} {'/min':>6} {'ratio':>5} {'t-CPU/tr s':>10} {'t-boot s':>8} {'used':>4} "
           f"{'KB':>7} {'t RSS':>6} {'s RSS':>6} {'wall s':>6} {'load':>5}")
    print(hdr)
    ref: dict[int, float] = {r.robots: r.transfers_per_min for r in rows
                             if r.topology == "p2p" and not r.skipped}
    for r in rows:
        if r.skipped:
            print(f"{r.robots:>3} {r.topology:<9} skipped: {r.skipped}")
            continue
        other = sum(v for k, v in r.refusals.items() if k != "mesh.busy")
        base = ref.get(r.robots)
        ratio = f"{r.transfers_per_min / base:5.2f}" if base else "    —"
        print(f"{r.robots:>3} {r.topology:<9} {r.teachers:>2}/{r.students:<3} "
              f"{_fmt(r.probe_discovery_s, '7.2f')} {_fmt(r.student_choice_max_s, '8.2f')} "
              f"{r.transfers_ok:>4} {r.busy_refusals:>4} {other:>9} {r.transfers_per_min:6.1f} "
              f"{ratio} {_fmt(r.teacher_cpu_per_transfer_s, '10.3f')} "
              f"{r.teacher_startup_cpu_s:8.2f} {r.teachers_used:>4} {r.bytes / 1024:7.0f} "
              f"{r.teacher_rss_mb:6.0f} {r.student_rss_mb:6.0f} {r.wall_s:6.1f} "
              f"{r.peak_load:5.1f}")
        bad = {k: v for k, v in r.student_exit_codes.items() if k != "0"}
        if bad or r.refusals:
            print(f"    students' exit codes {r.student_exit_codes}; refusals {r.refusals}")
        for e in r.student_errors:
            print(f"    {e}"[:300])
    print("disc s: first robot started → the probe sees every teacher; choice s: first student "
          "started → the slowest student logs its first stage (discovery + cards + choice); "
          "t-CPU/tr: Σ teacher utime+stime while students ran (idle included, start-up not) / "
          "transfers ok; t-boot: a teacher's CPU from exec to ready; used: distinct teachers "
          "that served an ok transfer; RSS: peak MB "
          "of the largest teacher / student")


if __name__ == "__main__":
    main()
