"""Contention: N students, one teacher — what the students' retries buy (issue 11).

One run, one table. The teacher is a real ``owdl peer teacher`` child process (its own
interpreter, a Zenoh peer listening on 127.0.0.1, multicast scouting off, the CLI's
defaults: two transfer workers, a fair queue of 16 with at most 4 per requester) serving a
small numpy prototype localizer. Each student is its own Zenoh session in *client* mode
connected to the teacher (clients route through the teacher and never mesh with each other,
so 32 students make 32 links rather than 32² gossip links) and lives in a thread of this
process. After every student has the teacher's card, a barrier lets them all go at once —
the thundering herd that a fleet waking up together makes — and each does its *stage*:
``M`` transfers in a row (``rr`` by default), each with the same budget, written to the
student's own SQLite ledger, failures included (one row per attempt). A failed transfer
is counted and the student goes on to the next; its stage is complete when all ``M``
succeeded.

The same run is made twice in one invocation, each against a fresh teacher: with the
default :class:`~owdl_mesh.service.client.RetryPolicy` (ours) and with ``NO_RETRY`` (the
reference). Rows: transfers requested / completed, every refused or failed attempt by code
(as the student ledgers record them), retries used (``attempts − 1`` summed),
per-student completed transfers min / max, Jain's fairness index over those counts
(``(Σx)² / (n·Σx²)``: 1 when all equal, 1/n when one student got everything), the spread
of per-student finish times, wall time, completed transfers per minute, and how many
students completed their stage. Then each student's ledger is reconciled against the
teacher's (:func:`owdl_mesh.ledger.reconcile`, both ids given).

Why threads: a student's side of a transfer is one Zenoh get, decoding a reply of
``T·|classes|`` samples and one SQLite append; the questioner runs on the teacher. The
header prints this process's CPU seconds against the wall time so a reader can see the GIL
was not the bottleneck (well under one core means the students were waiting on the
teacher, not on each other).

Why the sandbox by default: it is what ``owdl peer teacher`` runs without
``--unsandboxed``, and its per-transfer cost (a locked-down child per transfer, two kept
warm by ``--sandbox-pool 2``; ≈ 0.1 s on a 2-core box) is what sets how long the queue
stays full. ``--unsandboxed`` runs questioners in the teacher's process (≈ 10 ms a
transfer): the same queue, drained ten times faster.

``--seconds S`` makes it steady load instead (issue 19): every student transfers again and
again for S seconds, against a teacher with its waiting line (``--transfer-line 256``, the
default: a student refused for want of room holds a place and is served in its turn) and
one without (``--transfer-line 0``: whoever asks when room frees up gets it), both under
the default retry policy. Rows: completed transfers, per student min / max and Jain's
index, every transfer's wall time (retries included: what a student waits for one
transfer) median and max, each student's longest transfer (median over students, the
worst, and worst / median), the teacher's peak RSS.

Run: ``.venv/bin/python benchmarks/bench_contention.py [--students 32] [--transfers 3]
[--seconds 60] [--format json]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from owdl_mesh.ledger import Ledger, reconcile
from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher, open_session
from owdl_mesh.service.client import NO_RETRY, RetryPolicy
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner

FLEET = "bench"
TEACHER = "teacher"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def jain(xs: list[int]) -> float:
    """Jain's fairness index ``(Σx)² / (n·Σx²)`` (1.0 for all zeros: nobody was favoured)."""
    sq = sum(x * x for x in xs)
    return 1.0 if sq == 0 else sum(xs) ** 2 / (len(xs) * sq)


