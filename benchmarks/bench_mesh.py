"""The mesh against in-process: localize throughput, a whole transfer, concurrent students.

One run, one table. The teacher is a real ``owdl peer teacher`` child process (its own
interpreter, a Zenoh peer listening on 127.0.0.1, multicast scouting off) serving an MLP
localizer (N=100 → hidden → C=100; the paper's hidden width 4096 by default); students are
Zenoh sessions in this process connected to it. The in-process reference calls the same
model (and, for transfers, the same runner kind) directly in this process.

Rows:

* ``localize bN`` — vectors answered per second (``probs``), batches of N rows, one student;
  reference: ``model.answer(x, "probs")`` in-process.
* ``  vs floor bN`` — the same call in ms, against the bare-Zenoh floor: a plain ``get`` with a
  payload of our request's size, answered by a bare queryable (its own process, same
  session settings) with one reply of our reply stream's total size, plus the model's own
  time for that batch in-process. The note gives what the serving path adds on top
  (ours − floor; the targets of issue 10: ≤ 0.2 ms at batch 1, ≤ 5 % at batch 1024). The
  three are measured alternately in the same run, best of rounds.
* ``  wire v1 bN`` — where the teacher's card lists ``wire2`` (the student then asks in wire
  v2, one reply frame per answer): the same call from a client held on wire v1, as an older
  student asks, measured in the same rounds; its reference column is the v2 call above.
* ``transfer`` — one whole transfer (entropy questioner, T′ questions, T per class) in
  seconds; reference: :class:`~owdl_mesh.service.LocalTeacher` with the same runner
  (the sandbox by default, ``--unsandboxed`` for in-process runners on both sides).
* ``students xK`` — aggregate localize throughput (batch 1024) of K students querying at
  once, each from its own Zenoh session; reference: one in-process caller.

Run: ``.venv/bin/python benchmarks/bench_mesh.py [--hidden 4096] [--seconds 3]``
(``--bare-responder PORT`` is the floor's responder child mode, started by the benchmark.)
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
import uuid
from pathlib import Path

import numpy as np

from owdl_mesh import wire
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher, open_session
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import LocalTeacher
from owdl_mesh.transfer.budget import Budget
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


def _best_rates(fns, rows: int, seconds: float, rounds: int = 3) -> list[float]:
    """Best-of-``rounds`` rates of each of ``fns`` (``seconds`` each in all), measured in
    turn within each round so that load from other processes on a shared machine hits all
    of them alike."""
    best = [0.0] * len(fns)
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            best[i] = max(best[i], _rate(fn, rows, seconds / rounds))
    return best


#: Key prefix of the bare floor's queryable: ``bench/bare/<reply bytes>``.
MODEL_KEY = "bench/model"
BARE_KEY = "bench/bare"


def _bare_responder(port: int, model_path: str | None = None) -> None:
    """Child mode: a bare Zenoh queryable answering ``bench/bare/<n>`` with ``n`` bytes.

    It reads the request payload (as a server must) and sends one reply, nothing else: the
    floor under our serving path. With ``model_path`` it also answers ``bench/model``: the
    payload is raw float32 rows of 100, the reply the model's raw float32 ``probs`` — a bare
    Python server of the same model, with none of our envelopes, checks, policy or queues.
    Runs until stdin closes.
    """
    opts = ZenohOptions.loopback(listen=[f"tcp/127.0.0.1:{port}"])
    session = open_session(opts)
    blobs: dict[int, bytes] = {}
    model = None
    if model_path is not None:
        import torch

        torch.set_num_threads(1)
        model = MLPLocalizer.load(model_path)

    def on_model(query) -> None:
        with query:
            x = np.frombuffer(query.payload.to_bytes(), np.float32).reshape(-1, 100)
            query.reply(query.key_expr, np.asarray(model.answer(x, "probs"), np.float32).tobytes())

    def on_query(query) -> None:
        with query:
            if query.payload is not None:
                query.payload.to_bytes()
            n = int(str(query.key_expr).rsplit("/", 1)[1])
            blob = blobs.get(n)
            if blob is None:
                blob = blobs[n] = bytes(min(n, 64 << 20))
            query.reply(query.key_expr, blob)

    try:
        decl = session.declare_queryable(f"{BARE_KEY}/*", on_query)
        if model is not None:
            session.declare_queryable(MODEL_KEY, on_model)
        token = session.liveliness().declare_token(f"{BARE_KEY}/alive")
        print(json.dumps({"event": "ready"}), flush=True)
        sys.stdin.read()  # until the benchmark closes our stdin
        token.undeclare()
        decl.undeclare()
    finally:
        session.close()


def _wire_sizes(session, fleet: str, robot: str, requester: str, x: np.ndarray,
                v: int = 1) -> tuple[int, int, int]:
    """(request bytes, reply bytes in all, reply frames) of one localize, by a plain request
    of envelope version ``v``.

    Built from docs/protocol.md rather than from the client's internals, so the floor's sizes
    follow the wire whatever the code around it does.
    """
    import zenoh

    req = wire.packb({"proto": "owdl", "v": v, "op": "localize", "request_id": uuid.uuid4().hex,
                      "requester": requester,
                      "body": {"x": wire.pack_array(np.ascontiguousarray(x, np.float32)),
                               "kind": "probs"}})
    sizes = [len(r.ok.payload) for r in session.get(
        f"owdl/{fleet}/{robot}/localize/{requester}", payload=req, timeout=60,
        consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]
    if not sizes:
        raise RuntimeError("the teacher sent no localize reply to the plain request")
    return len(req), sum(sizes), len(sizes)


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
    ap.add_argument("--bare-responder", type=int, metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--bare-model", metavar="PATH", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.bare_responder:
        _bare_responder(a.bare_responder, a.bare_model)
        return
    load0 = os.getloadavg()[0]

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
    bare_port = _port()
    bare = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--bare-responder",
                             str(bare_port), "--bare-model", str(tmp / "teacher.pt")],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    sessions = []
    floor_sessions = []
    rows: list[tuple[str, str, float, float, str]] = []
    try:
        ready = json.loads(teacher.stdout.readline())
        if json.loads(bare.stdout.readline()).get("event") != "ready":
            raise RuntimeError("the bare responder did not start")
        opts = ZenohOptions.loopback(connect=[f"tcp/127.0.0.1:{port}"])
        s0 = open_session(opts)
        sessions.append(s0)
        with Discovery(s0, "bench") as d:
            d.wait_for(["bench"], timeout=30)
        link = ZenohTeacher(s0, "bench", "bench", requester="student-0", timeout=60)
        link.card()
        v = link.client.wire.get("bench", 1)  # 2 where the card lists wire2
        # the same client on wire v1, as an older student asks: measured in the same rounds
        link_v1 = ZenohTeacher(s0, "bench", "bench", requester="student-0", timeout=60)
        link_v1.card()
        link_v1.client.wire["bench"] = 1
        import zenoh

        sb = open_session(ZenohOptions.loopback(connect=[f"tcp/127.0.0.1:{bare_port}"]))
        floor_sessions.append(sb)  # not in ``sessions``: the students below reuse those
        seen = threading.Event()  # its token comes after its queryable: wait for it, never sleep
        sub = sb.liveliness().declare_subscriber(f"{BARE_KEY}/alive", lambda _s: seen.set(),
                                                 history=True)
        if not seen.wait(30):
            raise RuntimeError("no liveliness token from the bare responder within 30 s")
        sub.undeclare()
        for n in (1, 1024):
            x = random_rr(rng, n, 100, 10)
            req_bytes, rep_bytes, frames = _wire_sizes(s0, "bench", "bench", "student-0", x, v)
            bare_payload = bytes(req_bytes)

            def bare_get(key=f"{BARE_KEY}/{rep_bytes}", payload=bare_payload) -> None:
                for r in sb.get(key, payload=payload, timeout=60,
                                consolidation=zenoh.ConsolidationMode.NONE):
                    r.ok.payload.to_bytes()

            raw_x = np.ascontiguousarray(x, np.float32).tobytes()

            def bare_model(raw=raw_x) -> None:
                for r in sb.get(MODEL_KEY, payload=raw, timeout=60,
                                consolidation=zenoh.ConsolidationMode.NONE):
                    np.frombuffer(r.ok.payload.to_bytes(), np.float32)

            ours, ref, bare_rate, server_rate, ours_v1 = _best_rates(
                [lambda x=x: link.localize(x, "probs"), lambda x=x: model.answer(x, "probs"),
                 bare_get, bare_model, lambda x=x: link_v1.localize(x, "probs")], 1, a.seconds)
            rows.append((f"localize b{n}", "vectors/s", ours * n, ref * n, "higher is better"))
            t_ours, t_model, t_bare = 1e3 / ours, 1e3 / ref, 1e3 / bare_rate
            floor = t_bare + t_model
            extra = t_ours - floor
            met = extra <= 0.2 if n == 1 else extra <= 0.05 * floor
            target = ("target ≤ 0.2 ms" if n == 1 else f"{extra / floor * 100:+.1f} %, target ≤ 5 %")
            target += ": met" if met else ": missed"
            rows.append((f"  vs floor b{n}", "ms/call", t_ours, floor,
                         f"{extra:+.3f} ms ({target}) over bare get {t_bare:.3f} + model "
                         f"{t_model:.3f}; wire v{v}: {req_bytes} B → {rep_bytes} B in {frames} "
                         f"frame{'s' if frames != 1 else ''}"))
            t_server = 1e3 / server_rate
            rows.append((f"  vs bare server b{n}", "ms/call", t_ours, t_server,
                         f"{t_ours - t_server:+.3f} ms ({(t_ours - t_server) / t_server * 100:+.1f} %): "
                         f"what our envelopes, checks, policy, queue and frames add to a bare "
                         f"Python queryable running the same model"))
            if v != 1:
                t_v1 = 1e3 / ours_v1
                rows.append((f"  wire v1 b{n}", "ms/call", t_v1, t_ours,
                             f"{t_v1 - t_ours:+.3f} ms: the same call on wire v1 (an older "
                             f"student's), against wire v{v} above"))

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

            def student(i: int, start=start, stop=stop, links=links, busy=busy, counts=counts) -> None:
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
            fair = min(counts) / max(*counts, 1)
            # the reference right after, so both see the same background load
            ref1 = _rate(lambda: model.answer(xb, "probs"), 1024, a.seconds)
            rows.append((f"students x{k}", "vectors/s", total, ref1,
                         f"min/max per student {fair:.2f}, busy {sum(busy)}"))
    finally:
        for s in sessions + floor_sessions:
            s.close()
        bare.stdin.close()
        try:
            bare.wait(timeout=30)
        except subprocess.TimeoutExpired:
            bare.kill()
            bare.wait(timeout=30)
        bare.stdout.close()
        teacher.terminate()
        teacher.wait(timeout=30)
        teacher.stdout.close()

    cpu = os.cpu_count()
    load = os.getloadavg()[0]
    print(f"bench_mesh: MLP 100→{a.hidden}→100 teacher in its own process "
          f"(runner: {'+'.join(ready.get('layers', [])) or '?'}); students over Zenoh tcp/127.0.0.1; "
          f"{cpu} CPUs, load average {load0:.1f} → {load:.1f}; 1 torch thread per side")
    print(f"{'row':<20} {'unit':<10} {'mesh':>12} {'in-process':>12} {'ratio':>7}  note")
    for name, unit, ours, ref, note in rows:
        ratio = ours / ref
        fmt = ((lambda v: f"{v:12.4f}") if unit in ("s", "ms/call") else (lambda v: f"{v:12.0f}"))
        print(f"{name:<20} {unit:<10} {fmt(ours)} {fmt(ref)} {ratio:7.2f}  {note}")


if __name__ == "__main__":
    main()
