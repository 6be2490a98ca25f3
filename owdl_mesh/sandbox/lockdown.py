"""Child-side lockdown: the layers a questioner child puts between itself and the machine.

Runs inside the freshly started child (``python -I -S -B``) after it has imported numpy,
math, msgpack and the few owdl_mesh modules it serves the questioner with, and before it
accepts any questioner code. Order matters:

=================  ============================================================  ==========
layer              what                                                          needs
=================  ============================================================  ==========
``process``        a fresh interpreter, empty environment, fds 0/1/2 only        always
``netns``          ``unshare(CLONE_NEWNET)``: no interfaces but a down loopback  root
``ipcns``          ``unshare(CLONE_NEWIPC)``: no shared SysV IPC / POSIX mqueues  root
``mountns``        ``unshare(CLONE_NEWNS)``: a private copy of the mount table   root
``utsns``          ``unshare(CLONE_NEWUTS)``, hostname ``sandbox``: the host's     root
                   name is not the child's to read
``pidns``          the questioner is pid 1 of its own PID namespace (entered by   root
                   :func:`enter_pid_namespace` before the imports); with
                   ``mountns``, ``/proc`` is remounted to show that namespace only
``rlimits``        CPU s, address space (runtime + ``memory_mb``), NOFILE 3,    always
                   NPROC 0,
                   FSIZE 0, CORE 0
``uid``            setgroups([]), setgid/setuid to 65534 (nobody)                root
``no_new_privs``   ``prctl(PR_SET_NO_NEW_PRIVS)``, not dumpable                  always
``seccomp``        the filter of :mod:`owdl_mesh.sandbox.seccomp`                no_new_privs
=================  ============================================================  ==========

Namespaces and the uid drop are best effort (they need root); every layer that took is
reported, and the host checks the ones it can see in ``/proc/<pid>/status``. Seccomp is
the boundary: the child never accepts code without it unless the host explicitly allowed
running unconfined.

A PID namespace only applies to processes created after ``unshare(CLONE_NEWPID)``, so
:func:`enter_pid_namespace` forks: the questioner's process (pid 1 inside) goes on to
import, warm up and lock down; the process the host started stays outside as its **keeper**, holding
nothing (fds 0–2 on ``/dev/null``), waiting for it and then dying the same way (the same
exit status, or the same signal), so the host's pidfd, exit-status mapping, reaper and
pool see what they saw before. The questioner has ``PR_SET_PDEATHSIG(SIGKILL)`` (re-armed
after the uid drop, which clears it): a keeper killed first takes it along. The host kills
the questioner itself (its pidfd, from the host pid in the ``ready`` frame) and reaps the
keeper, which has reaped it. As pid 1 the questioner ignores signals it has no handler
for unless the kernel forces them: seccomp's SIGSYS, faults and SIGKILL still end it, but
RLIMIT_CPU's soft SIGXCPU does not — its hard limit (one second later) kills it with
SIGKILL; the host's think-time watchdog comes first either way. It can create no process
to reap (``clone`` is not in the filter).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import resource
import signal
import struct
import sys
import time
from typing import Any, NoReturn

from owdl_mesh.sandbox import seccomp, trap

__all__ = ["LAYERS", "lock_down", "vm_size"]

#: Every layer name, in the order they are installed / reported.
LAYERS: tuple[str, ...] = ("process", "netns", "ipcns", "mountns", "utsns", "pidns", "rlimits",
                           "uid", "no_new_privs", "seccomp")

_CLONE = {"netns": 0x40000000, "ipcns": 0x08000000, "mountns": 0x00020000, "utsns": 0x04000000}
#: The child's hostname in its own UTS namespace.
HOSTNAME = b"sandbox"
_PR_SET_NO_NEW_PRIVS = 38
_PR_SET_DUMPABLE = 4
_PR_SET_PDEATHSIG = 1
_CLONE_NEWPID = 0x20000000
_MS_NOSUID, _MS_NODEV, _MS_NOEXEC, _MS_REC, _MS_PRIVATE = 0x2, 0x4, 0x8, 0x4000, 0x40000


def enter_pid_namespace(skip: tuple[str, ...] = ()) -> tuple[int | None, str | None]:
    """Continue as pid 1 of a new PID namespace; return ``(host pid, None)`` or ``(None, why not)``.

    Returns only in the questioner's process. The process that called it becomes the
    keeper (see the module docstring) and never returns. Call it single-threaded and
    early — the child does, before it imports numpy — so the keeper stays a small
    interpreter (≈ 14 MiB RSS, 5 MiB of it private) and the questioner's imports and
    pre-faulted heap are pages of its own, not copy-on-write pages shared with the keeper.
    """
    if "pidns" in skip:
        return None, "skipped on request"
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(ctypes.c_int(_CLONE_NEWPID)) != 0:
        return None, os.strerror(ctypes.get_errno())
    r, w = os.pipe()
    try:
        pid = os.fork()
    except OSError as exc:
        os.close(r)
        os.close(w)
        return None, f"fork after unshare: {exc.strerror or exc}"
    if pid:
        os.close(r)
        os.write(w, struct.pack("<q", pid))
        _keep(pid, w)
    os.close(w)
    raw = b""
    while len(raw) < 8:
        chunk = os.read(r, 8 - len(raw))
        if not chunk:
            os._exit(7)  # the keeper died before it told us our pid
        raw += chunk
    os.set_blocking(r, False)
    # One keeper per questioner process: its pipe is this process's state, read again by
    # _check_keeper after the uid drop, so it lives at module level.
    global _keeper_pipe  # noqa: PLW0603
    _keeper_pipe = r
    _check_keeper()
    host_pid: int = struct.unpack("<q", raw)[0]
    return host_pid, None


#: The read end of the pipe whose write end only the keeper holds (EOF: the keeper is gone).
_keeper_pipe: int | None = None


def _check_keeper(*, last: bool = False) -> None:
    """(Re-)arm PR_SET_PDEATHSIG and make sure the keeper did not die before it was armed.

    Changing uid clears the death signal, so :func:`lock_down` re-arms it after the drop.
    """
    global _keeper_pipe  # noqa: PLW0603 - the process's one keeper pipe (see enter_pid_namespace)
    if _keeper_pipe is None:
        return
    ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    try:
        if os.read(_keeper_pipe, 1) == b"":
            os._exit(7)
    except BlockingIOError:
        pass  # the keeper is alive; from now on its death kills us
    if last:
        os.close(_keeper_pipe)
        _keeper_pipe = None


def _keep(pid: int, keep_fd: int) -> NoReturn:
    """The keeper: hold nothing, reap the questioner, die as it died."""
    try:
        null = os.open("/dev/null", os.O_RDWR)
        for fd in (0, 1, 2):
            os.dup2(null, fd)
        os.closerange(3, keep_fd)
        os.closerange(keep_fd + 1, 1 << 16)  # the trap memfd and /dev/null; keep_fd stays
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        ctypes.CDLL(None).prctl(_PR_SET_DUMPABLE, 0, 0, 0, 0)
        _, status = os.waitpid(pid, 0)
        if os.WIFSIGNALED(status):
            sig = os.WTERMSIG(status)
            with contextlib.suppress(OSError, ValueError):  # SIGKILL: no handler to reset
                signal.signal(sig, signal.SIG_DFL)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, [sig])
            os.kill(os.getpid(), sig)
        os._exit(os.WEXITSTATUS(status) if os.WIFEXITED(status) else 8)
    except BaseException:
        os._exit(8)
    os._exit(8)  # SIGKILL/SIGSTOP mirrored above never get here


def lock_down(*, memory_mb: int, cpu_s: int, uid: int = 65534, gid: int = 65534,
              skip: tuple[str, ...] = (), trap_fd: int | None = None,
              pidns: str | None = "not entered") -> tuple[list[str], dict[str, str]]:
    """Install every layer this process can get; return ``(active layers, notes)``.

    Parameters
    ----------
    memory_mb: MiB of address space the questioner may add: RLIMIT_AS is set to what this
        process has mapped at lockdown (≈ 190 MiB: interpreter, numpy, BLAS buffers, the
        pre-faulted heap the questioner reuses) plus ``memory_mb``.
    cpu_s: RLIMIT_CPU soft limit in whole CPU seconds of this process (hard = soft + 1).
    uid, gid: the unprivileged ids to drop to when running as root.
    skip: layers to leave out on purpose — fault injection for the host's fail-closed
        tests; the host only sends it when its caller asked for it explicitly.
    pidns: what :func:`enter_pid_namespace` said: None when this process is pid 1 of its
        own PID namespace, else why not (reported as the ``pidns`` note).
    trap_fd: the host's memfd for the SIGSYS report (:mod:`owdl_mesh.sandbox.trap`); when
        it can be armed, forbidden calls trap and are named, else they kill unnamed.

    ``notes`` maps a layer that did not take to why (errno text), for the report.
    Never raises: a missing layer is reported, and the host decides (fail closed).
    """
    libc = ctypes.CDLL(None, use_errno=True)
    active = ["process"]
    notes: dict[str, str] = {}
    armed = False
    if trap_fd is not None:
        try:
            trap.arm(trap_fd)  # before the fds close: it maps the memfd, then needs no fd
            armed = True
        except OSError as exc:
            notes["sigsys_report"] = f"not armed ({exc}); forbidden calls kill unnamed"
    _close_other_fds()
    _enter_namespaces(libc, skip, active, notes)
    _adopt_pid_namespace(libc, pidns, active, notes)
    _set_rlimits(memory_mb, cpu_s, skip, active, notes)
    _drop_uid(uid, gid, skip, active, notes)
    _check_keeper(last=True)  # after the uid drop, which cleared the death signal
    _no_new_privs(libc, skip, active, notes)
    _install_seccomp(armed, skip, active, notes)
    return active, notes


# Each layer below appends its name to ``active`` when it took, or says in ``notes`` why not.

def _enter_namespaces(libc: Any, skip: tuple[str, ...], active: list[str], notes: dict[str, str]) -> None:
    """The network, IPC, mount and UTS namespaces (hostname :data:`HOSTNAME` in the last)."""
    for name, flag in _CLONE.items():
        if name in skip:
            notes[name] = "skipped on request"
        elif libc.unshare(ctypes.c_int(flag)) == 0 and (
                name != "utsns" or libc.sethostname(HOSTNAME, len(HOSTNAME)) == 0):
            active.append(name)
        else:
            notes[name] = os.strerror(ctypes.get_errno())


def _adopt_pid_namespace(libc: Any, pidns: str | None, active: list[str], notes: dict[str, str]) -> None:
    """Report the PID namespace :func:`enter_pid_namespace` entered (``pidns`` None), and
    with a mount namespace remount ``/proc`` to show only it."""
    if pidns is not None:
        notes["pidns"] = pidns
        return
    active.append("pidns")
    if "mountns" in active:  # /proc of this namespace only (private first: no propagation)
        if libc.mount(None, b"/", None, _MS_REC | _MS_PRIVATE, None) == 0 and libc.mount(
                b"proc", b"/proc", b"proc", _MS_NOSUID | _MS_NODEV | _MS_NOEXEC, None) == 0:
            notes["proc"] = "remounted for the PID namespace"
        else:
            notes["proc"] = f"host /proc kept ({os.strerror(ctypes.get_errno())})"


def _set_rlimits(memory_mb: int, cpu_s: int, skip: tuple[str, ...], active: list[str],
                 notes: dict[str, str]) -> None:
    """CPU time, address space (the runtime's own mappings + ``memory_mb``), 3 fds, no
    processes, no file writes, no core dumps."""
    if "rlimits" in skip:
        notes["rlimits"] = "skipped on request"
        return
    try:
        used = time.process_time()
        soft = max(1, int(used + cpu_s + 0.999))
        resource.setrlimit(resource.RLIMIT_CPU, (soft, soft + 1))
        # memory_mb is the questioner's own allowance, on top of what the runtime has
        # mapped by now (interpreter, numpy, BLAS buffers, the pre-faulted heap)
        base = vm_size()
        mem = base + int(memory_mb) * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
        notes["rlimit_as"] = f"{mem >> 20} MiB = runtime {base >> 20} + {memory_mb}"
        resource.setrlimit(resource.RLIMIT_NOFILE, (3, 3))
        resource.setrlimit(resource.RLIMIT_NPROC, (0, 0))
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        active.append("rlimits")
    except (OSError, ValueError) as exc:
        notes["rlimits"] = str(exc)


def _drop_uid(uid: int, gid: int, skip: tuple[str, ...], active: list[str], notes: dict[str, str]) -> None:
    """No groups, and ``uid``/``gid`` for every id, when running as root."""
    if "uid" in skip:
        notes["uid"] = "skipped on request"
    elif os.geteuid() == 0:
        try:
            os.setgroups([])
            os.setresgid(gid, gid, gid)
            os.setresuid(uid, uid, uid)
            active.append("uid")
        except OSError as exc:
            notes["uid"] = exc.strerror or str(exc)
    else:
        notes["uid"] = f"not root (running as uid {os.geteuid()}); kept"


def _no_new_privs(libc: Any, skip: tuple[str, ...], active: list[str], notes: dict[str, str]) -> None:
    """``PR_SET_NO_NEW_PRIVS``, and not dumpable (no ptrace or /proc access by same-uid peers)."""
    if "no_new_privs" in skip:
        notes["no_new_privs"] = "skipped on request"
    elif libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) == 0:
        libc.prctl(_PR_SET_DUMPABLE, 0, 0, 0, 0)
        active.append("no_new_privs")
    else:
        notes["no_new_privs"] = os.strerror(ctypes.get_errno())


def _install_seccomp(armed: bool, skip: tuple[str, ...], active: list[str], notes: dict[str, str]) -> None:
    """The filter of :mod:`owdl_mesh.sandbox.seccomp`, last (it needs ``no_new_privs``);
    ``armed``: forbidden calls trap and are named instead of killing unnamed."""
    if "seccomp" in skip:
        notes["seccomp"] = "skipped on request"
    elif "no_new_privs" not in active:
        notes["seccomp"] = "needs no_new_privs"
    else:
        _forget_host_facts()
        try:
            notes["seccomp_mode"] = seccomp.install_filter(trap=armed)
            active.append("seccomp")
        except OSError as exc:
            notes["seccomp"] = str(exc)


def _forget_host_facts() -> None:
    """Drop what a library cached about the host before the filter goes on.

    ``platform`` keeps the first ``uname()`` it made (kernel release and build) in a module
    global that a questioner can reach through ``sys.modules``; ``uname`` is not in the
    filter, so after lockdown a library that asks again is stopped instead of served a
    cached answer. Nothing here imports ``platform``; another library may have.
    """
    plat = sys.modules.get("platform")
    if plat is not None and hasattr(plat, "_uname_cache"):
        setattr(plat, "_uname_cache", None)  # noqa: B010 - a private global mypy does not know


def vm_size(pid: int | str = "self") -> int:
    """Address space of a process in bytes (``VmSize`` of ``/proc/<pid>/status``)."""
    with open(f"/proc/{pid}/status", "rb") as f:
        for line in f:
            if line.startswith(b"VmSize:"):
                return int(line.split()[1]) * 1024
    raise OSError(f"no VmSize in /proc/{pid}/status")


def _close_other_fds() -> None:
    # Only the request pipe, the frame pipe and stderr may stay open; the host starts us
    # with close_fds, this is the second lock on that door. (The keeper's pipe is closed
    # by _check_keeper, before the filter.)
    fds = [int(f) for f in os.listdir("/proc/self/fd")]
    for fd in fds:
        if fd > 2 and fd != _keeper_pipe:
            with contextlib.suppress(OSError):  # the listdir fd itself, already closed
                os.close(fd)
