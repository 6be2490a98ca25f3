"""What the questioner sandbox costs, against the in-process runner in the same run.

Rows (medians over ``--repeat`` runs):

- cold start: a fresh child from ``Popen`` to locked down and ready (imports numpy, installs
  rlimits, namespaces, uid, seccomp). Reference: a bare ``python -I -S -B -c "import numpy"``.
- warm start: taking a ready child from a full :class:`SandboxPool` and handing it the
  program — a whole transfer that asks nothing. Reference: the same transfer in-process.
- ask round trip, 1 and 1024 vectors, of a questioner that asks ``--asks`` times in a
  loop, against a table-lookup model that costs ≈ nothing, so the row is the sandbox's own
  cost (framing, pipes, validation both ways, the host's record). *median*: the runner's
  ``ask_cycle_s`` (answer written → next answer written); *mean*: the runner's
  ``serve_s`` minus an empty questioner's, over the asks — on a shared box the mean carries
  the scheduling stalls of other processes. Reference: each ``ask`` through the
  in-process ``TeacherHandle``, timed one by one.
- pipe floor: the same bytes bounced off a bare Python echo process over a pipe — what
  the operating system alone costs on this machine (scheduling two processes per trip).
- entropy transfer: ``protocols/entropy.py`` with T′ = 10,000 questions, T = 10, against a
  10-class teacher (probs), warm pool. Reference: the same in-process.

Teacher (start and entropy rows): a
:class:`~owdl_mesh.localizers.prototype.PrototypeLocalizer` over 10 of 100 classes (N = 100).
Pool refills happen between timed runs, never inside one.
Run: ``.venv/bin/python benchmarks/bench_sandbox.py [--repeat 7]``
"""

from __future__ import annotations

import argparse
import fcntl
import os
import platform
import statistics
import struct
import subprocess
import sys
import time

import numpy as np

from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.sandbox import SandboxRunner
from owdl_mesh.sandbox.pool import SandboxPool
from owdl_mesh.sandbox.process import CHILD_ENV
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner, TeacherHandle

ASKER = '''"""Benchmark questioner: PARAMS asks of `rows` random RR vectors each."""
import numpy as np
from owdl_mesh import qkit

NAME = "asker"
ACCEPTS = ("probs",)
PARAMS = {"asks": 0, "rows": 1}


def run(teacher, rng):
    x = qkit.random_rr(rng, teacher.params["rows"], teacher.n_inputs, teacher.k)
    for _ in range(teacher.params["asks"]):
        teacher.ask(x)
    return {"history": []}
'''


ECHO = r"""
import os, struct
def rd(n):
    b = b""
    while len(b) < n:
        c = os.read(0, n - len(b))
        if not c:
            os._exit(0)
        b += c
    return b
while True:
    n = struct.unpack("!I", rd(4))[0]
    body = rd(n)
    os.write(1, struct.pack("!I", n) + body)
"""


def _pipe_floor(nbytes: int, trips: int) -> float:
    """Seconds per round trip of ``nbytes`` each way between two bare Python processes."""
    p = subprocess.Popen([sys.executable, "-I", "-S", "-c", ECHO], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, bufsize=0)
    try:
        for fd in (p.stdin.fileno(), p.stdout.fileno()):
            fcntl.fcntl(fd, 1031, 1 << 20)  # F_SETPIPE_SZ, as the sandbox does
        msg = struct.pack("!I", nbytes) + bytes(nbytes)
        out, inp = p.stdin.fileno(), p.stdout.fileno()

        def trip() -> None:
            os.write(out, msg)
            got = 0
            while got < len(msg):
                got += len(os.read(inp, len(msg) - got))

        trip()
        t0 = time.perf_counter()
        for _ in range(trips):
            trip()
        return (time.perf_counter() - t0) / trips
    finally:
        p.kill()
        p.wait()
        p.stdin.close()
        p.stdout.close()


def _median(fn, repeat: int, setup=None) -> float:
    """Median wall time of ``fn()``; ``setup()`` runs untimed before each call."""
    if setup:
        setup()
    fn()  # warm caches, pools, page tables
    out = []
    for _ in range(repeat):
        if setup:
            setup()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


class EchoLocalizer:
    """Answers from a precomputed table (≈ free), so round trips show the sandbox's cost."""

    n_inputs = 100
    n_classes = 100
    rank_depth = 10
    kinds = frozenset({"probs"})

    def __init__(self, rows: int) -> None:
        p = np.random.default_rng(0).random((rows, 100)).astype(np.float32)
        self.table = p / p.sum(axis=1, keepdims=True)

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        return self.table[: len(x)]


