"""The seccomp BPF filter of a questioner child — the real boundary of the sandbox.

Built and installed with :mod:`ctypes` only (no libseccomp), in the child, after it has
imported everything it will ever use and before it receives any questioner code.

The filter, in order (classic BPF over ``struct seccomp_data``)::

    arch != this machine's AUDIT_ARCH          → kill      (no syscall-table confusion)
    x86_64: nr has the x32 bit (0x40000000)    → kill
    read(fd, …)          fd == 0 (the host's request pipe)          → allow, else deny
    write(fd, …)         fd ∈ {1, 2} (frames to the host, stderr)   → allow, else deny
    mmap / mprotect      prot without PROT_EXEC                     → allow, else deny
    clock_gettime / clock_nanosleep  clock id one of :data:`CLOCKS`  → allow, else deny
    rt_sigaction         signal ≠ SIGSYS, or no new action (a query) → allow, else deny
    munmap brk mremap madvise futex gettimeofday
    rt_sigprocmask rt_sigreturn sigaltstack getpid gettid exit exit_group
                                                                     → allow
    anything else                              → deny

*deny* is ``SECCOMP_RET_TRAP`` when the child armed its SIGSYS report
(:mod:`owdl_mesh.sandbox.trap`: the call is skipped and the child calls ``_exit`` at once,
leaving the call's number for the host), else the kill; *kill* is
``SECCOMP_RET_KILL_PROCESS`` (``KILL_THREAD`` on kernels before 4.14).

That list was measured: ``strace -f`` of a child running every protocol in ``protocols/``
after lockdown shows only these calls (see docs/security.md). ``open``, ``socket``,
``clone``, ``execve``, ``ptrace``, ``kill``, ``ioctl``, ``close`` … all end the child; the
host maps that (exit status 31 after a trap, or a death by SIGSYS) to ``sandbox.violation``,
naming the call when the trap report holds it.

Ending the process rather than returning an errno is deliberate: a questioner that tries a
forbidden call is hostile or broken, and a dead process cannot retry or probe the policy.
"""

from __future__ import annotations

import ctypes
import os
import struct

from owdl_mesh.sandbox.trap import TRAP_DATA as _TRAP_DATA

__all__ = ["ALLOWED", "CLOCKS", "REFUSED", "ARCHES", "build_filter", "install_filter", "machine", "pack",
           "RET_TRAP"]

# seccomp_data offsets: int nr; u32 arch; u64 ip; u64 args[6]
_OFF_NR = 0
_OFF_ARCH = 4
_OFF_ARGS = 16

# classic BPF opcodes
_LD_W_ABS = 0x20    # BPF_LD | BPF_W | BPF_ABS
_JEQ_K = 0x15       # BPF_JMP | BPF_JEQ | BPF_K
_JGE_K = 0x35       # BPF_JMP | BPF_JGE | BPF_K
_JSET_K = 0x45      # BPF_JMP | BPF_JSET | BPF_K
_RET_K = 0x06       # BPF_RET | BPF_K

RET_KILL_PROCESS = 0x80000000
RET_KILL_THREAD = 0x00000000
RET_ALLOW = 0x7FFF0000
RET_TRAP = 0x00030000

_PROT_EXEC = 0x4
_SIGSYS = 31  # the same on x86_64 and aarch64
_X32_SYSCALL_BIT = 0x40000000

#: machine() name → (AUDIT_ARCH value, syscall numbers by name)
ARCHES: dict[str, tuple[int, dict[str, int]]] = {
    "x86_64": (0xC000003E, {
        "read": 0, "write": 1, "mmap": 9, "mprotect": 10, "munmap": 11, "brk": 12,
        "rt_sigaction": 13, "rt_sigprocmask": 14, "rt_sigreturn": 15, "mremap": 25,
        "madvise": 28, "getpid": 39, "exit": 60, "gettimeofday": 96, "sigaltstack": 131,
        "gettid": 186, "futex": 202, "clock_gettime": 228, "clock_nanosleep": 230,
        "exit_group": 231, "mbind": 237, "seccomp": 317,
    }),
    "aarch64": (0xC00000B7, {  # asm-generic/unistd.h
        "read": 63, "write": 64, "exit": 93, "exit_group": 94, "futex": 98,
        "clock_gettime": 113, "clock_nanosleep": 115, "sigaltstack": 132, "rt_sigaction": 134,
        "rt_sigprocmask": 135, "rt_sigreturn": 139, "gettimeofday": 169, "getpid": 172,
        "gettid": 178, "brk": 214, "munmap": 215, "mremap": 216, "mmap": 222,
        "mprotect": 226, "madvise": 233, "mbind": 235, "seccomp": 277,
    }),
}

