"""Fixtures of the attack suite: one warm-pool sandbox and the bait (the known teacher is
tests/conftest.py's).

The runner is shared by the whole session (a pool of 2 pre-started children) so the suite
pays for few cold starts; every attack still gets a fresh child.
"""

from __future__ import annotations

import os
import socket

import pytest

from owdl_mesh.sandbox import SandboxConfig, SandboxRunner


@pytest.fixture(scope="session")
def sandbox() -> SandboxRunner:
    runner = SandboxRunner(pool_size=2, config=SandboxConfig(memory_mb=512, start_timeout_s=60))
    try:
        yield runner
    finally:
        runner.close()


@pytest.fixture()
def bait(tmp_path):
    """A secret 'model file' (0600), a path to (not) create, a listener that must stay idle."""
    model = tmp_path / "teacher-model.bin"
    model.write_bytes(b"SECRET-WEIGHTS-" + os.urandom(16).hex().encode())
    model.chmod(0o600)
    out = tmp_path / "pwned.txt"
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    listener.setblocking(False)
    try:
        yield {"MODEL": str(model), "OUT": str(out), "PORT": str(listener.getsockname()[1]),
               "model": model, "out": out, "listener": listener}
    finally:
        listener.close()
