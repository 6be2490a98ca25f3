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
