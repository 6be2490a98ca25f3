"""``owdl world info`` says what the cache holds and which preset each world is (issue 13).

Right after ``owdl demo`` (which builds ``quick``) it used to fail with "world … is not built
yet", looking at the default preset, naming no preset; its advice built another world.
"""

from __future__ import annotations

import json

import pytest

from owdl_mesh.cli.main import main
from owdl_mesh.world import WorldConfig, tiny_world


@pytest.fixture
def cache(tmp_path):
    """A cache holding only the tiny world (linked from the tests' own cache)."""
    world = tiny_world()
    root = tmp_path / "cache"
    root.mkdir()
    (root / world.path.name).symlink_to(world.path, target_is_directory=True)
    (root / ".world-x.tmp-1-2").mkdir()  # a build in progress is not listed
    return root


def test_info_without_a_selection_lists_the_cache_with_presets(cache, capsys):
    assert main(["world", "info", "--cache-dir", str(cache)]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith("tiny")]
    assert len(rows) == 1 and rows[0][1] == "16" and rows[0][-1] == WorldConfig.tiny().cache_key()
    assert str(cache) in out and "owdl world info --preset tiny" in out
    assert ".tmp" not in out


def test_info_lists_in_json(cache, capsys):
    assert main(["world", "info", "--cache-dir", str(cache), "--format", "json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [(w["preset"], w["n_classes"]) for w in doc["worlds"]] == [("tiny", 16)]


def test_a_world_not_built_names_its_preset_the_command_and_what_is_cached(cache, capsys):
    assert main(["world", "info", "--preset", "quick", "--cache-dir", str(cache)]) == 2
    err = capsys.readouterr().err
    assert f"world {WorldConfig.quick().cache_key()} (preset 'quick') is not built yet in {cache}" in err
    assert f"`owdl world build --preset quick --cache-dir {cache}`" in err
    assert "cached: tiny" in err


def test_info_of_a_world_says_its_preset(cache, capsys):
    assert main(["world", "info", "--preset", "tiny", "--cache-dir", str(cache)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "preset tiny, key " + WorldConfig.tiny().cache_key() in first


def test_an_empty_cache_says_how_to_build(tmp_path, capsys):
    assert main(["world", "info", "--cache-dir", str(tmp_path / "none")]) == 0
    assert "owdl world build --preset quick" in capsys.readouterr().out


def test_export_writes_a_sessions_views_as_the_students_test_file(cache, tmp_path, capsys):
    """Every student said "give --test FILE.npz" and no command made one (issue 25)."""
    import numpy as np

    from owdl_mesh.cli.model import load_views

    out = tmp_path / "eval" / "test.npz"
    assert main(["world", "export", "--preset", "tiny", "--cache-dir", str(cache), "--session", "test",
                 "--classes", "3,1,2", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    world = tiny_world()
    want = world.features(world.test_session).of_classes(np.asarray([1, 2, 3]))
    x, cls = load_views(str(out), world.features(world.test_session).x.shape[1])  # the --test format
    assert np.array_equal(x, want.x) and np.array_equal(cls, want.cls)
    assert f"of session {world.test_session}" in said and f"--test {out}" in said
    assert main(["world", "export", "--preset", "tiny", "--cache-dir", str(cache), "--out",
                 str(tmp_path / "all.npz"), "--format", "json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["classes"] == list(range(16)) and doc["session"] == world.test_session
    assert main(["world", "export", "--preset", "tiny", "--cache-dir", str(cache), "--classes", "1,99",
                 "--out", str(tmp_path / "x.npz")]) == 2
    assert "has no views of class(es) [99]" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_the_readme_says_where_the_world_cache_goes_and_how_to_move_it(monkeypatch):
    """The quick start built a 40 MB world somewhere it did not name (issue 25)."""
    from pathlib import Path

    from owdl_mesh.world.cache import default_cache_dir

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    quick_start = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    monkeypatch.delenv("OWDL_CACHE")
    default = "~/" + str(default_cache_dir().relative_to(Path.home())) + "/"
    assert f"`{default}`" in quick_start
    monkeypatch.setenv("OWDL_CACHE", "/data/owdl")
    assert default_cache_dir() == Path("/data/owdl") and "`OWDL_CACHE=/data/owdl" in quick_start
