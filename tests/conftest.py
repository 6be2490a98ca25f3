"""Project-wide test configuration. Tier-specific fixtures live in each tier's conftest."""

from __future__ import annotations

import os

import pytest

# Tests never touch the user's cache, whatever $OWDL_CACHE says: worlds the tests build go
# under the repository's ignored .owdl-cache/tests (shared by test runs, rebuilt when a
# preset changes). A test that wants another cache passes cache_dir or sets the variable
# for its own subprocess. tests/unit/test_test_cache.py checks this.
TEST_CACHE = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".owdl-cache", "tests"))
os.environ["OWDL_CACHE"] = TEST_CACHE


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module's tests: tiny nets on a shared 2-core box only
    spin their threads against each other."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def teacher():
    """The teacher the sandbox's tests and the attack suite run questioners against: a
    prototype localizer of places 0–9 (100 classes, 100 inputs) with a replay buffer of 3
    real samples per class. A module that needs another defines its own ``teacher``."""
    import numpy as np

    from owdl_mesh.localizers.base import ReplayBuffer
    from owdl_mesh.localizers.prototype import PrototypeLocalizer
    from owdl_mesh.perception.rrf import random_rr
    from owdl_mesh.transfer.record import TeacherModel

    loc = PrototypeLocalizer.random(np.arange(10), n_classes=100, n_inputs=100, k=10, seed=11)
    x = random_rr(np.random.default_rng(3), 200, 100, 10)
    return TeacherModel(loc, ReplayBuffer.from_samples(x, loc.answer(x, "label"), 3))


@pytest.fixture(scope="module")
def runner():
    """A sandbox runner with one warm child, shared by a module's tests (each transfer still
    gets a fresh child)."""
    from owdl_mesh.sandbox import SandboxRunner

    r = SandboxRunner(pool_size=1)
    try:
        yield r
    finally:
        r.close()
