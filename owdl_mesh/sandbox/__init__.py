"""The questioner sandbox (docs/design.md §7): run a stranger's questioner against your model.

Public API::

    SandboxRunner(*, pool_size=0, pool=None, config=None, allow_unconfined=False)
        .run(program, teacher, budget, *, seed=0, params=None, k=RRF_K, codec="plain")
            -> TransferResult          (drop-in for transfer.runner.InProcessRunner)
    SandboxPool(size, *, config=None, allow_unconfined=False)   pre-started children
    SandboxConfig(memory_mb=1024, cpu_s=600, start_timeout_s=30, stderr_bytes=8192, …)
    LAYERS                                                       every layer name

Modules: :mod:`.runner` (the host's conversation with a child), :mod:`.process` (one
child process, host side), with :mod:`.pipes` (its frames and event loop),
:mod:`.watchdog` (its think time) and :mod:`.kernel_view` (what the kernel confirms of
it), :mod:`.pool` (children started ahead of time), :mod:`.reaper`
(reaping killed children off the transfer's path), :mod:`.config` (the sandbox's limits),
:mod:`.child` (the program the child runs), :mod:`.lockdown` and :mod:`.seccomp` (what the
child installs on itself), :mod:`.trap` (the SIGSYS report that names a forbidden call) and
:mod:`.syscalls` (their names), :mod:`.frames` (the framing).

Exports are resolved lazily: the child imports :mod:`.lockdown` and :mod:`.frames` from
this package and must not pay for (or be handed) the host's subprocess and thread machinery.
"""

from __future__ import annotations

from typing import Any

__all__ = ["SandboxRunner", "SandboxPool", "SandboxConfig", "LAYERS"]

_EXPORTS = {
    "SandboxRunner": "owdl_mesh.sandbox.runner",
    "SandboxPool": "owdl_mesh.sandbox.pool",
    "SandboxConfig": "owdl_mesh.sandbox.config",
    "LAYERS": "owdl_mesh.sandbox.lockdown",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'owdl_mesh.sandbox' has no attribute {name!r}")
