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
"""

from __future__ import annotations

import ctypes
import os
import resource
import time

from owdl_mesh.sandbox import seccomp, trap

__all__ = ["LAYERS", "lock_down", "vm_size"]

#: Every layer name, in the order they are installed / reported.
LAYERS: tuple[str, ...] = ("process", "netns", "ipcns", "mountns", "utsns", "rlimits", "uid",
                           "no_new_privs", "seccomp")

_CLONE = {"netns": 0x40000000, "ipcns": 0x08000000, "mountns": 0x00020000, "utsns": 0x04000000}
#: The child's hostname in its own UTS namespace.
HOSTNAME = b"sandbox"
_PR_SET_NO_NEW_PRIVS = 38
_PR_SET_DUMPABLE = 4


def lock_down(*, memory_mb: int, cpu_s: int, uid: int = 65534, gid: int = 65534,
              skip: tuple[str, ...] = (), trap_fd: int | None = None) -> tuple[list[str], dict[str, str]]:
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
    for name, flag in _CLONE.items():
        if name in skip:
            notes[name] = "skipped on request"
        elif libc.unshare(ctypes.c_int(flag)) == 0 and (
                name != "utsns" or libc.sethostname(HOSTNAME, len(HOSTNAME)) == 0):
            active.append(name)
        else:
            notes[name] = os.strerror(ctypes.get_errno())
    if "rlimits" in skip:
        notes["rlimits"] = "skipped on request"
    else:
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
    if "no_new_privs" in skip:
        notes["no_new_privs"] = "skipped on request"
    elif libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) == 0:
        libc.prctl(_PR_SET_DUMPABLE, 0, 0, 0, 0)  # no ptrace/proc access by same-uid peers
        active.append("no_new_privs")
    else:
        notes["no_new_privs"] = os.strerror(ctypes.get_errno())
    if "seccomp" in skip:
        notes["seccomp"] = "skipped on request"
    elif "no_new_privs" not in active:
        notes["seccomp"] = "needs no_new_privs"
    else:
        try:
            notes["seccomp_mode"] = seccomp.install_filter(trap=armed)
            active.append("seccomp")
        except OSError as exc:
            notes["seccomp"] = str(exc)
    return active, notes


def vm_size(pid: int | str = "self") -> int:
    """Address space of a process in bytes (``VmSize`` of ``/proc/<pid>/status``)."""
    with open(f"/proc/{pid}/status", "rb") as f:
        for line in f:
            if line.startswith(b"VmSize:"):
                return int(line.split()[1]) * 1024
    raise OSError(f"no VmSize in /proc/{pid}/status")


def _close_other_fds() -> None:
    # Only the request pipe, the frame pipe and stderr may stay open; the host starts us
    # with close_fds, this is the second lock on that door.
    fds = [int(f) for f in os.listdir("/proc/self/fd")]
    for fd in fds:
        if fd > 2:
            try:
                os.close(fd)
            except OSError:
                pass  # the listdir fd itself, already closed