#: Clock ids a child may read or sleep on: the system-wide clocks and its *own* CPU clocks
#: (REALTIME, MONOTONIC, PROCESS_CPUTIME_ID, THREAD_CPUTIME_ID, MONOTONIC_RAW, the two
#: COARSE ones, BOOTTIME, TAI). Negative ids name another process's or thread's CPU clock
#: (``(~pid << 3) | kind``: without this a child read the teacher's and other jobs' CPU time,
#: and probed which pids exist) or a dynamic clock behind an fd; they kill.
CLOCKS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 11)

#: The allow-list: syscall → argument rule (None = any arguments).
#: ``("fd", (…))`` / ``("clock", (…))``: arg 0 must be one of the values (its high word 0);
#: ``("noexec", i)``: arg i lacks PROT_EXEC; ``("sigsys", 0)``: arg 0 is not SIGSYS or arg 1
#: (the new action) is NULL — the SIGSYS handler of :mod:`owdl_mesh.sandbox.trap` stays.
ALLOWED: dict[str, tuple[str, int | tuple[int, ...]] | None] = {
    "read": ("fd", (0,)),
    "write": ("fd", (1, 2)),
    "mmap": ("noexec", 2),
    "mprotect": ("noexec", 2),
    "munmap": None, "brk": None, "mremap": None, "madvise": None,
    "futex": None,
    "clock_gettime": ("clock", CLOCKS), "clock_nanosleep": ("clock", CLOCKS), "gettimeofday": None,
    "rt_sigaction": ("sigsys", 0), "rt_sigprocmask": None, "rt_sigreturn": None, "sigaltstack": None,
    "getpid": None, "gettid": None,
    "exit": None, "exit_group": None,
}

#: Calls answered with an error instead of a kill: harmless ones that libraries make and
#: whose failure they tolerate (OpenBLAS sets a NUMA policy on its buffers and ignores the
#: result). errno 1 = EPERM.
REFUSED: dict[str, int] = {"mbind": 1}
RET_ERRNO = 0x00050000


def machine() -> str:
    """The running machine's architecture name as used in :data:`ARCHES`.

    Read with ``os.uname()``, never ``platform``: ``platform.machine()`` keeps the whole
    ``uname`` (the kernel release and build among it) in ``platform._uname_cache``, where a
    sandboxed questioner can read it back after lockdown and send it out in an error.
    """
    m = os.uname().machine.lower()
    return {"amd64": "x86_64", "arm64": "aarch64"}.get(m, m)


def build_filter(arch: str | None = None, *, kill: int = RET_KILL_PROCESS,
                 deny: int | None = None) -> list[tuple[int, int, int, int]]:
    """The filter program as ``(code, jt, jf, k)`` instructions for ``arch``.

    ``kill`` answers a foreign ABI (arch, x32); ``deny`` (default: ``kill``) answers a
    forbidden call of this ABI — ``RET_TRAP | data`` to have it reported.

    Each allowed syscall is a ``jeq`` followed by a self-contained body that ends in a
    ``ret``, so every jump is a short forward offset and no labels are needed.
    Raises ``OSError`` for an architecture without a syscall table here.
    """
    arch = arch or machine()
    if arch not in ARCHES:
        raise OSError(f"no seccomp syscall table for architecture {arch!r} "
                      f"(known: {', '.join(sorted(ARCHES))})")
    audit_arch, nrs = ARCHES[arch]
    deny = kill if deny is None else deny
    prog: list[tuple[int, int, int, int]] = [
        (_LD_W_ABS, 0, 0, _OFF_ARCH),
        (_JEQ_K, 1, 0, audit_arch),
        (_RET_K, 0, 0, kill),
        (_LD_W_ABS, 0, 0, _OFF_NR),
    ]
    if arch == "x86_64":
        prog += [(_JGE_K, 0, 1, _X32_SYSCALL_BIT), (_RET_K, 0, 0, kill)]
    for name, rule in ALLOWED.items():
        body = _body(rule, deny)
        prog.append((_JEQ_K, 0, len(body), nrs[name]))
        prog += body
    for name, err in REFUSED.items():
        prog += [(_JEQ_K, 0, 1, nrs[name]), (_RET_K, 0, 0, RET_ERRNO | (err & 0xFFFF))]
    prog.append((_RET_K, 0, 0, deny))
    if len(prog) > 4096:  # BPF_MAXINSNS
        raise OSError(f"seccomp filter too long ({len(prog)} instructions)")
    return prog


