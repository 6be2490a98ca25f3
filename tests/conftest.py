"""Project-wide test configuration. Tier-specific fixtures live in each tier's conftest."""

from __future__ import annotations

import os

# Tests never touch the user's cache: each run gets its own unless a test sets one.
os.environ.setdefault("OWDL_CACHE", os.path.join(os.path.dirname(__file__), "..", ".owdl-cache", "tests"))
