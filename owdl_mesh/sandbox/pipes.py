"""The child's three pipes and its pidfd as one event loop, host side.

Requests go to the child's fd 0, frames come back on its fd 1, its fd 2 is kept as a
bounded stderr tail. Every wait is one ``epoll`` over the frame pipe, the stderr pipe and
the child's **pidfd** (readable when it dies), bounded by the wall deadline and by the
think-time watchdog (:class:`~owdl_mesh.sandbox.watchdog.ThinkWatch`), so a child that
blocks, sleeps, spins or dies is noticed without polling. A frame's length is checked
against the cap before its payload buffer exists.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import selectors
import signal
import subprocess
import time
from typing import Any

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OversizeError, SandboxError, SandboxProtocolError, SandboxTimeout
from owdl_mesh.sandbox import frames
from owdl_mesh.sandbox.watchdog import ThinkWatch

__all__ = ["ChildPipes", "ChildDied"]

_F_SETPIPE_SZ = 1031
_PIPE_BYTES = 1 << 20


class ChildDied(SandboxError):
    """Internal: the child died while the host was waiting on it (mapped by the runner)."""

    def __init__(self, returncode: int, stage: str) -> None:
        self.returncode = returncode
        self.stage = stage
        sig = -returncode if returncode < 0 else 0
        what = f"signal {signal.Signals(sig).name}" if sig and sig in signal.Signals._value2member_map_ \
            else f"exit status {returncode}"
        super().__init__(f"questioner child died ({what}) while {stage}")

    @property
    def signal(self) -> int:
        """The signal that killed the child (e.g. ``SIGSYS`` from seccomp), 0 if it exited."""
        return -self.returncode if self.returncode < 0 else 0


class ChildPipes:
    """Frames to and from one started child (``proc``, whose pidfd is ``pidfd``).

    ``frame_cap`` bounds every frame the child sends; ``stderr_bytes`` the stderr tail.
    Not thread-safe; one owner at a time.
    """

    def __init__(self, proc: subprocess.Popen[bytes], pidfd: int, watch: ThinkWatch, *,
                 frame_cap: int, stderr_bytes: int) -> None:
        # Narrows for mypy: the one caller starts the child with all three as PIPEs.
        assert proc.stdin is not None and proc.stdout is not None and proc.stderr is not None  # noqa: S101
        self.proc = proc
        self.watch = watch
        self.frame_cap = frame_cap
        self.stderr_bytes = stderr_bytes
        self._in = proc.stdin.fileno()  # all three are PIPEs, so never None
        self._out = proc.stdout.fileno()
        self._err = proc.stderr.fileno()
        for fd in (self._in, self._out, self._err):
            os.set_blocking(fd, False)
        for fd in (self._in, self._out):
            # bigger pipes: a 1024 × 100 float32 ask fits in one write (best effort)
            with contextlib.suppress(OSError):
                fcntl.fcntl(fd, _F_SETPIPE_SZ, _PIPE_BYTES)
        self._sel = selectors.DefaultSelector()
        self._sel.register(pidfd, selectors.EVENT_READ, "pid")
        self._sel.register(self._err, selectors.EVENT_READ, "err")
        self._out_registered = False
        self.stderr_tail = bytearray()
        self.stderr_total = 0

    # -- waiting -----------------------------------------------------------------------
    def _wait(self, deadline: float, stage: str) -> list[str]:
        now = time.monotonic()
        left = deadline - now
        if left <= 0:
            raise SandboxTimeout(f"wall time ran out while {stage}")
        think = self.watch.timeout(now)
        timeout = left if think is None else min(left, think)
        events = self._sel.select(timeout)
        tags = [key.data for key, _ in events]
        if "err" in tags:
            self.drain_stderr()
        if "pid" in tags:
            self.drain_stderr()
            raise ChildDied(self.proc.wait(), stage)
        return tags

    def dead(self) -> bool:
        """Whether the child's pidfd says it died (without blocking)."""
        return any(key.data == "pid" for key, _ in self._sel.select(0))

    def drain_stderr(self) -> None:
        """Read what the child wrote to stderr into the bounded tail."""
        while True:
            try:
                chunk = os.read(self._err, 65536)
            except BlockingIOError:
                return
            except OSError:
                chunk = b""
            if not chunk:
                with contextlib.suppress(KeyError, ValueError):  # already unregistered
                    self._sel.unregister(self._err)
                return
            self.stderr_total += len(chunk)
            self.stderr_tail += chunk
            if len(self.stderr_tail) > self.stderr_bytes:
                del self.stderr_tail[: len(self.stderr_tail) - self.stderr_bytes]

    def stderr_text(self) -> str:
        """The bounded stderr tail read so far, decoded as UTF-8 (bad bytes replaced)."""
        return self.stderr_tail.decode("utf-8", "replace")

    # -- frames ------------------------------------------------------------------------
    def _want_out(self, on: bool) -> None:
        if on and not self._out_registered:
            self._sel.register(self._out, selectors.EVENT_READ, "out")
        elif not on and self._out_registered:
            self._sel.unregister(self._out)
        self._out_registered = on

    def _read_into(self, buf: memoryview, deadline: float, stage: str) -> None:
        pos = 0
        while pos < len(buf):
            try:
                n = os.readv(self._out, [buf[pos:]])
            except BlockingIOError:
                self._want_out(True)
                self._wait(deadline, stage)
                continue
            if n == 0:  # EOF on the frame pipe: the child is dying; let the pidfd say how
                self._want_out(False)
                while True:
                    self._wait(deadline, stage)
            pos += n

    def recv(self, deadline: float, *, stage: str = "waiting for the questioner") -> dict[str, Any]:
        """The next frame from the child, decoded (a dict with a string ``t``).

        Raises SandboxProtocolError (oversize/garbage), SandboxTimeout (wall/think),
        ChildDied.
        """
        # the clocks are checked per frame too, not only when the host has to wait: a
        # child that streams frames back to back must not outrun its limits
        now = time.monotonic()
        if now > deadline:
            raise SandboxTimeout(f"wall time ran out while {stage}")
        self.watch.timeout(now)
        header = bytearray(frames.HEADER.size)
        self._read_into(memoryview(header), deadline, stage)
        n = frames.payload_length(header)
        if n > self.frame_cap:
            raise SandboxProtocolError(f"child announced a frame of {n} bytes, more than the cap "
                                       f"of {self.frame_cap} bytes")
        payload = bytearray(n)
        self._read_into(memoryview(payload), deadline, stage)
        try:
            obj = wire.unpackb(payload, max_bytes=self.frame_cap, what="child frame",
                               **frames.CHILD_LIMITS)
        except (DecodeError, OversizeError) as exc:
            raise SandboxProtocolError(f"garbage frame from the child: {exc}") from None
        if not isinstance(obj, dict) or not isinstance(obj.get("t"), str):
            raise SandboxProtocolError("child frame is not a map with a string 't' field")
        return obj

    def send(self, obj: dict[str, Any], deadline: float, *, stage: str = "answering") -> None:
        """Write one frame to the child without ever blocking past the deadline.

        Header and body go out with one ``writev`` (no 400 KB concatenation per answer).
        """
        body = wire.packb(obj)
        bufs = [memoryview(frames.HEADER.pack(len(body))), memoryview(body)]
        registered = False
        try:
            while bufs:
                try:
                    n = os.writev(self._in, bufs)
                except BlockingIOError:
                    if not registered:
                        self._sel.register(self._in, selectors.EVENT_WRITE, "in")
                        registered = True
                    self._wait(deadline, stage)
                    continue
                except BrokenPipeError:
                    # the child is gone or closed its end; its death (pidfd) says why
                    bufs = []
                    self._want_out(False)
                    while True:
                        self._wait(deadline, stage)
                while n and bufs:
                    if n >= len(bufs[0]):
                        n -= len(bufs[0])
                        bufs.pop(0)
                    else:
                        bufs[0] = bufs[0][n:]
                        n = 0
        finally:
            if registered:
                self._sel.unregister(self._in)

    def close(self) -> None:
        """Close the selector and the three pipes (the pidfd is its owner's to close)."""
        self._sel.close()
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f is None:  # never: all three are PIPEs
                continue
            with contextlib.suppress(OSError):
                f.close()
