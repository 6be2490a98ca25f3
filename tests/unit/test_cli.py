"""The `owdl` entry point: subcommands listed, each with --help, errors as one line."""

from __future__ import annotations

import subprocess
import sys

import pytest

from owdl_mesh.cli.main import build_parser, main
from owdl_mesh.errors import ConfigError

SUBCOMMANDS = ["world", "experiment", "questioner", "model", "peer", "router", "peers", "transfer",
               "audit", "demo"]


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert f"    {name}" in out


@pytest.mark.parametrize("argv", [[n] for n in SUBCOMMANDS if n not in ("world", "peer", "questioner", "model")]
                         + [["world", "build"], ["world", "info"], ["model", "train"], ["model", "info"],
                            ["peer", "teacher"],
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


def test_student_views_file_is_checked_before_any_work(tmp_path):
    import numpy as np

    from owdl_mesh.cli.model import load_views

    good = tmp_path / "v.npz"
    np.savez(good, x=np.zeros((4, 100), np.float32), cls=np.arange(4))
    x, c = load_views(str(good), 100)
    assert x.shape == (4, 100) and c.dtype == np.int64
    bad_shape = tmp_path / "b.npz"
    np.savez(bad_shape, x=np.zeros((4, 50), np.float32), cls=np.arange(4))
    no_cls = tmp_path / "n.npz"
    np.savez(no_cls, x=np.zeros((4, 100), np.float32))
    nan = tmp_path / "nan.npz"
    np.savez(nan, x=np.full((2, 100), np.nan, np.float32), cls=np.arange(2))
    for path, msg in ((tmp_path / "missing.npz", "does not exist"), (bad_shape, r"\(n, 100\)"),
                      (no_cls, "needs arrays"), (nan, "finite")):
        with pytest.raises(ConfigError, match=msg):
            load_views(str(path), 100)


def test_transfer_errors_from_a_teacher_are_printed_with_escapes(capsys):
    """Issue 12.9: a refusal message is remote text; printed raw it can drive the terminal."""
    from owdl_mesh.cli import peering

    peering.say("teacher t1: refused \x1b[2J\x1b]52;c;ZXZpbA==\x07 done")
    err = capsys.readouterr().err
    assert "\x1b" not in err and "\\x1b[2J" in err and "\\x07" in err


def _options(parser, path=()):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, (*path, name))
        elif action.dest != "help":
            yield " ".join(path), action


def test_every_option_of_every_command_has_help_and_shows_its_default():
    """The help sweep (issue 13): no bare flags; a default is shown unless the text says it."""
    import argparse

    from owdl_mesh.cli.main import HelpFormatter

    missing, no_default = [], []
    for path, action in _options(build_parser()):
        if path.startswith("audit"):  # owned elsewhere; its help is checked by its own tests
            continue
        name = action.option_strings[-1] if action.option_strings else action.dest
        if not action.help:
            missing.append(f"{path} {name}")
        elif (action.option_strings and action.default is not None and action.default is not False
              and action.default != argparse.SUPPRESS):
            shown = HelpFormatter("owdl")._get_help_string(action) or ""
            if "default" not in shown.lower():
                no_default.append(f"{path} {name}")
    assert not missing, missing
    assert not no_default, no_default


def test_a_session_that_fails_to_close_is_a_warning_not_a_traceback(capsys):
    """Over a dead link zenoh's close raises 'close operation timed out'; raised from a
    command's `finally` it replaced the command's own report (owdl transfer: exit 1)."""
    from owdl_mesh.cli.peering import close_session

    class DeadLink:
        def close(self):
            raise RuntimeError("close operation timed out at /root/.cargo/x/src/session.rs:12.")

    close_session(DeadLink())
    err = capsys.readouterr().err
    assert err.strip() == "owdl: warning: closing the zenoh session failed: close operation timed out"
