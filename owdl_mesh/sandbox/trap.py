"""Which forbidden system call ended a child: the SIGSYS report, without weakening the filter.

The seccomp filter answers a forbidden call with ``SECCOMP_RET_TRAP``: the call is **not
executed** and the kernel forces a SIGSYS whose ``siginfo`` carries the call's number
(``si_syscall``), its ABI (``si_arch``) and the filter's data (``si_errno``). The child's
SIGSYS handler is libc's ``_exit`` itself, so the process ends at once with exit status 31
(SIGSYS) and no code of the questioner's runs after the call. Its signal stack
(``sigaltstack``, ``SA_ONSTACK``) is a page of a sealed memfd the host created and also
holds, so the ``siginfo`` the kernel writes there on delivery is readable by the host after
the child is dead::

    host                                    child (before lockdown)
    memfd (64 KiB, sealed size) ─pass_fds─→ mmap MAP_SHARED, close the fd
                                            sigaltstack(that memory)
                                            sigaction(SIGSYS, _exit, SA_SIGINFO|SA_ONSTACK)
                                            seccomp: forbidden → RET_TRAP | TRAP_DATA
    exit status 31 → pread the memfd, find  socket() → kernel writes siginfo on the stack,
    {31, TRAP_DATA, SYS_SECCOMP, …, nr,     calls _exit(31) → exit_group (allowed)
     arch} → "socket (41)"

Why this does not weaken the sandbox (docs/security.md, "Naming the forbidden call"):

* the forbidden call never runs (TRAP, like KILL, skips it) and the handler is fixed code in
  libc's read-only text: the questioner cannot make it return, because the filter traps
  ``rt_sigaction(SIGSYS, act != NULL)`` (so the handler cannot be replaced or ignored),
  ``signalfd``/``sigtimedwait`` are not allowed at all, and a SIGSYS the questioner blocks
  with ``rt_sigprocmask`` or ignores is unblocked and reset to the default action by the
  kernel when seccomp forces it (``force_sig_info_to_task``): the process dies by the signal;
* what the child can do to the shared page only changes the *message*: moving its signal
  stack or scribbling on the page loses or forges the name (the host then says "a forbidden
  system call" or names the wrong one); the host only ``pread``s a fixed 64 KiB and looks
  for one fixed 32-byte pattern, and the code is ``sandbox.violation`` either way;
* the arch check and the x32 check still kill outright: their syscall numbers mean nothing.
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import signal
import struct

__all__ = ["REGION_BYTES", "TRAP_DATA", "arm", "make_region", "read_report"]

#: Size of the shared signal stack: room for a signal frame with the largest XSAVE state
#: (AVX-512 ≈ 2.7 KiB; AMX would need 11 KiB).
REGION_BYTES = 64 * 1024
#: The filter's SECCOMP_RET_DATA for a trap; the kernel puts it in ``si_errno``.
TRAP_DATA = 0x5EC
#: ``si_code`` of a seccomp SIGSYS.
_SYS_SECCOMP = 1
_SIGSYS = int(signal.SIGSYS)
#: ``siginfo_t`` on 64-bit Linux: signo, errno, code (3 × int32), 4 bytes of padding,
#: then ``_sigsys``: call address (u64), syscall (int32), arch (u32).
_SIGINFO = struct.Struct("=iii4xQiI")

_PROT_RW = 0x1 | 0x2
_MAP_SHARED = 0x01
_SA_SIGINFO = 0x4
_SA_ONSTACK = 0x08000000


def make_region() -> int:
    """Host side: a zeroed, size-sealed memfd of :data:`REGION_BYTES` (close-on-exec).

    Sealed against shrinking so a child can never make the host's read fault.
    """
    fd = os.memfd_create("owdl-sigsys", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
    try:
        os.ftruncate(fd, REGION_BYTES)
        fcntl.fcntl(fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_SEAL)
    except OSError:
        os.close(fd)
        raise
    return fd


class _StackT(ctypes.Structure):
    _fields_ = [("ss_sp", ctypes.c_void_p), ("ss_flags", ctypes.c_int), ("ss_size", ctypes.c_size_t)]


class _SigAction(ctypes.Structure):  # glibc's struct sigaction (x86_64 and aarch64)
    _fields_ = [("sa_handler", ctypes.c_void_p), ("sa_mask", ctypes.c_ulong * 16),
                ("sa_flags", ctypes.c_int), ("sa_restorer", ctypes.c_void_p)]


def arm(fd: int) -> None:
    """Child side, before lockdown: map the host's memfd as the signal stack and make
    libc's ``_exit`` the SIGSYS handler. Raises OSError; the caller then keeps the kill."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int,
                          ctypes.c_int, ctypes.c_long]
    addr = libc.mmap(None, REGION_BYTES, _PROT_RW, _MAP_SHARED, fd, 0)
    if addr is None or addr == ctypes.c_void_p(-1).value:
        raise OSError(ctypes.get_errno(), f"mmap of the SIGSYS stack: {os.strerror(ctypes.get_errno())}")
    stack = _StackT(addr, 0, REGION_BYTES)
    if libc.sigaltstack(ctypes.byref(stack), None) != 0:
        raise OSError(ctypes.get_errno(), f"sigaltstack: {os.strerror(ctypes.get_errno())}")
    act = _SigAction()
    act.sa_handler = ctypes.cast(libc._exit, ctypes.c_void_p).value
    act.sa_flags = _SA_SIGINFO | _SA_ONSTACK
    if libc.sigaction(_SIGSYS, ctypes.byref(act), None) != 0:
        raise OSError(ctypes.get_errno(), f"sigaction(SIGSYS): {os.strerror(ctypes.get_errno())}")


def read_report(fd: int, audit_arch: int) -> int | None:
    """Host side, after the child exited with status 31: the trapped syscall number, or
    None when the page holds no seccomp SIGSYS record for ``audit_arch``."""
    try:
        data = os.pread(fd, REGION_BYTES, 0)
    except OSError:
        return None
    head = struct.pack("=iii", _SIGSYS, TRAP_DATA, _SYS_SECCOMP)
    pos = data.find(head)
    while 0 <= pos <= len(data) - _SIGINFO.size:
        _signo, _errno, _code, _addr, nr, arch = _SIGINFO.unpack_from(data, pos)
        if arch == audit_arch and 0 <= nr < 0x40000000:
            return int(nr)
        pos = data.find(head, pos + 1)
    return None
