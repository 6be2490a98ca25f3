"""The background reaper: :data:`REAPER` waits for and closes children killed without waiting.

:meth:`~owdl_mesh.sandbox.process.ChildProcess.kill` with ``wait=False`` sends SIGKILL at
once and hands the child here; one daemon thread waits for it and closes its pipes
and pidfd, so a transfer's result never waits for a dying process's teardown.
:meth:`_Reaper.drain` lets tests and benchmarks wait until every handed-over child is gone.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

__all__ = ["REAPER", "Reapable"]


class Reapable(Protocol):
    """What the reaper needs of a killed child (:class:`~owdl_mesh.sandbox.process.ChildProcess`)."""

    def wait_keeper(self, timeout: float = 10.0) -> int:
        """Reap the started process; its exit status."""
        ...

    def close_handles(self, drain: bool = True) -> None:
        """Close the reaped child's pipes and descriptors."""
        ...


class _Reaper:
    """Reaps children killed with ``kill(wait=False)`` on one daemon thread."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._queue: list[Reapable] = []
        self._busy = 0
        self._thread: threading.Thread | None = None

    def add(self, child: Reapable) -> None:
        with self._cond:
            self._queue.append(child)
            self._busy += 1
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._loop, name="owdl-sandbox-reaper",
                                                daemon=True)
                self._thread.start()
            self._cond.notify_all()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue:
                    self._cond.wait()
                child = self._queue.pop(0)
            try:
                child.wait_keeper()
                child.close_handles(drain=False)
            finally:
                with self._cond:
                    self._busy -= 1
                    self._cond.notify_all()

    def drain(self, timeout: float) -> bool:
        """Wait until every child handed over so far is reaped and closed."""
        end = time.monotonic() + timeout
        with self._cond:
            while self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


REAPER = _Reaper()
