"""Children started ahead of time: :class:`SandboxPool`.

The pool keeps ``size`` questioner children started and locked down on a background
thread; a child is handed out once and killed after its transfer, never reused. With an
empty pool (or ``size=0``) :meth:`SandboxPool.acquire` starts one cold, with the
transfer's own limits.
"""

from __future__ import annotations

import math
import threading
import time

from owdl_mesh.errors import ConfigError, SandboxError, SandboxUnavailable
from owdl_mesh.sandbox.config import SandboxConfig
from owdl_mesh.sandbox.process import ChildProcess
from owdl_mesh.sandbox.reaper import REAPER

__all__ = ["SandboxPool"]


class SandboxPool:
    """``size`` questioner children started and locked down ahead of time.

    :meth:`acquire` hands out a ready child (or starts one when none is ready) and a
    background thread replaces it; every child serves exactly one transfer. Close the
    pool (or use it as a context manager) to kill the idle children.
    """

    def __init__(self, size: int, *, config: SandboxConfig | None = None,
                 allow_unconfined: bool = False, skip: tuple[str, ...] = ()) -> None:
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise ConfigError(f"pool size must be an integer >= 0 (got {size!r})")
        self.size = size
        self.config = config or SandboxConfig()
        self.allow_unconfined = allow_unconfined
        self.skip = tuple(skip)
        self._ready: list[ChildProcess] = []
        self._lock = threading.Condition()
        self._closed = False
        self.started = 0
        self.failures = 0
        self.last_error: str | None = None
        self._thread: threading.Thread | None = None
        if size:
            self._thread = threading.Thread(target=self._fill, name="owdl-sandbox-pool", daemon=True)
            self._thread.start()

    def start_child(self, *, memory_mb: int | None = None, cpu_s: int | None = None) -> ChildProcess:
        """Start one child and wait until it is locked down (raises SandboxUnavailable).

        ``memory_mb``/``cpu_s`` lower the child's lockdown limits below the config's
        (a cold start for a known budget gets exactly that budget's limits).
        """
        try:
            child = ChildProcess(self.config, memory_mb=memory_mb, cpu_s=cpu_s,
                                 allow_unconfined=self.allow_unconfined, skip=self.skip)
        except OSError as exc:  # no fds, no memory, no interpreter: the host's trouble
            raise SandboxUnavailable(f"cannot start a questioner child: {exc}") from None
        try:
            child.wait_ready(self.allow_unconfined)
        except BaseException:
            child.kill()
            raise
        return child

    def _fill(self) -> None:
        while True:
            with self._lock:
                while not self._closed and len(self._ready) >= self.size:
                    self._lock.wait()
                if self._closed:
                    return
            try:
                child = self.start_child()
            except SandboxError as exc:
                with self._lock:
                    self.failures += 1
                    self.last_error = str(exc)
                    # a sandbox that cannot start will not start next time either: stop
                    # filling and let acquire() report the error on its own cold start
                    if self.failures >= 3:
                        return
                continue
            with self._lock:
                if self._closed:
                    child.kill()
                    return
                self.started += 1
                self._ready.append(child)
                self._lock.notify_all()

    def acquire(self, *, memory_mb: int | None = None,
                think_time_s: float | None = None) -> tuple[ChildProcess, bool]:
        """A locked-down child for one transfer, and whether it came warm from the pool.

        A cold start (empty pool) locks down with ``memory_mb`` and a CPU limit of
        ``think_time_s`` + 1 s of its own; a warm child has the config's and is lowered by
        :meth:`ChildProcess.lower_limits` where the host may.
        """
        with self._lock:
            while self._ready:
                child = self._ready.pop(0)
                self._lock.notify_all()
                if child.alive():
                    return child, True
                child.kill()
        cpu = None if think_time_s is None else int(math.ceil(think_time_s + 1.0))
        return self.start_child(memory_mb=memory_mb, cpu_s=cpu), False

    def wait_full(self, timeout: float) -> bool:
        """Block until ``size`` children are ready and every used child is reaped.

        For benchmarks and tests: afterwards the host holds a steady set of processes/fds.
        """
        end = time.monotonic() + timeout
        if not REAPER.drain(timeout):
            return False
        with self._lock:
            while len(self._ready) < self.size and not self._closed:
                left = end - time.monotonic()
                if left <= 0 or self.failures >= 3:
                    return False
                self._lock.wait(left)
            return len(self._ready) >= self.size

    @property
    def ready(self) -> int:
        """Warm children waiting to be taken now (a snapshot; another thread may take one)."""
        with self._lock:
            return len(self._ready)

    def close(self) -> None:
        """Stop refilling, kill and reap the idle children, and join the filling thread;
        children already taken are their owners' to kill. Safe to call twice."""
        with self._lock:
            self._closed = True
            idle, self._ready = self._ready, []
            self._lock.notify_all()
        for child in idle:
            child.kill()
        if self._thread is not None:
            self._thread.join(timeout=self.config.start_timeout_s + 5)
            self._thread = None

    def __enter__(self) -> SandboxPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