def _ok(res) -> None:
    if not res.ok:
        raise SystemExit(f"benchmark transfer failed: [{res.error_code}] {res.error_message}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--asks", type=int, default=300, help="asks per round-trip transfer (300)")
    a = ap.parse_args()

    loc = PrototypeLocalizer.random(np.arange(10) * 10 + 3, n_classes=100, n_inputs=100, k=10, seed=1)
    teacher = TeacherModel(loc)
    budget = Budget(max_questions=10_000 + 1024 * a.asks * 2, max_per_class=10, max_total=1000,
                    wall_time_s=120, think_time_s=60, memory_mb=1024)
    asker = QuestionerProgram.from_source(ASKER, origin="bench:asker")
    entropy = load_questioner("entropy")
    inproc = InProcessRunner()
    rows: list[tuple[str, float, float, str]] = []

    # cold start vs a bare interpreter importing numpy
    pool0 = SandboxPool(0)

    def cold() -> None:
        pool0.start_child().kill()

    def bare() -> None:
        subprocess.run([sys.executable, "-I", "-S", "-B", "-c",
                        f"import sys; sys.path[:0] = {sys.path[1:]!r}; import numpy"],
                       env=dict(CHILD_ENV), check=True)

    rows.append(("cold start (to locked down)", _median(cold, a.repeat), _median(bare, a.repeat),
                 "bare python -I -S -B + import numpy"))

    with SandboxRunner(pool_size=2) as sb:
        def full() -> None:
            assert sb.pool.wait_full(60)

        def warm(program, params, bud=budget, who=teacher):
            return lambda: _ok(sb.run(program, who, bud, params=params))

        def here(program, params, bud=budget, who=teacher):
            return lambda: _ok(inproc.run(program, who, bud, params=params))

        echo = TeacherModel(EchoLocalizer(1024))

        def sandbox_asks(rows_: int) -> tuple[float, float]:
            """(median ask cycle, mean per ask from serve_s minus an empty questioner's)."""
            full()
            empty = sb.run(asker, echo, budget, params={"asks": 0})
            full()
            res = sb.run(asker, echo, budget, params={"asks": a.asks, "rows": rows_})
            _ok(empty)
            _ok(res)
            return (res.sandbox.ask_cycle_s["median"],
                    (res.sandbox.serve_s - empty.sandbox.serve_s) / a.asks)

        def handle_asks(rows_: int) -> tuple[float, float]:
            rec = QuestionRecord(echo, budget)
            h = TeacherHandle(rec, {}, 10)
            x = random_rr(np.random.default_rng(0), rows_, 100, 10)
            times = []
            for _ in range(a.asks):
                t0 = time.perf_counter()
                h.ask(x)
                times.append(time.perf_counter() - t0)
            return statistics.median(times), statistics.mean(times)

        rows.append(("warm start + empty transfer", _median(warm(asker, {"asks": 0}, who=echo), a.repeat, full),
                     _median(here(asker, {"asks": 0}, who=echo), a.repeat), "in-process, same transfer"))
        for n in (1, 1024):
            sbm = [sandbox_asks(n) for _ in range(a.repeat)]
            ipm = [handle_asks(n) for _ in range(a.repeat)]
            label = f"{n} vector{'s' if n > 1 else ''}"
            med = statistics.median(m for m, _ in sbm)
            rows.append((f"ask round trip, {label}, median", med,
                         statistics.median(m for m, _ in ipm), "in-process TeacherHandle.ask, same table model"))
            rows.append((f"ask round trip, {label}, mean", statistics.median(m for _, m in sbm),
                         statistics.median(m for _, m in ipm), "same; the mean carries the box's scheduling stalls"))
            nbytes = n * 100 * 4 + 64
            floor = statistics.median(_pipe_floor(nbytes, a.asks) for _ in range(a.repeat))
            rows.append((f"  pipe floor, {nbytes} B each way", med, floor,
                         "bare Python echo over a pipe (the OS's share)"))
        eb = budget.replace(max_questions=10_000, max_per_class=10)
        ent_i = _median(here(entropy, None, eb), a.repeat)
        rows.append(("entropy transfer T'=10,000 T=10, warm",
                     _median(warm(entropy, None, eb), a.repeat, full), ent_i,
                     "in-process, same transfer"))
        cold_runner = SandboxRunner()
        rows.append(("entropy transfer T'=10,000 T=10, cold",
                     _median(lambda: _ok(cold_runner.run(entropy, teacher, eb)), a.repeat), ent_i,
                     "in-process, same transfer"))

    load = os.getloadavg()
    print(f"# bench_sandbox: {platform.machine()}, {os.cpu_count()} CPUs, Python "
          f"{platform.python_version()}, numpy {np.__version__}, load avg {load[0]:.1f}; "
          f"median of {a.repeat}")
    print(f"| {'measure':<40} | {'sandbox':>10} | {'in-process / ref':>16} | {'ratio':>7} | reference |")
    print(f"|{'-' * 42}|{'-' * 12}:|{'-' * 17}:|{'-' * 8}:|-----------|")
    for name, ours, ref, what in rows:
        ratio = ours / ref if ref > 0 else float("inf")
        print(f"| {name:<40} | {_fmt(ours):>10} | {_fmt(ref):>16} | {ratio:>6.1f}× | {what} |")


def _fmt(s: float) -> str:
    if s >= 0.1:
        return f"{s * 1e3:.0f} ms"
    if s >= 1e-3:
        return f"{s * 1e3:.2f} ms"
    return f"{s * 1e6:.0f} µs"


if __name__ == "__main__":
    main()
