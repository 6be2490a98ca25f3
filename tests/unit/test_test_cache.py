"""The tests build worlds in their own cache, never in the user's ($OWDL_CACHE or ~/.cache)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_world_cache_is_the_tests_own():
    from owdl_mesh.world import default_cache_dir

    assert default_cache_dir().resolve() == (ROOT / ".owdl-cache" / "tests").resolve()


def test_a_users_cache_setting_does_not_leak_into_the_tests(tmp_path):
    """Run the check above in a fresh pytest whose user has OWDL_CACHE and HOME elsewhere."""
    user_cache, home = tmp_path / "user-cache", tmp_path / "home"
    env = {**os.environ, "OWDL_CACHE": str(user_cache), "HOME": str(home)}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        f"{__file__}::test_the_world_cache_is_the_tests_own"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert not user_cache.exists() and not (home / ".cache").exists()
