"""The think-time watchdog: the questioner's own CPU time against its limit.

A questioner is charged for the CPU time it spends itself, not for the time the teacher's
model takes to answer it (that runs in the host). The child cannot start threads, so its
main task's CPU time is all of it; it is read from ``/proc/<pid>/schedstat`` (nanoseconds)
through one kept file descriptor, falling back to ``/proc/<pid>/stat`` (clock ticks).

CPU time never runs faster than wall time, so between two reads the watchdog knows the
earliest moment the limit could be crossed, and the host's event loop sleeps until then
instead of polling (:meth:`ThinkWatch.timeout`).
"""

from __future__ import annotations

import os
import time

from owdl_mesh.errors import SandboxTimeout

__all__ = ["ThinkWatch"]


class ThinkWatch:
    """CPU time of one process (:attr:`pid`) against a think-time limit, once armed."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self._stat_fd: int | None = None
        #: CPU time (s) at which the watchdog fires; None until :meth:`start`.
        self.limit: float | None = None
        self.think_time_s = 0.0
        self._cpu_last = 0.0
        self._cpu_at = 0.0

    def follow(self, pid: int) -> None:
        """Watch ``pid`` from now on (the questioner itself, once the child names it)."""
        self.close()
        self.pid = pid

    def cpu_s(self) -> float:
        """CPU time the process has used (s); the last value read once it is gone."""
        try:
            if self._stat_fd is None:
                self._stat_fd = os.open(f"/proc/{self.pid}/schedstat", os.O_RDONLY)
            return int(os.pread(self._stat_fd, 128, 0).split()[0]) / 1e9
        except (OSError, ValueError, IndexError):
            try:
                with open(f"/proc/{self.pid}/stat", "rb") as f:
                    fields = f.read().rsplit(b")", 1)[1].split()
                return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
            except (OSError, ValueError, IndexError):
                return self._cpu_last  # the process is gone; its pidfd tells the rest

    def start(self, think_time_s: float) -> float:
        """Arm the watchdog from now; returns the CPU baseline (s)."""
        c0 = self.cpu_s()
        self._cpu_last, self._cpu_at = c0, time.monotonic()
        self.limit = c0 + think_time_s
        self.think_time_s = think_time_s
        return c0

    def timeout(self, now: float) -> float | None:
        """Seconds until the watchdog could fire at the earliest (None: not armed).

        Raises :class:`~owdl_mesh.errors.SandboxTimeout` once the CPU time is past the limit.
        """
        if self.limit is None:
            return None
        bound = self.limit - self._cpu_last - (now - self._cpu_at)
        if bound <= 0:
            self._cpu_last, self._cpu_at = self.cpu_s(), now
            if self._cpu_last > self.limit:
                raise SandboxTimeout(
                    f"questioner used more than think_time_s={self.think_time_s:g} s of CPU "
                    f"time ({self._cpu_last - self.limit + self.think_time_s:.2f} s)")
            bound = self.limit - self._cpu_last
        return max(bound, 0.0005)

    def close(self) -> None:
        """Close the child's ``/proc/<pid>/stat`` descriptor; idempotent."""
        if self._stat_fd is not None:
            os.close(self._stat_fd)
            self._stat_fd = None
