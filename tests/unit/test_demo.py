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


@pytest.mark.parametrize("argv, message", [
    (["--questioner", "entrpy"], r"unknown questioner 'entrpy'.*entropy, lookalike.*did you mean 'entropy'\?"),
    (["--T", "0"], r"--T must be >= 1 \(got 0\)"),
    (["--teachers", "0"], r"--teachers must be >= 1"),
    (["--kd-epochs", "-1"], r"--kd-epochs must be >= 1"),
])
def test_bad_flags_fail_before_any_work(argv, message, prepared, tmp_path, capsys):
    """`owdl demo --questioner entrpy` used to fail after 67 s of building and training."""
    import re

    work = tmp_path / "d"
    rc = main(["demo", "--world", "tiny", "--workdir", str(work), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and re.search(message, err), err
    assert prepared == [] and not work.exists()


def test_an_unknown_codec_is_refused_by_the_parser(prepared, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--codec", "zip", "--workdir", str(tmp_path / "d")])
    assert exc.value.code == 2 and "choose from 'plain', 'compact', 'compact8'" in capsys.readouterr().err
    assert prepared == []


def test_the_codec_choices_are_the_codecs():
    from owdl_mesh.transfer.samples import CODECS

    assert set(demo.CODEC_CHOICES) == set(CODECS)


def test_help_shows_defaults_choices_and_every_flag(capsys):
    from owdl_mesh.transfer.questioner import builtin_questioners

    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in builtin_questioners():
        assert name in text
    for flag, default in (("--questioner", "lookalike"), ("--T", "10"), ("--teachers", "3"),
                          ("--seed", "0"), ("--questions", "2000"), ("--world", "quick"),
                          ("--codec", "plain"), ("--workdir", "runs/demo")):
        section = text.split(f" {flag} ", 1)[1]
        assert f"(default: {default})" in section.split(" --", 1)[0] or \
            f"(default: {default})" in section[:400], (flag, section[:300])
