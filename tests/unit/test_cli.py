"""The `owdl` entry point: subcommands listed, each with --help, errors as one line."""

from __future__ import annotations

import subprocess
import sys

import pytest

from owdl_mesh.cli.main import build_parser, main

SUBCOMMANDS = ["world", "experiment", "questioner", "peer", "router", "peers", "transfer",
               "audit", "demo"]


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert f"    {name}" in out


@pytest.mark.parametrize("argv", [[n] for n in SUBCOMMANDS if n not in ("world", "peer", "questioner")]
                         + [["world", "build"], ["world", "info"], ["peer", "teacher"],
                            ["peer", "student"], ["questioner", "check"], ["questioner", "list"]])
def test_every_subcommand_has_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*argv, "--help"])
    assert exc.value.code == 0
    assert "usage: owdl" in capsys.readouterr().out


def test_no_subcommand_prints_usage_and_fails(capsys):
    assert main([]) == 2
    assert "usage: owdl" in capsys.readouterr().err


def test_an_owdl_error_is_one_line_with_its_code_and_exit_2(tmp_path, capsys):
    missing = tmp_path / "nope.py"
    assert main(["questioner", "check", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("owdl: error [questioner.load]: ")
    assert "does not exist" in err[0]


def test_a_closed_pipe_is_not_a_traceback():
    # `owdl --help | head -1` style: the reader leaves before the writer is done.
    proc = subprocess.Popen([sys.executable, "-m", "owdl_mesh.cli.main", "questioner", "list"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode()
    assert b"Traceback" not in err
