"""Shared pieces of the integration tier: real Zenoh peers on tcp/127.0.0.1, multicast scouting off, free ports.

Sessions are closed in ``finally`` blocks; readiness is waited for by liveliness
(:class:`owdl_mesh.mesh.Discovery`), never by sleeping.
"""

from __future__ import annotations

import json
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np

from owdl_mesh.localizers import PrototypeLocalizer, ReplayBuffer
from owdl_mesh.mesh import ZenohOptions, open_session
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import TeacherModel

FLEET = "itest"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@contextmanager
def session(*, listen: Sequence[str] = (), connect: Sequence[str] = (),
            mode: str = "peer") -> Iterator[Any]:
    s = open_session(ZenohOptions.loopback(listen=list(listen), connect=list(connect), mode=mode))
    try:
        yield s
    finally:
        s.close()


def prototype_model(classes=(3, 7, 11, 19), seed: int = 0, replay: bool = True) -> TeacherModel:
    loc = PrototypeLocalizer.random(np.asarray(classes), n_classes=100, seed=seed)
    rb = None
    if replay:
        rng = np.random.default_rng(seed)
        x = np.repeat(loc.prototypes, 3, axis=0) + rng.normal(0, 0.01, (3 * len(classes), 100)).astype(np.float32)
        rb = ReplayBuffer(x.astype(np.float32), np.repeat(np.asarray(classes, np.int64), 3))
    return TeacherModel(loc, rb)


CAPS = Budget(max_questions=5000, max_per_class=10, max_total=200, max_replay_per_class=2,
              wall_time_s=30.0)


class TeacherProcess:
    """``owdl peer teacher`` as a real child process; ``start`` returns once it says ready.

    Readiness is the peer's own ``{"event": "ready"}`` line on stdout; its stderr is read
    line by line through :meth:`wait_log` (e.g. for "transfer … started").
    """

    def __init__(self, robot: str, port: int, ledger, *, model: str = "prototype:0:3,7,11,19",
                 fleet: str = FLEET, extra: tuple[str, ...] = (), listen: bool = True) -> None:
        self.robot, self.port, self.ledger = robot, port, ledger
        self.cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "teacher", "--robot", robot,
                    "--fleet", fleet, "--model", model, "--ledger", str(ledger), "--unsandboxed",
                    *(["-l", endpoint(port)] if listen else []), "--no-multicast-scouting", *extra]
        self.proc: subprocess.Popen | None = None
        self.lines: queue.Queue[str] = queue.Queue()

    def start(self) -> TeacherProcess:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        threading.Thread(target=self._pump, args=(self.proc.stderr,), daemon=True).start()
        line = self.proc.stdout.readline()
        if not line.startswith("{"):
            self.stop()
            raise RuntimeError(f"teacher {self.robot} did not start: {line!r} {self._drain()}")
        self.ready = json.loads(line)
        return self

    def _pump(self, stream) -> None:
        with stream:
            for line in stream:
                self.lines.put(line.rstrip("\n"))

    def _drain(self) -> list[str]:
        out = []
        while not self.lines.empty():
            out.append(self.lines.get_nowait())
        return out

    def wait_log(self, needle: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"teacher {self.robot} never logged {needle!r}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if needle in line:
                return line

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> int:
        """SIGTERM (a clean shutdown) and the exit code."""
        if self.proc is None:
            return 0
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=30)
            return self.proc.returncode
        finally:
            if not self.proc.stdout.closed:
                self.proc.stdout.close()

    def __enter__(self) -> TeacherProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


SLOW_QUESTIONER = '''
"""Asks one question at a time, many times: a transfer that lasts long enough to be cut."""
import numpy as np

NAME = "slow"
ACCEPTS = ("label", "probs", "ranks")
USES_REPLAY = False


def run(teacher, rng):
    for _ in range(teacher.questions_left):
        x = np.zeros((1, teacher.n_inputs), np.float32)
        x[0, rng.integers(teacher.n_inputs)] = 1.0
        teacher.ask(x)
    return {"history": [0]}
'''
