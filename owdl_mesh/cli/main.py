"""Entry point of the ``owdl`` command.

Each subcommand lives in its own module of this package and exposes
``register(subparsers)``; the list below is explicit (no registration by import side effect).
Subcommand handlers take the parsed arguments and return an exit code. Heavy imports
(torch, zenoh) happen inside handlers so ``owdl --help`` stays fast.

Errors: any :class:`owdl_mesh.errors.OwdlError` becomes one line on stderr,
``owdl: error [<code>]: <message>``, and exit code 2. Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from typing import Any

from owdl_mesh import __version__
from owdl_mesh.errors import OwdlError

COMMAND_MODULES: tuple[str, ...] = (
    "owdl_mesh.cli.world",
    "owdl_mesh.cli.experiment",
    "owdl_mesh.cli.questioner",
    "owdl_mesh.cli.model",
    "owdl_mesh.cli.mesh",
    "owdl_mesh.cli.fleet",
    "owdl_mesh.cli.localize",
    "owdl_mesh.cli.audit",
    "owdl_mesh.cli.demo",
)


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows each option's default, unless its text already says it.

    ``None`` and ``False`` defaults (options that are off unless given) say nothing: their
    help says what happens without them.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        off = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if (action.option_strings and not off
                and "default" not in text.lower() and not isinstance(action, argparse._VersionAction)):
            text += " (default: %(default)s)"
        return text


class OwdlParser(argparse.ArgumentParser):
    """The ``owdl`` parser and every subcommand's: :class:`HelpFormatter` throughout.

    ``add_subparsers`` makes sub-parsers of the parent's class, so every level gets it.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = OwdlParser(
        prog="owdl",
        description="Teach robots unfamiliar places through other robots "
        "(data-free teacher-to-student knowledge transfer over Zenoh).",
    )
    parser.add_argument("--version", action="version", version=f"owdl_mesh {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = importlib.import_module(name)
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(func(args) or 0)
    except OwdlError as exc:
        from owdl_mesh.cli.logs import cli_log

        # may quote a stranger: escaped in text, encoded in --log-format json
        cli_log(f"owdl: error [{exc.code}]: {exc}", event="error", level=logging.ERROR, code=exc.code)
        return 2
    except KeyboardInterrupt:
        print("owdl: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`owdl audit … | head`): not our error. Point stdout at
        # /dev/null so the interpreter's final flush does not raise again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
