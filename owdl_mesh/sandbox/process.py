"""One questioner child, host side: start it, talk frames to it, watch it, kill it.

A :class:`ChildProcess` is a fresh ``python -I -S -B owdl_mesh/sandbox/child.py`` started
with :mod:`subprocess` (a new interpreter, never a fork of this process: a process with a
Zenoh session must not fork), an empty environment but for thread counts
(:data:`CHILD_ENV`), ``close_fds``, its own session, and three pipes: requests (its fd 0),
frames (its fd 1), stderr (its fd 2).

Its parts, one module each: the frames and the event loop over the pipes and the pidfd
(:mod:`.pipes`, which also defines :class:`~owdl_mesh.sandbox.pipes.ChildDied`), the
think-time watchdog (:mod:`.watchdog`), what the kernel confirms of the child's report
(:mod:`.kernel_view`). This module starts the child, checks its ``ready`` frame, lowers its
limits per transfer and ends it. Also here: :func:`child_paths` (the ``sys.path`` the child
is given). Killed children that need not be waited for go to
:data:`owdl_mesh.sandbox.reaper.REAPER`; the pool that starts children ahead of time is
:mod:`owdl_mesh.sandbox.pool`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from owdl_mesh.errors import SandboxProtocolError, SandboxTimeout, SandboxUnavailable
from owdl_mesh.sandbox import seccomp, trap
from owdl_mesh.sandbox.config import SandboxConfig
from owdl_mesh.sandbox.kernel_view import kernel_view, parent_pid
from owdl_mesh.sandbox.lockdown import vm_size
from owdl_mesh.sandbox.pipes import ChildDied, ChildPipes
from owdl_mesh.sandbox.reaper import REAPER
from owdl_mesh.sandbox.watchdog import ThinkWatch

__all__ = ["ChildProcess", "child_paths", "CHILD_ENV", "CHILD_SCRIPT"]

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
        assert mod.__file__ is not None  # noqa: S101 - narrows for mypy; regular packages (an __init__.py), never namespace ones
        p = str(Path(mod.__file__).resolve().parent.parent)
        if p not in out:
            out.append(p)
    return out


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
            # Our own interpreter (isolated mode) running our child script with a config we
            # built; no shell, and the questioner's source goes in later over the pipe.
            self.proc = subprocess.Popen(  # noqa: S603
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
        self.watch = ThinkWatch(self.pid)
        self.pipes = ChildPipes(self.proc, self.pidfd, self.watch,
                                frame_cap=config.max_frame_bytes, stderr_bytes=config.stderr_bytes)
        self.layers: tuple[str, ...] = ()
        self.notes: dict[str, str] = {}
        self.ready_s = 0.0
        self.killed_by_host = False
        self._state = "live"  # live → (reaping →) closed

    @property
    def returncode(self) -> int | None:
        """The started process's exit status once it has been reaped (else None)."""
        return self.proc.returncode

    @property
    def frame_cap(self) -> int:
        """The largest frame the host accepts from this child, bytes."""
        return self.pipes.frame_cap

    @frame_cap.setter
    def frame_cap(self, value: int) -> None:
        self.pipes.frame_cap = value

    @property
    def stderr_total(self) -> int:
        """Bytes the child wrote to stderr in all (the tail keeps the last ones)."""
        return self.pipes.stderr_total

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
        seen = kernel_view(self.pid)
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
        ppid = parent_pid(host_pid)
        if ppid != self.proc.pid:
            os.close(fd)
            raise SandboxUnavailable(f"process {host_pid} is not the questioner child's "
                                     f"(its parent is {ppid}, not {self.proc.pid})")
        self._qpidfd = fd
        self.pid = host_pid
        self.watch.follow(host_pid)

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

    # -- talking to it (owdl_mesh.sandbox.pipes, owdl_mesh.sandbox.watchdog) ---------------
    def cpu_s(self) -> float:
        """CPU time the questioner has used (s); the model's answer time is spent in the
        host and never shows up here."""
        return self.watch.cpu_s()

    def start_watch(self, think_time_s: float) -> float:
        """Arm the think-time watchdog from now; returns the CPU baseline (s)."""
        return self.watch.start(think_time_s)

    def recv(self, deadline: float, *, stage: str = "waiting for the questioner") -> dict[str, Any]:
        """The next frame from the child (:meth:`ChildPipes.recv`)."""
        return self.pipes.recv(deadline, stage=stage)

    def send(self, obj: dict[str, Any], deadline: float, *, stage: str = "answering") -> None:
        """One frame to the child, never blocking past ``deadline`` (:meth:`ChildPipes.send`)."""
        self.pipes.send(obj, deadline, stage=stage)

    def stderr_text(self) -> str:
        """What the child wrote to stderr so far, the bounded tail, decoded (bad bytes
        replaced); for error messages, never parsed."""
        return self.pipes.stderr_text()

    def alive(self) -> bool:
        """False once the child has died (checks the pidfd without blocking)."""
        return self.returncode is None and not self.pipes.dead()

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
                with contextlib.suppress(OSError, ValueError):
                    self.pipes.drain_stderr()
                self._state = "reaping"
                REAPER.add(self)
                return None
            self.wait_keeper()
        self.close_handles()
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
            with contextlib.suppress(OSError):
                signal.pidfd_send_signal(self.pidfd, signal.SIGKILL)
            return self.proc.wait()

    def close_handles(self, drain: bool = True) -> None:
        """Close the pipes and every descriptor of a reaped child; ``drain`` reads the
        stderr tail first (the reaper does not: the runner may be reading it right now)."""
        if drain:
            with contextlib.suppress(OSError, ValueError):
                self.pipes.drain_stderr()
        self.pipes.close()
        self.watch.close()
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
