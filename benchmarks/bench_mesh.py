"""The mesh against in-process: localize throughput, a whole transfer, concurrent students.

One run, one table. The teacher is a real ``owdl peer teacher`` child process (its own
interpreter, a Zenoh peer listening on 127.0.0.1, multicast scouting off) serving an MLP
localizer (N=100 → hidden → C=100; the paper's hidden width 4096 by default); students are
Zenoh sessions in this process connected to it. The in-process reference calls the same
model (and, for transfers, the same runner kind) directly in this process.

Rows:

* ``localize bN`` — vectors answered per second (``probs``), batches of N rows, one student;
  reference: ``model.answer(x, "probs")`` in-process.
* ``transfer`` — one whole transfer (entropy questioner, T′ questions, T per class) in
  seconds; reference: :class:`~owdl_mesh.transfer.link.LocalTeacher` with the same runner
  (the sandbox by default, ``--unsandboxed`` for in-process runners on both sides).
* ``students xK`` — aggregate localize throughput (batch 1024) of K students querying at
  once, each from its own Zenoh session; reference: one in-process caller.

Run: ``.venv/bin/python benchmarks/bench_mesh.py [--hidden 4096] [--seconds 3]``
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher, open_session
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import LocalTeacher
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import TeacherModel


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rate(fn, rows: int, seconds: float) -> float:
    """Rows per second of ``fn`` over at least ``seconds`` (after one warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n * rows / dt


def _pair_rates(ours, ref, rows: int, seconds: float, rounds: int = 3) -> tuple[float, float]:
    """Best-of-``rounds`` rates of ``ours`` and ``ref``, measured alternately so that load
    from other processes on a shared machine hits both sides alike."""
    best_o = best_r = 0.0
    for _ in range(rounds):
        best_o = max(best_o, _rate(ours, rows, seconds / rounds))
        best_r = max(best_r, _rate(ref, rows, seconds / rounds))
    return best_o, best_r


def _best_time(fn, repeat: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=4096)
    ap.add_argument("--seconds", type=float, default=3.0, help="per throughput row")
    ap.add_argument("--questions", type=int, default=10_000, help="T′ of the transfer")
    ap.add_argument("--per-class", type=int, default=10, help="T of the transfer")
    ap.add_argument("--repeat", type=int, default=3, help="transfers per side (best of)")
    ap.add_argument("--unsandboxed", action="store_true")
    a = ap.parse_args()

    # One compute thread per side: the teacher process and this one then each own a core of
    # a 2-core box instead of both spinning OpenMP pools over the same two cores.
    import torch

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench-mesh-"))
    model = MLPLocalizer(100, 100, a.hidden, seed=0)
    rng = np.random.default_rng(0)
    model.train_supervised(random_rr(rng, 1000, 100, 10), rng.integers(0, 10, 1000) * 7,
                           seed=0)
    model.save(tmp / "teacher.pt")
    port = _port()
    cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "teacher", "--robot", "bench",
           "--fleet", "bench", "--model", str(tmp / "teacher.pt"), "--ledger", str(tmp / "t.db"),
           "--max-questions", str(a.questions), "--max-per-class", str(a.per_class),
           "--max-total", str(a.per_class * 100), "-l", f"tcp/127.0.0.1:{port}",
           "--no-multicast-scouting", "--localize-workers", "2"] + (["--unsandboxed"] if a.unsandboxed else [])
    teacher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    sessions = []
    rows: list[tuple[str, str, float, float, str]] = []
    try:
        ready = json.loads(teacher.stdout.readline())
        opts = ZenohOptions.loopback(connect=[f"tcp/127.0.0.1:{port}"])
        s0 = open_session(opts)
        sessions.append(s0)
        with Discovery(s0, "bench") as d:
            d.wait_for(["bench"], timeout=30)
        link = ZenohTeacher(s0, "bench", "bench", requester="student-0", timeout=60)
        link.card()
        for n in (1, 1024):
            x = random_rr(rng, n, 100, 10)
            ours, ref = _pair_rates(lambda: link.localize(x, "probs"),
                                    lambda: model.answer(x, "probs"), n, a.seconds)
            rows.append((f"localize b{n}", "vectors/s", ours, ref, "higher is better"))

        prog = load_questioner("entropy")
        budget = Budget(max_questions=a.questions, max_per_class=a.per_class,
                        max_total=a.per_class * 100, kind="probs", wall_time_s=300, think_time_s=300)
        if a.unsandboxed:
            from owdl_mesh.transfer.runner import InProcessRunner
            runner = InProcessRunner()
        else:
            from owdl_mesh.sandbox import SandboxRunner
            runner = SandboxRunner(pool_size=1)
        local = LocalTeacher("bench", TeacherModel(model), budget, runner=runner)

        def over_mesh():
            r = link.transfer(prog, budget, seed=1)
            assert r.ok, r.error_message

        def in_process():
            r = local.transfer(prog, budget, seed=1)
            assert r.ok, r.error_message

        t_mesh = t_local = float("inf")
        for _ in range(a.repeat):  # alternate, best of each
            t_mesh = min(t_mesh, _best_time(over_mesh, 1))
            t_local = min(t_local, _best_time(in_process, 1))
        getattr(runner, "close", lambda: None)()
        rows.append((f"transfer T'={a.questions}", "s", t_mesh, t_local, "lower is better"))

        xb = random_rr(rng, 1024, 100, 10)
        for k in (1, 4, 16):
            while len(sessions) < k:
                sessions.append(open_session(opts))
            links = [ZenohTeacher(s, "bench", "bench", requester=f"student-{i}", timeout=60)
                     for i, s in enumerate(sessions[:k])]
            for ln in links:
                ln.card()
            counts = [0] * k
            busy = [0] * k
            stop = threading.Event()
            start = threading.Barrier(k + 1)

            def student(i: int) -> None:
                start.wait()
                from owdl_mesh.errors import Busy

                while not stop.is_set():
                    try:
                        links[i].localize(xb, "probs")
                    except Busy:  # refused at the door: counted, and the student retries
                        busy[i] += 1
                        continue
                    counts[i] += 1

            ts = [threading.Thread(target=student, args=(i,)) for i in range(k)]
            for t in ts:
                t.start()
            start.wait()
            t0 = time.perf_counter()
            time.sleep(a.seconds)  # the measurement window itself, not a readiness wait
            stop.set()
            for t in ts:
                t.join()
            dt = time.perf_counter() - t0
            total = sum(counts) * 1024 / dt
            fair = min(counts) / max(max(counts), 1)
            # the reference right after, so both see the same background load
            ref1 = _rate(lambda: model.answer(xb, "probs"), 1024, a.seconds)
            rows.append((f"students x{k}", "vectors/s", total, ref1,
                         f"min/max per student {fair:.2f}, busy {sum(busy)}"))
    finally:
        for s in sessions:
            s.close()
        teacher.terminate()
        teacher.wait(timeout=30)
        teacher.stdout.close()

    cpu = os.cpu_count()
    load = os.getloadavg()[0]
    print(f"bench_mesh: MLP 100→{a.hidden}→100 teacher in its own process "
          f"(runner: {'+'.join(ready.get('layers', [])) or '?'}); students over Zenoh tcp/127.0.0.1; "
          f"{cpu} CPUs, load average {load:.1f}; 1 torch thread per side")
    print(f"{'row':<20} {'unit':<10} {'mesh':>12} {'in-process':>12} {'ratio':>7}  note")
    for name, unit, ours, ref, note in rows:
        ratio = ours / ref
        fmt = (lambda v: f"{v:12.4f}") if unit == "s" else (lambda v: f"{v:12.0f}")
        print(f"{name:<20} {unit:<10} {fmt(ours)} {fmt(ref)} {ratio:7.2f}  {note}")


if __name__ == "__main__":
    main()