def _body(rule: tuple[str, int | tuple[int, ...]] | None, kill: int) -> list[tuple[int, int, int, int]]:
    if rule is None:
        return [(_RET_K, 0, 0, RET_ALLOW)]
    what, arg = rule
    if what in ("fd", "clock") and isinstance(arg, tuple):
        values = arg
        n = len(values)
        body = [(_LD_W_ABS, 0, 0, _OFF_ARGS + 4),      # high word of arg 0 must be 0
                (_JEQ_K, 0, n + 1, 0),
                (_LD_W_ABS, 0, 0, _OFF_ARGS)]
        for i, v in enumerate(values):
            body.append((_JEQ_K, n - i, 0, v))
        return body + [(_RET_K, 0, 0, kill), (_RET_K, 0, 0, RET_ALLOW)]
    if what == "noexec" and isinstance(arg, int):
        idx = arg
        return [(_LD_W_ABS, 0, 0, _OFF_ARGS + 8 * idx),
                (_JSET_K, 0, 1, _PROT_EXEC),
                (_RET_K, 0, 0, kill),
                (_RET_K, 0, 0, RET_ALLOW)]
    if what == "sigsys":
        return [(_LD_W_ABS, 0, 0, _OFF_ARGS),               # signal number (an int: low word)
                (_JEQ_K, 0, 5, _SIGSYS),
                (_LD_W_ABS, 0, 0, _OFF_ARGS + 8),           # new action pointer, both words 0
                (_JEQ_K, 0, 2, 0),
                (_LD_W_ABS, 0, 0, _OFF_ARGS + 12),
                (_JEQ_K, 1, 0, 0),
                (_RET_K, 0, 0, kill),
                (_RET_K, 0, 0, RET_ALLOW)]
    raise ValueError(f"unknown seccomp rule {rule!r}")


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte),
                ("k", ctypes.c_uint)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(_SockFilter))]


_PR_SET_SECCOMP = 22
_SECCOMP_MODE_FILTER = 2
_SECCOMP_SET_MODE_FILTER = 1
_SECCOMP_FILTER_FLAG_TSYNC = 1


def install_filter(arch: str | None = None, *, trap: bool = False) -> str:
    """Install the filter on every thread of this process; return how (for the report).

    ``trap``: forbidden calls trap (``RET_TRAP | trap.TRAP_DATA``) instead of killing —
    only when the child armed the SIGSYS report of :mod:`owdl_mesh.sandbox.trap`.

    Requires ``no_new_privs`` (or CAP_SYS_ADMIN). Uses the ``seccomp`` syscall with
    ``SECCOMP_FILTER_FLAG_TSYNC`` so no thread is left unfiltered; falls back to
    ``prctl(PR_SET_SECCOMP)`` only when this process has exactly one thread. Raises
    ``OSError`` when the kernel refuses (the caller fails closed).
    """
    arch = arch or machine()
    _audit, nrs = ARCHES.get(arch, (0, {}))
    if not nrs:
        raise OSError(f"no seccomp syscall table for architecture {arch!r}")
    libc = ctypes.CDLL(None, use_errno=True)
    deny = (RET_TRAP | _TRAP_DATA) if trap else None
    for kill, action in ((RET_KILL_PROCESS, "kill-process"), (RET_KILL_THREAD, "kill-thread")):
        prog = build_filter(arch, kill=kill, deny=deny)
        label = f"trap+{action}" if trap else action
        arr = (_SockFilter * len(prog))(*[_SockFilter(*ins) for ins in prog])
        fprog = _SockFprog(len(prog), ctypes.cast(arr, ctypes.POINTER(_SockFilter)))
        rc = libc.syscall(ctypes.c_long(nrs["seccomp"]), ctypes.c_ulong(_SECCOMP_SET_MODE_FILTER),
                          ctypes.c_ulong(_SECCOMP_FILTER_FLAG_TSYNC), ctypes.byref(fprog))
        if rc == 0:
            return f"seccomp(TSYNC, {label}, {len(prog)} insns)"
        err = ctypes.get_errno()
        if rc > 0:
            raise OSError(f"seccomp TSYNC failed: thread {rc} could not be synchronised")
        if err == 22 and kill == RET_KILL_PROCESS:  # EINVAL: kernel < 4.14 lacks KILL_PROCESS
            continue
        if err in (22, 38) and len(os.listdir("/proc/self/task")) == 1:  # no seccomp() syscall
            rc = libc.prctl(_PR_SET_SECCOMP, _SECCOMP_MODE_FILTER, ctypes.byref(fprog), 0, 0)
            if rc == 0:
                return f"prctl(PR_SET_SECCOMP, {label}, {len(prog)} insns)"
            err = ctypes.get_errno()
        raise OSError(err, f"seccomp filter refused: {os.strerror(err)}")
    raise OSError("seccomp filter refused by the kernel")


def pack(prog: list[tuple[int, int, int, int]]) -> bytes:
    """The program as raw ``struct sock_filter`` bytes (for inspection and tests)."""
    return b"".join(struct.pack("=HBBI", *ins) for ins in prog)
