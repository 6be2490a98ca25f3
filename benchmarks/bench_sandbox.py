"""What the questioner sandbox costs, against the in-process runner in the same run.

Rows (medians over ``--repeat`` runs):

- cold start: a fresh child from ``Popen`` to locked down and ready (imports numpy, installs
  rlimits, namespaces, uid, seccomp). Reference: a bare ``python -I -S -B -c "import numpy"``.
- warm start: taking a ready child from a full :class:`SandboxPool` and handing it the
  program — a whole transfer that asks nothing. Reference: the same transfer in-process.
- ask round trip, 1 and 1024 vectors: per ``ask`` of a questioner that asks ``--asks``
  times — the runner's ``serve_s`` (program handed over → selection received) minus an
  empty questioner's, divided by the asks — against a table-lookup model that costs
  ≈ nothing, so the row is the sandbox's own cost (framing, pipes, validation both ways,
  the host's record). Reference: the same asks through the in-process ``TeacherHandle``.
- entropy transfer: ``protocols/entropy.py`` with T′ = 10,000 questions, T = 10, against a
  10-class teacher (probs), warm pool. Reference: the same in-process.

Teacher (start and entropy rows): a
:class:`~owdl_mesh.localizers.prototype.PrototypeLocalizer` over 10 of 100 classes (N = 100).
Pool refills happen between timed runs, never inside one. Run: ``.venv/bin/python benchmarks/bench_sandbox.py [--repeat 7]``
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np

from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.sandbox import SandboxRunner
from owdl_mesh.sandbox.host import CHILD_ENV, SandboxPool
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.perception.rrf import random_rr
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

        def serve_s(params) -> float:
            full()
            res = sb.run(asker, echo, budget, params=params)
            _ok(res)
            return res.extra["serve_s"]

        def handle_asks(rows: int) -> float:
            rec = QuestionRecord(echo, budget)
            h = TeacherHandle(rec, {}, 10)
            x = random_rr(np.random.default_rng(0), rows, 100, 10)
            t0 = time.perf_counter()
            for _ in range(a.asks):
                h.ask(x)
            return (time.perf_counter() - t0) / a.asks

        rows.append(("warm start + empty transfer", _median(warm(asker, {"asks": 0}, who=echo), a.repeat, full),
                     _median(here(asker, {"asks": 0}, who=echo), a.repeat), "in-process, same transfer"))
        empty = statistics.median(serve_s({"asks": 0}) for _ in range(a.repeat))
        for n in (1, 1024):
            per = statistics.median(serve_s({"asks": a.asks, "rows": n}) for _ in range(a.repeat))
            ref = statistics.median(handle_asks(n) for _ in range(a.repeat))
            rows.append((f"ask round trip, {n} vector{'s' if n > 1 else ''}", (per - empty) / a.asks,
                         ref, "in-process TeacherHandle.ask, same table model"))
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
