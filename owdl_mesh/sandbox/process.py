"""One questioner child, host side: start it, talk frames to it, watch it, kill it.

A :class:`ChildProcess` is a fresh ``python -I -S -B owdl_mesh/sandbox/child.py`` started
with :mod:`subprocess` (a new interpreter, never a fork of this process: a process with a
Zenoh session must not fork), an empty environment but for thread counts
(:data:`CHILD_ENV`), ``close_fds``, its own session, and three pipes: requests (its fd 0),
frames (its fd 1), stderr (its fd 2).

Every wait is one ``epoll`` over the child's frame pipe, its stderr pipe and its
**pidfd** (readable when it dies), bounded by the wall deadline and by the questioner's
think-time watchdog, so a child that blocks, sleeps, spins or dies is noticed without
polling. Frame lengths are checked against the cap before the payload buffer exists.
stderr is kept as a bounded tail.

Also here: :func:`child_paths` (the ``sys.path`` the child is given) and
:class:`ChildDied` (the host saw the child die while waiting on it). Killed children that
need not be waited for go to :data:`owdl_mesh.sandbox.reaper.REAPER`; the pool that starts
children ahead of time is :mod:`owdl_mesh.sandbox.pool`.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import math
import os
import resource
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from owdl_mesh import wire
from owdl_mesh.errors import (
    DecodeError,
    OversizeError,
    SandboxError,
    SandboxProtocolError,
    SandboxTimeout,
    SandboxUnavailable,
)
from owdl_mesh.sandbox import frames, seccomp, trap
from owdl_mesh.sandbox.config import SandboxConfig
from owdl_mesh.sandbox.lockdown import vm_size
from owdl_mesh.sandbox.reaper import REAPER

__all__ = ["ChildProcess", "ChildDied", "child_paths", "CHILD_ENV", "CHILD_SCRIPT"]

log = logging.getLogger("owdl_mesh.sandbox")

CHILD_SCRIPT = Path(__file__).with_name("child.py")
#: The child's whole environment: no variables but these, so numpy's BLAS and OpenMP
#: never start threads (a thread started before lockdown would escape a per-thread filter,
#: and after lockdown ``clone`` kills).
CHILD_ENV: dict[str, str] = {
    "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
    "BLIS_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1",
    "LC_ALL": "C.UTF-8",
    # Keep freed memory in the heap (no trim, no per-array mmap) so the pages the child
    # pre-faults before lockdown serve the questioner's arrays without page faults.
    "GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=67108864:glibc.malloc.trim_threshold=1073741824",
}
_F_SETPIPE_SZ = 1031
_PIPE_BYTES = 1 << 20


def child_paths() -> list[str]:
    """The exact ``sys.path`` entries the child needs (numpy, msgpack, owdl_mesh).

    The child runs with ``-S`` (no site-packages, no ``.pth`` files, so no editable-install
    hooks) and ``-I`` (no environment, no script dir), so it is told these explicitly.
    """
    import msgpack
    import numpy

    import owdl_mesh

    out: list[str] = []
    for mod in (numpy, msgpack, owdl_mesh):
        assert mod.__file__ is not None  # regular packages (an __init__.py), never namespace ones
        p = str(Path(mod.__file__).resolve().parent.parent)
        if p not in out:
            out.append(p)
    return out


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
        return -self.returncode if self.returncode < 0 else 0


class ChildProcess:
    """One questioner child, from start to kill. Not thread-safe; one owner at a time."""

    def __init__(self, config: SandboxConfig, *, memory_mb: int | None = None,
                 cpu_s: int | None = None, allow_unconfined: bool = False,
                 skip: tuple[str, ...] = ()) -> None:
        self.config = config
        self.memory_mb = min(config.memory_mb, memory_mb or config.memory_mb)
        self.rlimit_cpu_s = min(config.cpu_s, cpu_s or config.cpu_s)
        # the child's signal stack, where the kernel leaves a trapped call's number
        self._trap_fd = trap.make_region()
        cfg = {"trap_fd": self._trap_fd, "paths": child_paths(), "memory_mb": self.memory_mb,
               "cpu_s": self.rlimit_cpu_s, "allow_unconfined": bool(allow_unconfined),
               "skip": list(skip), "uid": config.uid, "gid": config.gid,
               "prefault_mb": config.prefault_mb}
        self.started_at = time.monotonic()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-I", "-S", "-B", str(CHILD_SCRIPT), json.dumps(cfg)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                env=dict(CHILD_ENV), close_fds=True, pass_fds=(self._trap_fd,),
                start_new_session=True, cwd="/", bufsize=0)
        except BaseException:
            os.close(self._trap_fd)
            raise
        self.pid = self.proc.pid
        self.pidfd = os.pidfd_open(self.pid)  # the started process (the keeper, with pidns)
        self._qpidfd = -1  # the questioner's own process, once adopted (pidns)
        assert self.proc.stdin is not None and self.proc.stdout is not None and self.proc.stderr is not None
        self._in = self.proc.stdin.fileno()  # all three are PIPEs, so never None
        self._out = self.proc.stdout.fileno()
        self._err = self.proc.stderr.fileno()
        for fd in (self._in, self._out, self._err):
            os.set_blocking(fd, False)
        for fd in (self._in, self._out):
            try:  # bigger pipes: a 1024 × 100 float32 ask fits in one write
                fcntl.fcntl(fd, _F_SETPIPE_SZ, _PIPE_BYTES)
            except OSError:
                pass
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.pidfd, selectors.EVENT_READ, "pid")
        self._sel.register(self._err, selectors.EVENT_READ, "err")
        self._out_registered = False
        self._stat_fd: int | None = None
        self.stderr_tail = bytearray()
        self.stderr_total = 0
        self.layers: tuple[str, ...] = ()
        self.notes: dict[str, str] = {}
        self.ready_s = 0.0
        self.returncode: int | None = None
        self.killed_by_host = False
        self._state = "live"  # live → (reaping →) closed
        self.frame_cap = config.max_frame_bytes
        # think-time watchdog state (see recv)
        self.think_limit: float | None = None
        self.think_time_s = 0.0
        self._cpu_last = 0.0
        self._cpu_at = 0.0

    # -- start-up ----------------------------------------------------------------------
    def wait_ready(self, allow_unconfined: bool) -> None:
        """Wait for the child's ``ready`` frame and check its layers (fail closed).

        Raises SandboxUnavailable if seccomp is missing (unless ``allow_unconfined``), if
        the kernel's view (``/proc/<pid>/status``) contradicts the child's report, or if
        the child does not come up within ``start_timeout_s``.
        """
        deadline = self.started_at + self.config.start_timeout_s
        try:
            msg = self.recv(deadline, stage="starting up")
        except SandboxTimeout:
            raise SandboxUnavailable(
                f"questioner child did not start within {self.config.start_timeout_s} s") from None
        except (ChildDied, SandboxProtocolError) as exc:
            raise SandboxUnavailable(f"questioner child failed to start: {exc}; stderr: "
                                     f"{self.stderr_text()[-500:]}") from None
        layers, notes = msg.get("layers"), msg.get("notes")
        if msg.get("t") != "ready" or not isinstance(layers, list) \
                or not all(isinstance(x, str) for x in layers) or not isinstance(notes, dict):
            raise SandboxUnavailable(f"questioner child sent no valid ready frame (got {msg.get('t')!r})")
        claimed = set(layers)
        if "pidns" in claimed:
            self._adopt(msg.get("host_pid"))
        seen = self._kernel_view()
        if "pidns" in claimed and seen.get("pidns") is False:
            raise SandboxUnavailable("the kernel's view of the child's PID namespace contradicts its report")
        if seen.get("seccomp") is not None and seen["seccomp"] != ("seccomp" in claimed):
            raise SandboxUnavailable("the kernel's seccomp status of the child contradicts its report")
        if seen.get("no_new_privs") is not None and seen["no_new_privs"] != ("no_new_privs" in claimed):
            raise SandboxUnavailable("the kernel's no_new_privs status of the child contradicts its report")
        self.layers = tuple(layers)
        self.notes = {str(k): str(v) for k, v in notes.items()}
        self.ready_s = time.monotonic() - self.started_at
        if "seccomp" not in claimed:
            why = self.notes.get("seccomp", "unknown reason")
            if not allow_unconfined:
                raise SandboxUnavailable(
                    f"seccomp filter could not be installed in the questioner child ({why}); "
                    "refusing to run foreign code (SandboxRunner(allow_unconfined=True) "
                    "runs it without the filter, loudly)")
            log.warning("RUNNING QUESTIONER CODE WITHOUT SECCOMP (allow_unconfined=True): %s; "
                        "layers: %s", why, ", ".join(self.layers))

    def _adopt(self, host_pid: Any) -> None:
        """Watch and kill the questioner itself, pid 1 of its PID namespace, whose host pid
        the ``ready`` frame names; the started process is only its keeper from now on.

        The pid must be the keeper's own child (its ``PPid``), checked after the pidfd is
        open, so a pid reused in between cannot be adopted.
        """
        if type(host_pid) is not int or host_pid <= 0:
            raise SandboxUnavailable(f"questioner child in a PID namespace sent no host pid "
                                     f"(got {host_pid!r})")
        try:
            fd = os.pidfd_open(host_pid)
        except OSError as exc:
            raise SandboxUnavailable(f"questioner process {host_pid} is gone: {exc}") from None
        ppid = None
        try:
            with open(f"/proc/{host_pid}/status", "rb") as f:
                for line in f:
                    if line.startswith(b"PPid:"):
                        ppid = int(line.split()[1])
        except (OSError, ValueError):
            pass
        if ppid != self.proc.pid:
            os.close(fd)
            raise SandboxUnavailable(f"process {host_pid} is not the questioner child's "
                                     f"(its parent is {ppid}, not {self.proc.pid})")
        self._qpidfd = fd
        self.pid = host_pid

    def _kernel_view(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        try:
            with open(f"/proc/{self.pid}/status", "rb") as f:
                text = f.read().decode("ascii", "replace")
        except OSError:
            return out
        for line in text.splitlines():
            key, _, val = line.partition(":")
            if key == "Seccomp":
                out["seccomp"] = val.strip() == "2"
            elif key == "NoNewPrivs":
                out["no_new_privs"] = val.strip() == "1"
            elif key == "NSpid":  # host pid … pid inside: pid 1 of a nested namespace
                ids = val.split()
                out["pidns"] = len(ids) > 1 and ids[-1] == "1"
        return out

    def lower_limits(self, *, memory_mb: int, think_time_s: float) -> dict[str, Any]:
        """Try to lower the address-space and CPU rlimits of a child for one transfer.

        ``prlimit`` on another process needs the same uid or CAP_SYS_RESOURCE; a host that
        runs as root *without* CAP_SYS_RESOURCE (containers) cannot lower a child that
        already dropped to nobody. Then the child keeps the limits it locked down with —
        :class:`SandboxConfig`'s, which the teacher sets to its caps, so never more than
        the teacher allows. Only ever lowers. Returns the limits in force (for the report).
        """
        mem = min(memory_mb, self.memory_mb)
        out: dict[str, Any] = {"memory_mb": self.memory_mb, "rlimit_cpu_s": self.rlimit_cpu_s}
        try:
            cur_soft, cur_hard = resource.prlimit(self.pid, resource.RLIMIT_CPU)
            soft = int(math.ceil(self.cpu_s() + think_time_s + 1.0))
            if cur_soft != resource.RLIM_INFINITY:
                soft = min(soft, cur_soft)
            hard = soft + 1 if cur_hard == resource.RLIM_INFINITY else min(soft + 1, cur_hard)
            resource.prlimit(self.pid, resource.RLIMIT_CPU, (soft, hard))
            base = vm_size(self.pid)  # idle since lockdown: the runtime's own mappings
            resource.prlimit(self.pid, resource.RLIMIT_AS, (base + mem * 1024 * 1024,) * 2)
            out.update(memory_mb=mem, rlimit_cpu_s=soft)
        except OSError as exc:
            if mem < self.memory_mb or think_time_s + 1 < self.rlimit_cpu_s:
                out["lowered"] = f"no ({exc.strerror or exc}); lockdown limits hold"
        return out

    def trapped_syscall(self) -> int | None:
        """The number of the forbidden call the child trapped on (it exited with status 31),
        from its SIGSYS report (:mod:`owdl_mesh.sandbox.trap`); None when there is none.

        The child could have forged or moved the report: the number only names the call
        in the message, it decides nothing.
        """
        if self.returncode != int(signal.SIGSYS) or self._trap_fd < 0:
            return None
        audit_arch = seccomp.ARCHES.get(seccomp.machine(), (0, {}))[0]
        return trap.read_report(self._trap_fd, audit_arch)

    # -- measurements ------------------------------------------------------------------
    def cpu_s(self) -> float:
        """CPU time the child has used (s), from ``/proc/<pid>/schedstat`` (ns resolution).

        The child is single-threaded (it cannot clone), so its main task is all of it.
        The model's answer time is spent in the host and never shows up here.
        """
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
                return self._cpu_last  # the process is gone; the pidfd tells the rest

    def start_watch(self, think_time_s: float) -> float:
        """Arm the think-time watchdog from now; returns the CPU baseline (s)."""
        c0 = self.cpu_s()
        self._cpu_last, self._cpu_at = c0, time.monotonic()
        self.think_limit = c0 + think_time_s
        self.think_time_s = think_time_s
        return c0

    def _think_timeout(self, now: float) -> float | None:
        """Seconds until the watchdog could possibly fire (CPU time ≤ wall time)."""
        if self.think_limit is None:
            return None
        bound = self.think_limit - self._cpu_last - (now - self._cpu_at)
        if bound <= 0:
            self._cpu_last, self._cpu_at = self.cpu_s(), now
            if self._cpu_last > self.think_limit:
                raise SandboxTimeout(
                    f"questioner used more than think_time_s={self.think_time_s:g} s of CPU "
                    f"time ({self._cpu_last - self.think_limit + self.think_time_s:.2f} s)")
            bound = self.think_limit - self._cpu_last
        return max(bound, 0.0005)

    # -- the event loop ----------------------------------------------------------------
    def _wait(self, deadline: float, stage: str) -> list[str]:
        now = time.monotonic()
        left = deadline - now
        if left <= 0:
            raise SandboxTimeout(f"wall time ran out while {stage}")
        think = self._think_timeout(now)
        timeout = left if think is None else min(left, think)
        events = self._sel.select(timeout)
        tags = [key.data for key, _ in events]
        if "err" in tags:
            self._drain_stderr()
        if "pid" in tags:
            self._drain_stderr()
            self.returncode = self.proc.wait()
            raise ChildDied(self.returncode, stage)
        return tags

    def _drain_stderr(self) -> None:
        while True:
            try:
                chunk = os.read(self._err, 65536)
            except BlockingIOError:
                return
            except OSError:
                chunk = b""
            if not chunk:
                try:
                    self._sel.unregister(self._err)
                except (KeyError, ValueError):
                    pass
                return
            self.stderr_total += len(chunk)
            self.stderr_tail += chunk
            if len(self.stderr_tail) > self.config.stderr_bytes:
                del self.stderr_tail[: len(self.stderr_tail) - self.config.stderr_bytes]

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
        self._think_timeout(now)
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

    def stderr_text(self) -> str:
        return self.stderr_tail.decode("utf-8", "replace")

    def alive(self) -> bool:
        """False once the child has died (checks the pidfd without blocking)."""
        if self.returncode is not None:
            return False
        return not any(key.data == "pid" for key, _ in self._sel.select(0))

    # -- the end -----------------------------------------------------------------------
    def kill(self, *, wait: bool = True) -> int | None:
        """SIGKILL the child (through the pidfd), reap it, close everything. Idempotent.

        ``wait=False`` sends the SIGKILL now — the child can do nothing more — and leaves
        reaping and closing to the background reaper (a dying process with a few hundred
        MiB mapped takes milliseconds to tear down; a transfer's result need not wait).
        Returns the exit status, or None when the reaper has it.
        """
        if self._state != "live":
            return self.returncode
        if self.returncode is None:
            self.send_kill()
            if not wait:
                try:
                    self._drain_stderr()
                except (OSError, ValueError):
                    pass
                self._state = "reaping"
                REAPER.add(self)
                return None
            self.returncode = self.wait_keeper()
        self._close()
        return self.returncode

    def send_kill(self) -> None:
        """SIGKILL the questioner's process and nothing more (no wait, no close): safe from
        another thread while the owner waits on the child, which then sees it die.

        With ``pidns`` that is the questioner itself: its keeper reaps it and dies the same
        way (a keeper killed first would leave the questioner to be reaped by someone else).
        """
        try:
            signal.pidfd_send_signal(self._qpidfd if self._qpidfd >= 0 else self.pidfd,
                                     signal.SIGKILL)
            self.killed_by_host = True
        except ProcessLookupError:
            pass
        except OSError as exc:
            if exc.errno not in (errno.ESRCH, errno.EBADF):
                raise

    def wait_keeper(self, timeout: float = 10.0) -> int:
        """Reap the started process; a keeper that outlives its questioner by ``timeout``
        seconds (it never should) is killed."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            try:
                signal.pidfd_send_signal(self.pidfd, signal.SIGKILL)
            except OSError:
                pass
            return self.proc.wait()

    def _close(self, drain: bool = True) -> None:
        if drain:  # the reaper does not: the runner may be reading the tail right now
            try:
                self._drain_stderr()
            except (OSError, ValueError):
                pass
        self._sel.close()
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f is None:  # never: all three are PIPEs
                continue
            try:
                f.close()
            except OSError:
                pass
        if self._stat_fd is not None:
            os.close(self._stat_fd)
            self._stat_fd = None
        if self.pidfd >= 0:
            os.close(self.pidfd)
            self.pidfd = -1
        if self._qpidfd >= 0:
            os.close(self._qpidfd)
            self._qpidfd = -1
        if self._trap_fd >= 0:
            os.close(self._trap_fd)
            self._trap_fd = -1
        self._state = "closed"
