"""What every mesh command shares: its common flags, its log line, its Zenoh session, and
waiting for teachers.

Long-running peers print one JSON ``{"event": "ready", …}`` line on stdout once they serve
(scripts wait for it), log to stderr (:func:`say`), and shut down cleanly on SIGINT/SIGTERM
(:func:`stop_event`).
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from owdl_mesh.errors import ConfigError

__all__ = ["DEFAULT_FLEET", "common_arguments", "ops_arguments", "retries_argument",
           "retry_policy", "say", "metrics_server", "stop_event", "leaves_no_empty_ledger",
           "wait_for_teachers", "open_cli_session", "close_session", "zenoh_message", "ready"]

DEFAULT_FLEET = "default"


def common_arguments(p: argparse.ArgumentParser) -> None:
    """``--robot``, ``--fleet``, ``--ledger`` and ``--format``: every peer's own flags."""
    p.add_argument("--robot", required=True, help="this robot's id (a key chunk)")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet namespace (owdl/<fleet>/…)")
    p.add_argument("--ledger", help="ledger file (default: <robot>.ledger.db in the cwd)")
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")


def ops_arguments(p: argparse.ArgumentParser, *, per_requester: bool = False) -> None:
    """``--metrics`` and ``--log-format``: what an operator watches a long-running peer by."""
    p.add_argument("--metrics", metavar="HOST:PORT",
                   help="serve Prometheus metrics on http://HOST:PORT/metrics (port 0: a free one, "
                        "named in the ready line; docs/deployment.md, Watching a fleet)")
    if per_requester:
        p.add_argument("--metrics-per-requester", action="store_true",
                       help="also label served transfers by requester id (unbounded: only for a "
                            "fleet of few, known students)")
    p.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="stderr lines for people (text) or one JSON object per event (json)")


def retries_argument(p: argparse.ArgumentParser) -> None:
    """``--retries``: how often a buyer comes back to a teacher that could not take it."""
    p.add_argument("--retries", type=int, default=3,
                   help="retries of a transfer the teacher could not take (busy, unreachable, "
                        "timed out), with doubling waits from 0.5 s and jitter (default 3; 0: none)")


def retry_policy(args: argparse.Namespace) -> Any:
    """The :class:`~owdl_mesh.service.client.RetryPolicy` of ``--retries``."""
    from owdl_mesh.service.client import RetryPolicy

    if args.retries < 0:
        raise ConfigError(f"--retries must be >= 0 (got {args.retries})")
    return RetryPolicy(attempts=args.retries + 1)


def say(msg: str, event: str = "log", **fields: Any) -> None:
    """One line of a mesh command on stderr (text or JSON, as ``--log-format`` says)."""
    # what peers log carries remote text (teacher ids, refusal messages): never raw to a tty
    # (cli_log escapes it in text, json.dumps in json)
    from owdl_mesh.cli.logs import cli_log

    cli_log(msg, event=event, **fields)


def metrics_server(args: argparse.Namespace, registry: Any) -> Any:
    """The ``--metrics`` endpoint of ``registry`` (``None`` without the flag)."""
    if not getattr(args, "metrics", None):
        return None
    from owdl_mesh.mesh.metrics import serve_metrics

    server = serve_metrics(registry, args.metrics)
    say(f"owdl: metrics on http://{server.address}/metrics", event="metrics", op=server.address)
    return server


