"""``owdl demo`` fails closed: no sandbox means an error, never foreign code in-process."""

from __future__ import annotations

import sys

import pytest

from owdl_mesh.cli import demo
from owdl_mesh.cli.main import main


class _Stop(Exception):
    """Raised by the stand-in for the demo's first expensive step."""


@pytest.fixture
def no_sandbox(monkeypatch):
    # None in sys.modules makes `import owdl_mesh.sandbox.runner` raise ImportError, which is
    # what a build without the sandboxed runner (or a broken one) looks like to the demo
    monkeypatch.setitem(sys.modules, "owdl_mesh.sandbox.runner", None)


@pytest.fixture
def prepared(monkeypatch):
    calls = []

    def fake_prepare(args, work):
        calls.append(work)
        raise _Stop

    monkeypatch.setattr(demo, "prepare", fake_prepare)
    return calls


def test_demo_refuses_to_run_without_the_sandbox(no_sandbox, prepared, tmp_path, capsys):
    work = tmp_path / "d"
    rc = main(["demo", "--world", "tiny", "--workdir", str(work)])
    err = capsys.readouterr().err
    assert rc != 0
    assert "[sandbox.unavailable]" in err and "SandboxRunner" in err and "--unsandboxed" in err
    assert prepared == [] and not work.exists()  # nothing trained, nothing written


def test_unsandboxed_is_the_only_way_past_a_missing_sandbox(no_sandbox, prepared, tmp_path):
    with pytest.raises(_Stop):
        main(["demo", "--world", "tiny", "--workdir", str(tmp_path / "d"), "--unsandboxed"])
    assert len(prepared) == 1
