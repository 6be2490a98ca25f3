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
import os
import sys
from collections.abc import Sequence

from owdl_mesh import __version__
from owdl_mesh.cli.safe_text import printable
from owdl_mesh.errors import OwdlError

COMMAND_MODULES: tuple[str, ...] = (
    "owdl_mesh.cli.world",
    "owdl_mesh.cli.experiment",
    "owdl_mesh.cli.questioner",
    "owdl_mesh.cli.model",
    "owdl_mesh.cli.mesh",
    "owdl_mesh.cli.audit",
    "owdl_mesh.cli.demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
        print(f"owdl: error [{exc.code}]: {printable(exc)}", file=sys.stderr)  # may quote a stranger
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