def stop_event() -> threading.Event:
    """An event SIGINT and SIGTERM set: a long-running peer waits on it."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def leaves_no_empty_ledger(cmd: Callable[[argparse.Namespace], int], *,
                           default: bool = True) -> Callable[[argparse.Namespace], int]:
    """A command that fails before it recorded anything leaves no ledger file behind.

    Wraps a command handler whose ledger is ``--ledger`` (or, with ``default``,
    ``<robot>.ledger.db``: every command that buys keeps the buyer's ledger, so an audit of
    the teacher's against it agrees). When the handler
    raises (a port in use, an unreachable teacher, a bad flag found late, Ctrl-C), its
    ledger file did not exist before it started and it holds no row, the file (with its
    ``-wal``/``-shm``) is removed. A ledger with rows, or one that was there already, is
    always kept: it is evidence.
    """
    @functools.wraps(cmd)
    def run(args: argparse.Namespace) -> int:
        path = args.ledger or (f"{args.robot}.ledger.db" if default else None)
        fresh = path is not None and not Path(path).exists()
        try:
            return cmd(args)
        except BaseException:
            if fresh and path is not None and Path(path).is_file():
                _remove_if_empty(Path(path))
            raise

    return run


def _remove_if_empty(path: Path) -> None:
    from owdl_mesh.errors import OwdlError
    from owdl_mesh.ledger import Ledger

    try:
        led = Ledger(path, readonly=True)
        try:
            empty = not led.entries()
        finally:
            led.close()
    except OwdlError:
        return  # unreadable: not ours to judge, keep it
    if empty:
        for extra in ("", "-wal", "-shm"):
            Path(f"{path}{extra}").unlink(missing_ok=True)


def wait_for_teachers(disc: Any, fleet: str, wait: float, robots: list[str] | None = None,
                      count: int = 1) -> frozenset[str]:
    """Wait up to ``wait`` s for ``robots`` (or ``count`` robots) to be alive, saying so.

    It says at once what it waits for (whose liveliness token, in which fleet, how long,
    which flag changes it) and counts down on stderr while it waits (every 10 s, more often
    for short waits): a student pinned to a teacher that is not there used to be silent for
    the whole ``--wait``. Raises :class:`~owdl_mesh.errors.PeerUnavailable` at the end,
    naming what is missing, as :meth:`Discovery.wait_for` does.
    """
    from owdl_mesh.errors import PeerUnavailable

    what = (f"teacher{'s' if len(robots) > 1 else ''} {', '.join(robots)}" if robots
            else f"{count} teacher{'s' if count != 1 else ''}")
    say(f"owdl: waiting up to {wait:g} s for {what} in fleet {fleet!r} (their liveliness "
         f"tokens on owdl/{fleet}/*/alive; --wait sets how long)")
    deadline = time.monotonic() + wait
    step = min(10.0, max(1.0, wait / 3))
    while True:
        left = deadline - time.monotonic()
        try:
            return frozenset(disc.wait_for(robots or (), count=count, timeout=max(0.0, min(step, left))))
        except PeerUnavailable:
            left = deadline - time.monotonic()
            alive = sorted(disc.alive)
            if left <= 0.05:
                missing = sorted(set(robots) - set(alive)) if robots else f"{count - len(alive)} more"
                raise PeerUnavailable(f"no liveliness token from {missing} in fleet {fleet!r} "
                                      f"within {wait:g} s (alive: {alive})") from None
            say(f"owdl: still waiting for {what}: {left:.0f} s left (alive now: "
                 f"{', '.join(alive) or 'none'})")


def open_cli_session(options: Any) -> Any:
    """``open_session`` for a command's :class:`~owdl_mesh.mesh.ZenohOptions`, its failures
    said in one line.

    Zenoh's own message for a taken port quotes its Rust source paths; this says which
    endpoint and what to do (exit 2 through :func:`owdl_mesh.cli.main.main`).
    """
    from owdl_mesh.mesh import open_session

    try:
        return open_session(options)
    except ConfigError as exc:
        raise ConfigError(zenoh_message(str(exc))) from None


def close_session(session: Any) -> None:
    """Close a command's Zenoh session; a close that fails is a warning, not a traceback.

    Over a dead link whose lease has not lapsed, zenoh's ``close`` raises ``ZError: close
    operation timed out``; raised from a ``finally`` it replaced the command's own report
    (``owdl transfer`` exited 1 with a traceback instead of 2 with its error line and JSON).
    """
    try:
        session.close()
    except Exception as exc:  # zenoh raises its own ZError type
        say(f"owdl: warning: closing the zenoh session failed: {zenoh_message(str(exc))}")


_IN_USE = re.compile(r"bound to (?P<ep>[a-z]+/\S+?): \[.*?(?:Address already in use|os error 98)", re.S)
_RUST_PLACE = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def zenoh_message(text: str) -> str:
    """One readable line for a Zenoh session error (see :func:`open_cli_session`)."""
    m = _IN_USE.search(text)
    if m:
        return f"cannot listen on {m['ep']}: address already in use — pick another --listen (-l)"
    return " ".join(_RUST_PLACE.sub("", text).split())


def ready(**info: Any) -> None:
    """The one JSON ``ready`` line on stdout that scripts wait for."""
    print(json.dumps({"event": "ready", **info}), flush=True)
