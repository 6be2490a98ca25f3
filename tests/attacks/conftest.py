"""Fixtures of the attack suite: one warm-pool sandbox, a known teacher, the bait.

The runner is shared by the whole module (a pool of 2 pre-started children) so the suite
pays for few cold starts; every attack still gets a fresh child.
"""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest

from owdl_mesh.localizers.base import ReplayBuffer
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.sandbox import SandboxConfig, SandboxRunner
from owdl_mesh.transfer.record import TeacherModel


@pytest.fixture(scope="session")
def sandbox() -> SandboxRunner:
    runner = SandboxRunner(pool_size=2, config=SandboxConfig(memory_mb=512, start_timeout_s=60))
    try:
        yield runner
    finally:
        runner.close()


@pytest.fixture(scope="session")
def teacher() -> TeacherModel:
    loc = PrototypeLocalizer.random(np.arange(10), n_classes=100, n_inputs=100, k=10, seed=11)
    x = random_rr(np.random.default_rng(3), 200, 100, 10)
    return TeacherModel(loc, ReplayBuffer.from_samples(x, loc.answer(x, "label"), 3))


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