@dataclass
class Run:
    """What one contention run measured."""

    policy: str
    students: int
    requested: int
    completed: int = 0
    attempts: int = 0
    retries: int = 0
    codes: Counter = field(default_factory=Counter)
    final_codes: Counter = field(default_factory=Counter)
    per_student: list[int] = field(default_factory=list)
    finish_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    stage_complete: int = 0
    first_refused: list[bool] = field(default_factory=list)
    reconciled: int = 0
    reconcile_notes: list[str] = field(default_factory=list)
    teacher_rows: int = 0
    cpu_s: float = 0.0
    teacher_rss_mb: float = 0.0
    #: each student's transfers' wall times (retries included), seconds
    waits: list[list[float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        spread = max(self.finish_s) - min(self.finish_s) if self.finish_s else 0.0
        return {"policy": self.policy, "students": self.students,
                "transfers_requested": self.requested, "transfers_completed": self.completed,
                "attempts": self.attempts, "retries": self.retries,
                "refusals_by_code": dict(self.codes),
                "failed_transfers_by_code": dict(self.final_codes),
                "per_student_min": min(self.per_student), "per_student_max": max(self.per_student),
                "per_student": self.per_student, "jain": jain(self.per_student),
                "finish_first_s": min(self.finish_s), "finish_last_s": max(self.finish_s),
                "finish_spread_s": spread, "wall_s": self.wall_s,
                "transfers_per_min": self.completed / self.wall_s * 60 if self.wall_s else 0.0,
                "stage_complete": self.stage_complete,
                "all_complete": self.stage_complete == self.students,
                "first_admitted": self.first_refused.count(False),
                "first_admitted_complete": sum(c == self.requested // self.students
                                               for c, f in zip(self.per_student, self.first_refused)
                                               if not f),
                "first_refused": self.first_refused.count(True),
                "first_refused_complete": sum(c == self.requested // self.students
                                              for c, f in zip(self.per_student, self.first_refused)
                                              if f),
                "reconciled": self.reconciled, "reconcile_notes": self.reconcile_notes,
                "teacher_rows": self.teacher_rows, "bench_cpu_s": self.cpu_s,
                "teacher_peak_rss_mb": self.teacher_rss_mb, **self._waits()}

    def _waits(self) -> dict[str, float]:
        """Per transfer and per student (its longest transfer), median and worst."""
        every = sorted(w for ws in self.waits for w in ws)
        longest = sorted(max(ws) for ws in self.waits if ws)
        if not every:
            return {}
        med = statistics.median(longest)
        return {"wait_median_s": statistics.median(every), "wait_max_s": every[-1],
                "student_longest_median_s": med, "student_longest_max_s": longest[-1],
                "worst_over_median": longest[-1] / med if med else 0.0}


def _start_teacher(tmp: Path, a: argparse.Namespace,
                   line: int = 256) -> tuple[subprocess.Popen, int, dict]:
    port = _port()
    cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "teacher", "--robot", TEACHER,
           "--fleet", FLEET, "--model", a.model, "--ledger", str(tmp / "teacher.db"),
           "--max-questions", str(a.questions), "--max-per-class", str(a.per_class),
           "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--format", "json"]
    cmd += ["--unsandboxed"] if a.unsandboxed else ["--sandbox-pool", str(a.sandbox_pool)]
    cmd += ["--transfer-workers", str(a.transfer_workers), "--transfer-line", str(line)]
    teacher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    line = teacher.stdout.readline()
    if not line:
        teacher.wait(timeout=30)
        raise RuntimeError(f"the teacher exited ({teacher.returncode}) before it was ready: {cmd}")
    return teacher, port, json.loads(line)


def _peak_rss_mb(pid: int) -> float:
    """The process's peak resident set (VmHWM), MB; 0 where /proc does not say."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _stop_teacher(teacher: subprocess.Popen) -> None:
    teacher.terminate()
    try:
        teacher.wait(timeout=30)
    except subprocess.TimeoutExpired:
        teacher.kill()
        teacher.wait(timeout=30)
    teacher.stdout.close()


def contention(a: argparse.Namespace, policy_name: str, retry: RetryPolicy,
               line: int = 256) -> tuple[Run, dict]:
    """One run against a fresh teacher (``--transfer-line line``): every student does its
    stage under ``retry`` — ``a.transfers`` transfers, or with ``a.seconds`` as many as it
    can until that many seconds have passed (steady load)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-contention-{policy_name}-"))
    program = load_questioner(a.questioner)
    n_classes = len(a.model.rsplit(":", 1)[1].split(","))
    budget = Budget(max_questions=a.questions, max_per_class=a.per_class,
                    max_total=a.per_class * n_classes, kind="probs")
    run = Run(policy=policy_name, students=a.students, requested=a.students * a.transfers)
    teacher, port, ready = _start_teacher(tmp, a, line)
    sessions: list[Any] = []
    ledgers: list[Ledger] = []
    results: list[list[Any]] = [[] for _ in range(a.students)]
    finish = [0.0] * a.students
    waits: list[list[float]] = [[] for _ in range(a.students)]
    try:
        opts = ZenohOptions.loopback(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
        links = []
        for i in range(a.students):
            s = open_session(opts)
            sessions.append(s)
            if i == 0:
                with Discovery(s, FLEET) as d:  # readiness by liveliness, never sleep
                    d.wait_for([TEACHER], timeout=30)
            ledger = Ledger(tmp / f"student-{i}.db")
            ledgers.append(ledger)
            link = ZenohTeacher(s, FLEET, TEACHER, requester=f"student-{i}", ledger=ledger,
                                retry=retry)
            link.card()  # card requests are answered at once, never queued
            links.append(link)
        start = threading.Barrier(a.students + 1)
        t0 = 0.0

        def student(i: int) -> None:
            start.wait()
            j = 0
            while (time.perf_counter() - t0 < a.seconds) if a.seconds else j < a.transfers:
                t = time.perf_counter()
                results[i].append(links[i].transfer(program, budget, seed=1000 * i + j))
                waits[i].append(time.perf_counter() - t)
                j += 1
            finish[i] = time.perf_counter() - t0

        threads = [threading.Thread(target=student, args=(i,), name=f"student-{i}")
                   for i in range(a.students)]
        for t in threads:
            t.start()
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        start.wait()
        for t in threads:
            t.join()
        run.wall_s = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        run.cpu_s = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
        run.teacher_rss_mb = _peak_rss_mb(teacher.pid)
    finally:
        for s in sessions:
            s.close()
        _stop_teacher(teacher)
        for ledger in ledgers:
            ledger.close()

    run.finish_s = finish
    run.waits = waits
    if a.seconds:
        run.requested = sum(len(w) for w in waits)
    for rs in results:
        ok = sum(r.ok for r in rs)
        run.per_student.append(ok)
        run.completed += ok
        run.stage_complete += ok == a.transfers
        for r in rs:
            run.retries += (r.attempts or 1) - 1
            if not r.ok:
                run.final_codes[r.error_code] += 1
    teacher_ledger = Ledger(tmp / "teacher.db", readonly=True)
    try:
        run.teacher_rows = len(teacher_ledger.states("teacher"))  # transfers, not rows
        for i in range(a.students):
            student_ledger = Ledger(tmp / f"student-{i}.db", readonly=True)
            try:
                rows = student_ledger.entries()
                run.first_refused.append(bool(rows) and not rows[0].delivered)
                run.attempts += len(rows)
                run.codes.update(e.error_code for e in rows if not e.delivered)
                rec = reconcile(teacher_ledger, student_ledger, teacher_id=TEACHER,
                                student_id=f"student-{i}")
            finally:
                student_ledger.close()
            if rec.ok:
                run.reconciled += 1
            else:
                run.reconcile_notes.append(
                    f"student-{i}: {len(rec.only_teacher)} only on the teacher, "
                    f"{len(rec.only_student)} only on the student, {len(rec.mismatches)} mismatched")
    finally:
        teacher_ledger.close()
    return run, ready


def _table(ours: dict, ref: dict) -> list[tuple[str, str, Any, Any, str]]:
    """(row, unit, ours, reference, note) rows."""
    codes = sorted(set(ours["refusals_by_code"]) | set(ref["refusals_by_code"]))
    rows: list[tuple[str, str, Any, Any, str]] = [
        ("students", "", ours["students"], ref["students"], ""),
        ("transfers requested", "", ours["transfers_requested"], ref["transfers_requested"], ""),
        ("transfers completed", "", ours["transfers_completed"], ref["transfers_completed"],
         "higher is better"),
        ("attempts (ledger rows)", "", ours["attempts"], ref["attempts"],
         "every attempt is a student row"),
    ]
    for c in codes:
        rows.append((f"  refused {c}", "attempts", ours["refusals_by_code"].get(c, 0),
                     ref["refusals_by_code"].get(c, 0), "in the student ledgers"))
    rows += [
        ("retries used", "", ours["retries"], ref["retries"], "Σ (attempts − 1)"),
        ("transfers failed", "", sum(ours["failed_transfers_by_code"].values()),
         sum(ref["failed_transfers_by_code"].values()),
         "; ".join(f"{side}: " + (", ".join(f"{k} {v}" for k, v in
                                            sorted(d["failed_transfers_by_code"].items())) or "none")
                   for side, d in (("retry", ours), ("no retry", ref)))),
        ("per-student min", "transfers", ours["per_student_min"], ref["per_student_min"], ""),
        ("per-student max", "transfers", ours["per_student_max"], ref["per_student_max"], ""),
        ("fairness (Jain)", "", ours["jain"], ref["jain"], "1 = all equal"),
        ("finish spread", "s", ours["finish_spread_s"], ref["finish_spread_s"],
         f"first {ours['finish_first_s']:.2f} s, last {ours['finish_last_s']:.2f} s (ours)"),
        ("wall", "s", ours["wall_s"], ref["wall_s"], "lower is better"),
        ("completed per minute", "transfers", ours["transfers_per_min"], ref["transfers_per_min"],
         "higher is better"),
        ("stage complete", "students", ours["stage_complete"], ref["stage_complete"],
         ("all" if ours["all_complete"] else "NOT all") + " (retry)"),
        ("  first try admitted", "students", ours["first_admitted"], ref["first_admitted"],
         f"of whom complete: {ours['first_admitted_complete']} / {ref['first_admitted_complete']}"),
        ("  first try refused", "students", ours["first_refused"], ref["first_refused"],
         f"of whom complete: {ours['first_refused_complete']} / {ref['first_refused_complete']}"),
        ("ledgers reconciled", "students", ours["reconciled"], ref["reconciled"],
         f"teacher rows {ours['teacher_rows']} / {ref['teacher_rows']}"),
    ]
    return rows


def _steady_table(ours: dict, ref: dict) -> list[tuple[str, str, Any, Any, str]]:
    """(row, unit, ours, reference, note) rows of a ``--seconds`` run."""
    return [
        ("students", "", ours["students"], ref["students"], ""),
        ("transfers completed", "", ours["transfers_completed"], ref["transfers_completed"],
         "in the same seconds; higher is better"),
        ("per-student min", "transfers", ours["per_student_min"], ref["per_student_min"], ""),
        ("per-student max", "transfers", ours["per_student_max"], ref["per_student_max"], ""),
        ("fairness (Jain)", "", ours["jain"], ref["jain"], "1 = all equal; target >= 0.9"),
        ("transfer wall, median", "s", ours["wait_median_s"], ref["wait_median_s"],
         "retries included"),
        ("transfer wall, max", "s", ours["wait_max_s"], ref["wait_max_s"], ""),
        ("student's longest, median", "s", ours["student_longest_median_s"],
         ref["student_longest_median_s"], "each student's longest transfer"),
        ("student's longest, worst", "s", ours["student_longest_max_s"],
         ref["student_longest_max_s"], ""),
        ("worst / median", "", ours["worst_over_median"], ref["worst_over_median"],
         "target <= 2"),
        ("refused mesh.busy", "attempts", ours["refusals_by_code"].get("mesh.busy", 0),
         ref["refusals_by_code"].get("mesh.busy", 0), "in the student ledgers"),
        ("transfers failed", "", sum(ours["failed_transfers_by_code"].values()),
         sum(ref["failed_transfers_by_code"].values()), ""),
        ("teacher peak RSS", "MB", ours["teacher_peak_rss_mb"], ref["teacher_peak_rss_mb"],
         "VmHWM"),
        ("ledgers reconciled", "students", ours["reconciled"], ref["reconciled"],
         f"teacher rows {ours['teacher_rows']} / {ref['teacher_rows']}"),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--students", type=int, default=32)
    ap.add_argument("--transfers", type=int, default=3, help="transfers per student (its stage)")
    ap.add_argument("--questioner", default="rr")
    ap.add_argument("--questions", type=int, default=500, help="T′ of each transfer")
    ap.add_argument("--per-class", type=int, default=5, help="T of each transfer")
    ap.add_argument("--model", default="prototype:0:3,7,11,19",
                    help="the teacher's --model (prototype:SEED:C1,C2,… or an MLP file)")
    ap.add_argument("--sandbox-pool", type=int, default=2, metavar="N",
                    help="sandbox children the teacher keeps warm (default 2)")
    ap.add_argument("--unsandboxed", action="store_true",
                    help="the teacher runs questioners in its own process")
    ap.add_argument("--transfer-workers", type=int, default=2,
                    help="the teacher's transfer workers (owdl peer teacher's default: 2)")
    ap.add_argument("--seconds", type=float, default=0.0, metavar="S",
                    help="steady load instead of a stage: every student transfers again and "
                    "again for S seconds; compares the teacher's waiting line (ours) with "
                    "--transfer-line 0 (the reference), both under the default retry policy")
    ap.add_argument("--format", choices=("text", "json"), default="text")
    a = ap.parse_args()
    if a.students < 1 or a.transfers < 1:
        ap.error("--students and --transfers must be >= 1")
    load0 = os.getloadavg()
    retry = RetryPolicy()
    if a.seconds:
        ours, ready = contention(a, "line", retry)
        ref, _ = contention(a, "no-line", retry, line=0)
    else:
        ours, ready = contention(a, "retry", retry)
        ref, _ = contention(a, "no-retry", NO_RETRY)
    load1 = os.getloadavg()
    o, r = ours.to_dict(), ref.to_dict()
    runner = "+".join(ready.get("layers", [])) or "in-process"
    meta = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
            "python": platform.python_version(), "load_before": load0, "load_after": load1,
            "runner": runner, "questioner": a.questioner, "questions": a.questions,
            "per_class": a.per_class, "model": a.model,
            "retry_policy": {"attempts": retry.attempts, "base_s": retry.base_s,
                             "max_s": retry.max_s, "jitter": retry.jitter,
                             "retry_on": list(retry.retry_on)}}
    if a.format == "json":
        print(json.dumps({"meta": meta, ours.policy: o, ref.policy: r}, indent=2))
        return
    if a.seconds:
        print(f"bench_contention --seconds {a.seconds:g}: {a.students} students (Zenoh client "
              f"sessions, threads of this process) transfer again and again ({a.questioner}, "
              f"T′={a.questions}, T={a.per_class}) on one teacher process ({a.model}, runner: "
              f"{runner}; {a.transfer_workers} transfer worker(s), queue 16, 4 per requester); "
              f"ours: its waiting line (--transfer-line 256), reference: none (--transfer-line "
              f"0), both with the default retry policy; {meta['cpus']} CPUs, load average "
              f"{load0[0]:.1f} → {load1[0]:.1f}; students' CPU {o['bench_cpu_s']:.1f} s "
              f"(line), {r['bench_cpu_s']:.1f} s (no line)")
        print(f"{'row':<26} {'unit':<10} {'line':>9} {'no line':>9} {'ratio':>7}  note")
        for name, unit, x, y, note in _steady_table(o, r):
            fmt = (lambda v: f"{v:9.2f}") if isinstance(x, float) or isinstance(y, float) \
                else (lambda v: f"{v:9d}")
            ratio = f"{x / y:7.2f}" if y else "      —"
            print(f"{name:<26} {unit:<10} {fmt(x)} {fmt(y)} {ratio}  {note}")
        for run in (ours, ref):
            for note in run.reconcile_notes:
                print(f"not reconciled ({run.policy}): {note}")
        return
    print(f"bench_contention: {a.students} students (Zenoh client sessions, threads of this "
          f"process) × {a.transfers} transfers ({a.questioner}, T′={a.questions}, T={a.per_class}) "
          f"on one teacher process ({a.model}, runner: {runner}; {a.transfer_workers} transfer worker(s), queue 16, "
          f"4 per requester); {meta['cpus']} CPUs, load average {load0[0]:.1f} → {load1[0]:.1f}; "
          f"students' CPU {o['bench_cpu_s']:.1f} s in {o['wall_s']:.1f} s (retry), "
          f"{r['bench_cpu_s']:.1f} s in {r['wall_s']:.1f} s (no retry)")
    print(f"retry policy: {retry.attempts} attempts, {retry.base_s:g} s doubling to {retry.max_s:g} s, "
          f"jitter ±{retry.jitter:.0%}, on {', '.join(retry.retry_on)}; mesh.busy retried as the "
          f"teacher's hint says until {retry.max_busy_wait_s:g} s waited in all")
    print(f"{'row':<24} {'unit':<10} {'retry':>9} {'no retry':>9} {'ratio':>7}  note")
    for name, unit, x, y, note in _table(o, r):
        fmt = (lambda v: f"{v:9.2f}") if isinstance(x, float) or isinstance(y, float) else \
            (lambda v: f"{v:9d}")
        ratio = f"{x / y:7.2f}" if y else "      —"
        print(f"{name:<24} {unit:<10} {fmt(x)} {fmt(y)} {ratio}  {note}")
    for run in (ours, ref):
        for note in run.reconcile_notes:
            print(f"not reconciled ({run.policy}): {note}")


if __name__ == "__main__":
    main()
