"""The sandbox's own limits: :class:`SandboxConfig`.

One frozen, keyword-only dataclass, validated on construction. It holds the ceilings that
hold for every questioner child (address space, CPU backstop, start-up time, stderr tail,
frame cap, the unprivileged ids, the pre-faulted heap); a transfer's budget only ever
lowers them (see :meth:`owdl_mesh.sandbox.process.ChildProcess.lower_limits`).
"""

from __future__ import annotations

from dataclasses import dataclass

from owdl_mesh.errors import ConfigError

__all__ = ["SandboxConfig"]


@dataclass(frozen=True, kw_only=True)
class SandboxConfig:
    """Limits of the sandbox itself (the budget adds per-transfer limits on top).

    Parameters
    ----------
    memory_mb: the most memory (MiB of address space on top of the child runtime's own
        ≈ 190 MiB) any questioner gets; a transfer gets ``min(memory_mb, budget.memory_mb)``.
    cpu_s: RLIMIT_CPU ceiling (CPU seconds) for children started ahead of a transfer;
        lowered to the granted ``think_time_s`` (+ start-up CPU + 1 s) when one is assigned.
    start_timeout_s: how long a child may take to import and lock down (wall seconds).
    stderr_bytes: how much of a child's stderr is kept (the tail).
    max_frame_bytes: hard cap on one frame from a child (a transfer's own cap is lower:
        room for ``max_questions`` questions).
    uid, gid: the unprivileged ids a child drops to when the host runs as root.
    prefault_mb: heap the child touches before lockdown and keeps (MiB of resident memory
        per idle child), so a transfer's first arrays skip page faults; 0 = none.
    """

    memory_mb: int = 1024
    cpu_s: int = 600
    start_timeout_s: float = 30.0
    stderr_bytes: int = 8192
    max_frame_bytes: int = 64 * 1024 * 1024
    uid: int = 65534
    gid: int = 65534
    prefault_mb: int = 48

    def __post_init__(self) -> None:
        if not isinstance(self.prefault_mb, int) or isinstance(self.prefault_mb, bool) \
                or not 0 <= self.prefault_mb <= 1024:
            raise ConfigError(f"sandbox prefault_mb must be an integer in 0..1024 (got {self.prefault_mb!r})")
        for name in ("memory_mb", "cpu_s", "stderr_bytes", "max_frame_bytes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ConfigError(f"sandbox {name} must be a positive integer (got {v!r})")
        if self.memory_mb < 16:
            raise ConfigError(f"sandbox memory_mb must be >= 16 (got {self.memory_mb})")
        v = self.start_timeout_s
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            raise ConfigError(f"sandbox start_timeout_s must be a number > 0 (got {v!r})")
        for name in ("uid", "gid"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 < v < 2**32 - 1:
                raise ConfigError(f"sandbox {name} must be an unprivileged id > 0 (got {v!r})")
