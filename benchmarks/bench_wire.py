"""The localize serving path without Zenoh or a model: what our code does to one call.

One process runs, in turn, both ends of a localize call as the mesh does them: the
student encodes the request (``run_localize`` → ``encode_request``), the teacher decodes it
(``decode_request``), serves it (``TeacherService.handle``: policy, array checks, the
localizer, answer checks) and encodes the reply frames (``encode_result``), and the student
decodes the frames, reassembles and checks the document and the answers
(``decode_frame``, ``Assembler``, ``LocalizeReply.from_doc``). The localizer hands back a
precomputed answer, so what is timed is our code, none of the model's. glibc's mmap
threshold is pinned as the peers pin it (``tune_heap``): there, every fresh buffer over
128 KiB is a new mapping with its page faults, as in a teacher.

Reference (same run): what a bare Python server of the same model does to the same call:
the float32 rows' ``tobytes`` and ``np.frombuffer`` each way, nothing else (the bare
server of ``bench_mesh.py``). Both are timed alternately, best of rounds.

Run: ``.venv/bin/python benchmarks/bench_wire.py [--seconds 2] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import inspect
import os
import time

import numpy as np

from owdl_mesh.mesh.heap import tune_heap
from owdl_mesh.service import envelope as env
from owdl_mesh.service.client import run_localize
from owdl_mesh.service.policy import Context
from owdl_mesh.service.teacher import TeacherService
from owdl_mesh.spec import KINDS
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import TeacherModel


class _Fixed:
    """A localizer whose answer is ready: the call costs nothing of a model's."""

    n_inputs = 100
    n_classes = 100
    kinds = frozenset(KINDS)
    rank_depth = 10

    def __init__(self, rows: int) -> None:
        p = np.random.default_rng(1).random((rows, 100)).astype(np.float32)
        self.y = p / p.sum(axis=1, keepdims=True)

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        return self.y


def _ours(rows: int, v: int):
    service = TeacherService("t", TeacherModel(_Fixed(rows)), Budget(), runner=None)  # type: ignore[arg-type]
    ctx = Context(teacher_id="t", requester="s", bound=True)
    views = "views" in inspect.signature(env.Assembler.document).parameters
    x = np.random.default_rng(0).random((rows, 100)).astype(np.float32)

    def send(body):
        rid = "r1"
        payload = env.encode_request("localize", request_id=rid, requester="s", body=body, v=v)
        reply = service.handle(env.decode_request(payload), ctx)
        asm = env.Assembler(rid, max_bytes=env.MAX_SMALL_RESULT, v=v)
        for frame in env.encode_result(rid, reply.document(), v=v):
            asm.add(env.decode_frame(frame, max_bytes=env.MAX_SMALL_RESULT + env.REPLY_SLACK))
        return asm.document(views=True) if views else asm.document()

    card = service.card

    def call() -> None:
        run_localize(send, x, "probs", card=card, teacher="t")

    return call


def _bare(rows: int):
    x = np.random.default_rng(0).random((rows, 100)).astype(np.float32)
    y = _Fixed(rows).y

    def call() -> None:
        q = np.frombuffer(x.tobytes(), np.float32).reshape(-1, 100)
        assert q.shape[0] == rows
        np.frombuffer(y.tobytes(), np.float32).reshape(-1, 100)

    return call


def _per_call(fn, seconds: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return dt / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="per row and side, over all rounds")
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    tuned = tune_heap()
    load = os.getloadavg()[0]
    print(f"bench_wire: localize codec path in one process, no Zenoh, no model; "
          f"mmap threshold pinned: {tuned}; load average {load:.1f}")
    print(f"{'row':<20} {'unit':<10} {'ours':>10} {'bare':>10} {'ratio':>7}  note")
    for rows in (1, 1024):
        for v in (2, 1):
            fns = [_ours(rows, v), _bare(rows)]
            best = [float("inf")] * 2
            for _ in range(a.rounds):
                for i, fn in enumerate(fns):
                    best[i] = min(best[i], _per_call(fn, a.seconds / a.rounds))
            ours, bare = best[0] * 1e3, best[1] * 1e3
            print(f"{f'localize b{rows} v{v}':<20} {'ms/call':<10} {ours:>10.4f} {bare:>10.4f} "
                  f"{ours / bare:>7.1f}  +{ours - bare:.4f} ms over the bare server's tobytes/frombuffer")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
