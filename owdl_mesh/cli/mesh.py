"""``owdl peer teacher|student``, ``owdl router``, ``owdl peers``, ``owdl transfer``: the mesh verbs.

All take Zenoh's own session flags (``-m -e -l -c --cfg --no-multicast-scouting``, see
:mod:`owdl_mesh.mesh.config`). Long-running peers print one JSON ``{"event": "ready", …}``
line on stdout once they serve (scripts wait for it), log to stderr, and shut down cleanly
on SIGINT/SIGTERM (token withdrawn, queued requests answered busy, session closed).
"""

from __future__ import annotations

import argparse
import functools
import json
import random
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from owdl_mesh.cli.questioner import load_named
from owdl_mesh.cli.safe_text import printable
from owdl_mesh.errors import ConfigError

DEFAULT_FLEET = "default"


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``peer``, ``router``, ``peers`` and ``transfer`` to ``sub``."""
    from owdl_mesh.mesh.config import add_zenoh_arguments

    peer = sub.add_parser("peer", help="run a robot as a mesh peer (teacher or student)")
    roles = peer.add_subparsers(dest="role", metavar="ROLE")

    t = roles.add_parser("teacher", help="serve a localizer: card, localize and transfer endpoints")
    _common(t)
    t.add_argument("--model", required=True,
                   help="model file (owdl MLP), or prototype:SEED:C1,C2,… for a small numpy teacher")
    t.add_argument("--replay-per-class", type=int, default=0,
                   help="offer R real replay samples per class (needs --replay-data)")
    t.add_argument("--replay-data", help=".npz with x (n, N) float32 and cls (n,) for replay")
    t.add_argument("--max-questions", type=int, default=20_000, help="cap T′ per transfer")
    t.add_argument("--max-per-class", type=int, default=50, help="cap T per class per transfer")
    t.add_argument("--max-total", type=int, default=2_000, help="cap on samples per transfer")
    t.add_argument("--max-reply-bytes", type=int, default=16 * 1024 * 1024, help="cap on a reply's bytes")
    t.add_argument("--wall-time", type=float, default=120.0, help="seconds per transfer")
    t.add_argument("--think-time", type=float, default=60.0, help="questioner CPU seconds")
    t.add_argument("--memory-mb", type=int, default=1024, help="memory cap of a questioner's sandbox, MiB")
    t.add_argument("--hide-classes", action="store_true",
                   help="do not advertise classes-in-charge on the card")
    t.add_argument("--lie", metavar="MODE[:IDS]", default=None,
                   help="rehearse a lying teacher (docs/security.md, 'A lying teacher'): answer "
                        "as shuffle, noise, partial, or poison:IDS / adaptive:IDS (relabel as "
                        "places IDS, e.g. poison:3,7); for testing students' trust checks only")
    t.add_argument("--policy", help="TOML file with a [policy] table (per-requester limits)")
    t.add_argument("--unsandboxed", action="store_true",
                   help="run questioners in this process (trusted code only; default: sandbox)")
    t.add_argument("--sandbox-pool", type=int, default=1, metavar="N",
                   help="sandbox children kept started, so a transfer skips the cold start")
    t.add_argument("--transfer-workers", type=int, default=2,
                   help="transfers served at once (each questioner in its own sandbox child)")
    t.add_argument("--receipt-window", type=float, default=60.0, metavar="SECONDS",
                   help="how long a sent reply waits for the student's delivery receipt before "
                   "the ledger records it abandoned (docs/protocol.md §4.6)")
    t.add_argument("--queue-size", type=int, default=16, metavar="N",
                   help="requests that wait for a worker, per op (at most 4 per student)")
    t.add_argument("--transfer-line", type=int, default=256, metavar="N",
                   help="students that can hold a place in line while the transfer queue is "
                   "full (served first-come when room frees up; 0: no line, whoever asks when "
                   "there is room gets it)")
    t.add_argument("--localize-workers", type=int, default=2, help="threads answering localize queries")
    _ops_arguments(t, per_requester=True)
    add_zenoh_arguments(t)
    t.set_defaults(func=leaves_no_empty_ledger(cmd_teacher))

    s = roles.add_parser("student", help="learn from teachers on the mesh (continual learning)")
    _common(s)
    s.add_argument("--model", required=True, help="the stage-0 student model file (owdl MLP)")
    s.add_argument("--teachers", help="comma-separated teacher ids to pin, met in this order "
                   "(default: the discovered teachers chosen by their cards: most classes new "
                   "to the student first, teachers that add none skipped)")
    s.add_argument("--exclude", help="comma-separated teacher ids never to meet")
    s.add_argument("--max-teachers", type=int, metavar="N", help="meet at most N teachers")
    s.add_argument("--discover", type=int, default=1, metavar="N",
                   help="without --teachers: wait for at least N teachers")
    s.add_argument("--questioner", default="lookalike,entropy,rr",
                   help="questioners in order of preference (comma-separated built-in names, "
                   "files or module:attr); each teacher gets the first its card can serve")
    s.add_argument("--max-per-class", type=int, default=10, help="T: samples per class")
    s.add_argument("--max-questions", type=int, default=10_000, help="T′: questions per transfer")
    s.add_argument("--codec", default="plain",
                   help="sample-set codecs in order of preference (comma-separated, e.g. "
                   "compact,plain); each teacher gets the first its card offers")
    s.add_argument("--test", help=".npz with x and cls to evaluate each stage on")
    s.add_argument("--views", help=".npz with x and cls: the student's own labelled views; they "
                                   "never leave the student, their view prior travels to questioners "
                                   "that declare a 'prior' parameter (lookalike)")
    s.add_argument("--checkpoints", help="also keep every stage's model as DIR/stage-<i>.pt")
    s.add_argument("--out", help="where the student's latest model is written after every stage "
                   "that learned (atomically; default <robot>.latest.pt); samples received "
                   "but not yet learned wait in OUT.inbox/, so a restart does not buy them again")
    s.add_argument("--no-save", action="store_true", help="keep nothing (no --out file)")
    s.add_argument("--serve", action="store_true",
                   help="after learning, serve the learned model as a teacher (same robot id, same "
                        "session; its card lists the learned classes and the model's lineage) until "
                        "SIGTERM/SIGINT: the next robot can learn from this one. With --follow: serve "
                        "from the start, and again (a new card) after every stage it learns")
    s.add_argument("--follow", action="store_true",
                   help="keep running: meet every teacher that appears later too (once per card), "
                        "resume from --out after a restart, stop on SIGTERM/SIGINT")
    s.add_argument("--epochs", type=int, default=None, help="distillation epochs (default: config)")
    s.add_argument("--hidden", type=int, default=None, help="student hidden width")
    s.add_argument("--timeout", type=float, default=30.0, help="seconds of slack per request")
    _retries_argument(s)
    s.add_argument("--wait", type=float, default=60.0, help="seconds to wait for teachers")
    _ops_arguments(s, per_requester=True)
    add_zenoh_arguments(s)
    s.set_defaults(func=leaves_no_empty_ledger(cmd_student))

    r = sub.add_parser("router", help="run a Zenoh router (a Python session in router mode)")
    r.add_argument("--robot", default="router", help="this router's name in its logs and metrics")
    r.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet named in its logs and metrics")
    _ops_arguments(r)
    add_zenoh_arguments(r)
    r.set_defaults(func=cmd_router)

    p = sub.add_parser("peers", help="list the teachers alive in a fleet and their cards")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet namespace (owdl/<fleet>/…)")
    p.add_argument("--robot", default="owdl-cli", help="requester id for the card queries")
    p.add_argument("--timeout", type=float, default=3.0,
                   help="seconds to wait for liveliness tokens and cards (default 3)")
    p.add_argument("--format", choices=("text", "json", "prometheus-sd"), default="text",
                   help="text for people, json for scripts, prometheus-sd: a Prometheus file_sd "
                        "targets list of the teachers that announce --metrics")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_peers)

    x = sub.add_parser("transfer", help="run one transfer from a teacher and save the samples")
    x.add_argument("--from", dest="teacher", required=True, metavar="ROBOT", help="the teacher's robot id")
    x.add_argument("--questioner", required=True, metavar="NAME|FILE",
                   help="built-in name (`owdl questioner list`), file, module:attr or entry point")
    x.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet namespace (owdl/<fleet>/…)")
    x.add_argument("--robot", default="owdl-cli", help="this (requesting) robot's id")
    x.add_argument("--kind", default=None, help="answer kind (default: best both support)")
    x.add_argument("--max-per-class", type=int, default=10, help="T: samples per class")
    x.add_argument("--max-questions", type=int, default=10_000, help="T′: questions asked")
    x.add_argument("--max-total", type=int, default=1_000, help="cap on samples in all")
    x.add_argument("--replay-per-class", type=int, default=0,
                   help="R: the teacher's real replay samples per class (where its card offers replay)")
    x.add_argument("--seed", type=int, default=0, help="seed of the questioner's rng")
    x.add_argument("--param", action="append", metavar="NAME=VALUE", help="questioner parameter")
    x.add_argument("--codec", default="plain", help="sample-set codec of the reply (plain, compact, compact8)")
    x.add_argument("--out", help="write the sample set here (owdl sample-set bytes)")
    x.add_argument("--ledger", help="the buyer's ledger this transfer is appended to (SQLite; "
                   "default: <robot>.ledger.db in the cwd, as for owdl peer student)")
    x.add_argument("--timeout", type=float, default=30.0,
                   help="seconds the transfer may take end to end beyond its wall-time budget (default 30)")
    x.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the teacher")
    _retries_argument(x)
    x.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    add_zenoh_arguments(x)
    x.set_defaults(func=leaves_no_empty_ledger(cmd_transfer))


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="this robot's id (a key chunk)")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet namespace (owdl/<fleet>/…)")
    p.add_argument("--ledger", help="ledger file (default: <robot>.ledger.db in the cwd)")
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")


def _ops_arguments(p: argparse.ArgumentParser, *, per_requester: bool = False) -> None:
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


def _log(msg: str, event: str = "log", **fields: Any) -> None:
    # what peers log carries remote text (teacher ids, refusal messages): never raw to a tty
    # (cli_log escapes it in text, json.dumps in json)
    from owdl_mesh.cli.logs import cli_log

    cli_log(msg, event=event, **fields)


def _metrics_server(args: argparse.Namespace, registry: Any) -> Any:
    """The ``--metrics`` endpoint of ``registry`` (``None`` without the flag)."""
    if not getattr(args, "metrics", None):
        return None
    from owdl_mesh.mesh.metrics import serve_metrics

    server = serve_metrics(registry, args.metrics)
    _log(f"owdl: metrics on http://{server.address}/metrics", event="metrics", op=server.address)
    return server


def _stop_event() -> threading.Event:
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
    _log(f"owdl: waiting up to {wait:g} s for {what} in fleet {fleet!r} (their liveliness "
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
            _log(f"owdl: still waiting for {what}: {left:.0f} s left (alive now: "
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
        _log(f"owdl: warning: closing the zenoh session failed: {zenoh_message(str(exc))}")


_IN_USE = re.compile(r"bound to (?P<ep>[a-z]+/\S+?): \[.*?(?:Address already in use|os error 98)", re.S)
_RUST_PLACE = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def zenoh_message(text: str) -> str:
    """One readable line for a Zenoh session error (see :func:`open_cli_session`)."""
    m = _IN_USE.search(text)
    if m:
        return f"cannot listen on {m['ep']}: address already in use — pick another --listen (-l)"
    return " ".join(_RUST_PLACE.sub("", text).split())


def _ready(**info: Any) -> None:
    print(json.dumps({"event": "ready", **info}), flush=True)


# -- teacher ----------------------------------------------------------------------------

def _load_model(spec: str) -> tuple[Any, tuple[int, ...] | None]:
    """(localizer, classes-in-charge) from a model file or a ``prototype:SEED:CLASSES`` spec."""
    if spec.startswith("prototype:"):
        import numpy as np

        from owdl_mesh.localizers import PrototypeLocalizer

        try:
            _, seed, classes = spec.split(":", 2)
            cl = tuple(int(c) for c in classes.split(",") if c)
            loc = PrototypeLocalizer.random(np.asarray(cl), n_classes=100, seed=int(seed))
        except ValueError:
            raise ConfigError(f"--model prototype spec is prototype:SEED:C1,C2,… (got {spec!r})") from None
        return loc, cl
    from owdl_mesh.localizers.mlp import MLPLocalizer

    if not Path(spec).is_file():
        raise ConfigError(f"model file {spec!r} does not exist")
    mlp = MLPLocalizer.load(spec)
    return mlp, tuple(mlp.meta.classes) or None


def _lying(loc: Any, classes: tuple[int, ...] | None, spec: str) -> Any:
    """``loc`` wrapped as ``--lie MODE[:IDS]`` says (:class:`~owdl_mesh.localizers.liar.LyingLocalizer`)."""
    from owdl_mesh.localizers.liar import LIE_MODES, LyingLocalizer

    mode, _, ids = spec.partition(":")
    if mode not in LIE_MODES:
        raise ConfigError(f"--lie mode must be one of {', '.join(LIE_MODES)} (got {mode!r})")
    try:
        targets = [int(c) for c in ids.split(",") if c.strip()]
    except ValueError:
        raise ConfigError(f"--lie {mode}:IDS takes comma-separated place ids (got {ids!r})") from None
    if mode in ("poison", "adaptive") and not targets:
        raise ConfigError(f"--lie {mode} needs the places to relabel as: --lie {mode}:3,7")
    return LyingLocalizer(loc, mode, classes=classes or (), targets=targets, honest_on=targets)


def _runner(unsandboxed: bool, pool_size: int = 0, memory_mb: int | None = None) -> Any:
    if unsandboxed:
        from owdl_mesh.transfer.runner import InProcessRunner

        _log("owdl: warning: questioners run unsandboxed in this process (--unsandboxed)")
        return InProcessRunner()
    try:
        from owdl_mesh.sandbox import SandboxRunner
    except ImportError:
        raise ConfigError("the sandboxed runner is not available in this build; pass "
                          "--unsandboxed to run questioners in-process (trusted code only)") from None
    if memory_mb is None:
        return SandboxRunner(pool_size=pool_size)
    from owdl_mesh.sandbox import SandboxConfig

    # warm children lock down at the teacher's memory cap: a grant below it gets a cold child
    return SandboxRunner(pool_size=pool_size, config=SandboxConfig(memory_mb=memory_mb))


def cmd_teacher(args: argparse.Namespace) -> int:
    from owdl_mesh.cli.logs import configure
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.mesh import BudgetPolicy, TeacherPeer, ZenohOptions, load_policy
    from owdl_mesh.mesh.teacher import tune_heap
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.record import TeacherModel

    configure(args.log_format, robot=args.robot, fleet=args.fleet)
    loc, classes = _load_model(args.model)
    if args.lie:
        loc = _lying(loc, classes, args.lie)
        _log(f"owdl: warning: teacher {args.robot} LIES ({args.lie}): a rehearsal of a broken "
             f"robot (--lie)")
    replay = None
    if args.replay_per_class:
        if not args.replay_data:
            raise ConfigError("--replay-per-class needs --replay-data FILE.npz")
        import numpy as np

        from owdl_mesh.localizers import ReplayBuffer

        with np.load(args.replay_data) as z:
            replay = ReplayBuffer.from_samples(z["x"], z["cls"], args.replay_per_class)
    caps = Budget(max_questions=args.max_questions, max_per_class=args.max_per_class,
                  max_total=args.max_total, max_replay_per_class=args.replay_per_class,
                  max_reply_bytes=args.max_reply_bytes, kind=sorted(loc.kinds, key=_rich)[0],
                  wall_time_s=args.wall_time, think_time_s=args.think_time, memory_mb=args.memory_mb)
    policy = BudgetPolicy(load_policy(args.policy) if args.policy else None)
    tune_heap()  # a long-serving process: keep freed big buffers from piling up (issue 12)
    runner = _runner(args.unsandboxed, args.sandbox_pool, memory_mb=args.memory_mb)
    stop = _stop_event()
    ledger = Ledger(args.ledger or f"{args.robot}.ledger.db")
    metrics = None
    if args.metrics:
        from owdl_mesh.mesh.metrics import TeacherMetrics

        metrics = TeacherMetrics(robot=args.robot, fleet=args.fleet,
                                 per_requester=args.metrics_per_requester)
    server = None
    session = open_cli_session(ZenohOptions.from_args(args))
    try:
        if metrics is not None:
            server = _metrics_server(args, metrics.registry)
        peer = TeacherPeer(session, fleet=args.fleet, robot_id=args.robot,
                           model=TeacherModel(loc, replay), caps=caps, runner=runner,
                           classes=None if args.hide_classes else classes, middlewares=[policy],
                           ledger=ledger, transfer_workers=args.transfer_workers,
                           localize_workers=args.localize_workers,
                           receipt_window_s=args.receipt_window,
                           transfer_line=args.transfer_line, queue_size=args.queue_size,
                           observer=metrics,
                           metrics_address=None if server is None else server.address)
        if metrics is not None:
            metrics.watch(peer)
        with peer:
            _ready(role="teacher", robot=args.robot, fleet=args.fleet, zid=str(session.info.zid()),
                   kinds=list(peer.card.kinds), layers=list(getattr(runner, "layers", ())),
                   **({"metrics": server.address} if server is not None else {}))
            _log(f"owdl: teacher {args.robot} serving owdl/{args.fleet}/{args.robot}/* "
                 f"(Ctrl-C to stop)", event="serving")
            stop.wait()
            _log(f"owdl: teacher {args.robot} stopping ({peer.stats})", event="stopping")
    finally:
        if server is not None:
            server.close()
        close_session(session)
        ledger.close()
        close = getattr(runner, "close", None)
        if close is not None:
            close()
    return 0


def _rich(kind: str) -> int:
    from owdl_mesh.transfer.budget import KIND_RICHNESS

    return -KIND_RICHNESS[kind]


# -- student ----------------------------------------------------------------------------

#: This student process's own order of equal teachers, drawn once from the OS's entropy:
#: students alike in everything else spread over equal teachers (issue 20).
_TIE_BREAK = random.Random()


def _choose(session: Any, args: argparse.Namespace, alive: list[str], known: Any,
            candidates: list[Any]) -> list[str]:
    """The discovered teachers to meet, in order, chosen by their cards; each verdict logged."""
    from owdl_mesh.errors import OwdlError
    from owdl_mesh.learning.choice import choose_teachers
    from owdl_mesh.mesh import ZenohTeacher

    cards, loads = [], {}
    for t in alive:
        try:
            link = ZenohTeacher(session, args.fleet, t, requester=args.robot, timeout=args.timeout)
            cards.append(link.card())
            loads[t] = link.load
        except OwdlError as exc:
            _log(f"owdl: {t}: skipped, no card [{exc.code}] {exc}", code=exc.code, teacher=t)
    choices = choose_teachers(cards, known=known, questioners=candidates, limit=args.max_teachers,
                              student=args.robot, loads=loads, tie_break=_TIE_BREAK)
    for c in choices:
        _log(f"owdl: {c.reason}")
    order = [c.robot_id for c in choices if c.chosen]
    if not order and not args.follow:  # a following student waits for better teachers instead
        raise ConfigError(f"none of the teachers alive in fleet {args.fleet!r} "
                          f"({', '.join(alive) or 'none'}) has anything to teach this student")
    return order


def _follow(learner: Any, first: list[Any], disc: Any, session: Any, args: argparse.Namespace,
            ledger: Any, candidates: list[Any], excluded: set[str], stop: threading.Event,
            on_learned: Callable[[], None] | None = None, inbox: Any = None) -> list[Any]:
    """``owdl peer student --follow``: meet ``first``, then every teacher that appears later,
    once per card (the model's lineage says which cards it learned from, so a restarted
    student does not buy them again), until ``stop`` is set. ``on_learned()`` is called
    after every stage that learned (``--serve``: re-serve the new model). Returns the stage
    reports."""
    from owdl_mesh.errors import OwdlError
    from owdl_mesh.learning.choice import choose_teachers
    from owdl_mesh.mesh import ZenohTeacher

    learned = {(st["teacher"], st.get("card_sha256")) for st in learner.student.meta.extra.get("stages", [])}
    reports: list[Any] = []
    stage = len(learner.student.meta.extra.get("stages", []))

    def meet(link: Any) -> None:
        nonlocal stage
        try:
            key = (link.robot_id, link.card(refresh=True).digest())
        except OwdlError as exc:
            _log(f"owdl: {link.robot_id}: no card [{exc.code}] {exc}; skipped for now")
            return
        if key in learned:
            link.send_pending_receipts()  # learned before a crash, its receipt still owed
            _log(f"owdl: {link.robot_id}: already learned from this card; not bought again")
            return
        stage += 1
        report = learner.stage(link, stage)
        reports.append(report)
        if report.ok:
            learned.add(key)
            if on_learned is not None:
                on_learned()
        elif report.error_code in ("trust.refused", "trust.feature_space"):
            learned.add(key)  # judged: that card is not bought again (its lineage says why)

    for link in first:
        if stop.is_set():
            break
        meet(link)
    seen: frozenset[str] = disc.alive
    _log(f"owdl: following fleet {args.fleet!r} for new teachers (SIGTERM/Ctrl-C to stop)")
    while not stop.is_set():
        alive = disc.wait_change(seen, timeout=0.5)
        appeared = sorted(alive - seen - excluded)
        seen = alive
        if not appeared or stop.is_set():
            continue
        links = {t: ZenohTeacher(session, args.fleet, t, requester=args.robot, timeout=args.timeout,
                                 ledger=ledger, retry=_retry(args), inbox=inbox)
                 for t in appeared}
        cards = []
        for t, link in links.items():
            try:
                if (t, link.card().digest()) in learned:
                    _log(f"owdl: {t}: back, already learned from this card; not bought again")
                    continue
                cards.append(link.card())
            except OwdlError as exc:
                _log(f"owdl: {t}: appeared, but no card [{exc.code}] {exc}", code=exc.code, teacher=t)
        for choice in choose_teachers(cards, known=learner.student.meta.classes, questioners=candidates,
                                      student=args.robot, tie_break=_TIE_BREAK,
                                      loads={t: link.load for t, link in links.items()}):
            _log(f"owdl: {choice.reason}")
            if choice.chosen and not stop.is_set():
                meet(links[choice.robot_id])
    _log(f"owdl: student {args.robot} stopping: {len(reports)} stage(s) this run")
    return reports


class _Serving:
    """``--serve``: the student teaches its latest model as teacher ``args.robot``.

    :meth:`serve` (re)starts the teacher on a model: the old one is withdrawn (token,
    queryables; what waits is answered busy) and the new one declared, so its card — the
    learned classes and the model's lineage — gets a new digest and followers see it
    again. Sandboxed questioners, default caps; the ledger gains teacher rows. The learner
    replaces its student on every stage (never changes it in place), so the served model
    stays as it was served.
    """

    def __init__(self, session: Any, args: argparse.Namespace, ledger: Any,
                 student_metrics: Any = None, server: Any = None) -> None:
        from owdl_mesh.mesh.teacher import tune_heap

        self.session, self.args, self.ledger = session, args, ledger
        self.metrics = None
        self.metrics_address = None if server is None else server.address
        if student_metrics is not None:  # its teacher metrics beside the student's, one endpoint
            from owdl_mesh.mesh.metrics import TeacherMetrics

            self.metrics = TeacherMetrics(robot=args.robot, fleet=args.fleet,
                                          per_requester=args.metrics_per_requester,
                                          registry=student_metrics.registry)
        tune_heap()  # it serves for as long as the student runs (issue 12)
        self.runner = _runner(False)
        self.peer: Any = None
        self.served = 0

    def serve(self, model: Any) -> None:
        from owdl_mesh.mesh import BudgetPolicy, TeacherPeer
        from owdl_mesh.transfer.budget import Budget
        from owdl_mesh.transfer.record import TeacherModel

        args = self.args
        if self.peer is not None:
            self.peer.close()
            self.peer = None
        peer = TeacherPeer(self.session, fleet=args.fleet, robot_id=args.robot,
                           model=TeacherModel(model), caps=Budget(), runner=self.runner,
                           classes=model.meta.classes, middlewares=[BudgetPolicy()],
                           ledger=self.ledger,
                           # the id was checked at the first start; a re-serve replaces our own token
                           alive_check_s=2.0 if self.served == 0 else 0.0, observer=self.metrics,
                           metrics_address=self.metrics_address)
        if self.metrics is not None:
            self.metrics.watch(peer)
        self.peer = peer.start()
        self.served += 1
        _log(f"owdl: student {args.robot} {'now' if self.served == 1 else 'again'} teaches "
             f"{len(model.meta.classes)} classes as owdl/{args.fleet}/{args.robot}/* (card "
             f"{peer.card.digest()[:12]}; lineage: {' → '.join(model.meta.lineage)}; Ctrl-C to stop)")

    def close(self) -> None:
        try:
            if self.peer is not None:
                _log(f"owdl: teacher {self.args.robot} stopping ({self.peer.stats})")
                self.peer.close()
        finally:
            self.runner.close()


def _retries_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--retries", type=int, default=3,
                   help="retries of a transfer the teacher could not take (busy, unreachable, "
                        "timed out), with doubling waits from 0.5 s and jitter (default 3; 0: none)")


def _retry(args: argparse.Namespace) -> Any:
    from owdl_mesh.service.client import RetryPolicy

    if args.retries < 0:
        raise ConfigError(f"--retries must be >= 0 (got {args.retries})")
    return RetryPolicy(attempts=args.retries + 1)


def _codec_preferences(text: str) -> list[str]:
    """Parse ``--codec a,b``; every name must be a codec this installation can decode."""
    from owdl_mesh.transfer.samples import CODECS

    names = [c for c in text.split(",") if c]
    unknown = [c for c in names if c not in CODECS]
    if not names or unknown:
        raise ConfigError(f"--codec must list known sample-set codecs (known: "
                          f"{', '.join(sorted(CODECS))}; got {text!r})")
    return names


def cmd_student(args: argparse.Namespace) -> int:
    import numpy as np

    from owdl_mesh.cli.logs import configure
    from owdl_mesh.cli.model import load_views
    from owdl_mesh.errors import OwdlError
    from owdl_mesh.learning import ContinualLearner, LearningConfig
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher
    from owdl_mesh.service import Inbox
    from owdl_mesh.transfer.budget import Budget

    configure(args.log_format, robot=args.robot, fleet=args.fleet)
    candidates = [load_named(q) for q in args.questioner.split(",") if q]
    if not candidates:
        raise ConfigError("--questioner needs at least one questioner")
    codecs = _codec_preferences(args.codec)
    metrics = None
    if args.metrics:
        from owdl_mesh.mesh.metrics import StudentMetrics

        metrics = StudentMetrics(robot=args.robot, fleet=args.fleet)
    if not Path(args.model).is_file():
        raise ConfigError(f"model file {args.model!r} does not exist")
    student = MLPLocalizer.load(args.model)
    out_path = None if args.no_save else Path(args.out or f"{args.robot}.latest.pt")
    if out_path is not None and out_path.resolve() == Path(args.model).resolve():
        raise ConfigError(f"--out {out_path} is the --model file; the student keeps its "
                          f"stage-0 model: pass another --out")
    if args.follow and out_path is not None and out_path.is_file():
        student = MLPLocalizer.load(out_path)  # what it learned before a restart
        done = student.meta.extra.get("stages", [])
        _log(f"owdl: resuming from {out_path}: {len(done)} stage(s) learned "
             f"({', '.join(st['teacher'] for st in done) or 'none'})")
    stop = _stop_event() if args.follow else None
    serve_stop = _stop_event() if args.serve and not args.follow else None
    evaluation = None
    if args.test:
        with np.load(args.test) as z:
            evaluation = (z["x"].astype(np.float32), z["cls"].astype(np.int64))
    own_views = None
    if args.views:
        own_views = load_views(args.views, student.n_inputs)
    overrides: dict[str, Any] = {}
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    overrides["hidden"] = args.hidden if args.hidden is not None else student.hidden
    config = LearningConfig(**overrides)
    budget = Budget(max_questions=args.max_questions, max_per_class=args.max_per_class,
                    max_total=args.max_per_class * student.n_classes,
                    wall_time_s=600.0, think_time_s=300.0)
    ledger = Ledger(args.ledger or f"{args.robot}.ledger.db")
    # deliveries kept until the model that learned them is saved (a restart reuses them)
    inbox = None if out_path is None else Inbox(Path(f"{out_path}.inbox"), ledger)
    if inbox is not None:
        forgotten = inbox.forget(_learned_ids(student))
        if forgotten:
            _log(f"owdl: inbox {inbox.path}: {forgotten} delivery(ies) already learned, dropped")
        kept = inbox.entries()  # unusable entries are moved aside here, each with its line
        if kept:
            owed = sum(r["receipt"] == "pending" for r in kept)
            _log(f"owdl: inbox {inbox.path}: {len(kept)} delivery(ies) received but not learned "
                 f"before the last run ended; a transfer of the same purchase (teacher, card, "
                 f"questioner, budget) learns from them instead of buying again"
                 + (f"; {owed} receipt(s) still owed are sent when their teacher is met"
                    if owed else ""))
    session = open_cli_session(ZenohOptions.from_args(args))
    serving: _Serving | None = None
    server = None
    try:
        if metrics is not None:
            server = _metrics_server(args, metrics.registry)
        with Discovery(session, args.fleet) as disc:
            excluded = {t for t in (args.exclude or "").split(",") if t} | {args.robot}
            if args.teachers:
                order = [t for t in args.teachers.split(",") if t]
                wait_for_teachers(disc, args.fleet, args.wait, order)
                _log(f"owdl: student {args.robot} meets the pinned teachers {', '.join(order)}")
            else:
                alive = sorted((wait_for_teachers(disc, args.fleet, args.wait, count=args.discover)
                                if args.discover > 0 else disc.alive) - excluded)
                order = _choose(session, args, alive, student.meta.classes, candidates)
            links = [ZenohTeacher(session, args.fleet, t, requester=args.robot,
                                  timeout=args.timeout, ledger=ledger, retry=_retry(args),
                                  inbox=inbox)
                     for t in order]

            def progress(ev: Any) -> None:
                if metrics is not None:
                    metrics.on_event(ev)
                if ev.name == "stage_start":
                    _log(f"[stage {ev.stage}] meeting {ev.data['teacher']}: transfer, "
                         f"T={args.max_per_class}", event="stage_start", stage=ev.stage,
                         teacher=ev.data["teacher"])
                elif ev.name == "plan":
                    _log(f"[stage {ev.stage}] {ev.data['teacher']} gets {ev.data['questioner']} "
                         f"({ev.data['kind']} answers, {ev.data['codec']} codec)", event="plan",
                         stage=ev.stage, teacher=ev.data["teacher"])
                elif ev.name == "transfer_failed" and ev.data.get("code") == "questioner.kind":
                    _log(f"[stage {ev.stage}]   no usable questioner: {ev.data.get('message')}; "
                         f"the student is kept", event="transfer_failed", stage=ev.stage,
                         code=ev.data.get("code"))
                elif ev.name == "transfer_failed" and ev.data.get("code") == "trust.feature_space":
                    _log(f"[stage {ev.stage}]   refused [trust.feature_space]: "
                         f"{ev.data.get('message')}", event="transfer_failed", stage=ev.stage,
                         code=ev.data.get("code"))
                elif ev.name == "transfer" and ev.data.get("from_inbox"):
                    _log(f"[stage {ev.stage}]   kept delivery: {ev.data.get('samples')} samples "
                         f"received before the last run ended; learned from kept samples, "
                         f"nothing bought", event="transfer", stage=ev.stage,
                         transfer_id=ev.data.get("transfer_id"))
                elif ev.name == "transfer":
                    # a failure says why, as `owdl transfer` does (the questioner's exception
                    # and its line, e.g. "raised NameError … remote:s9:16 in run")
                    _log(f"[stage {ev.stage}]   transfer: {ev.data.get('samples')} samples, "
                         f"{ev.data.get('questions_used')} questions, {ev.data.get('reply_bytes')} B"
                         + ("" if ev.data.get("ok") else f" FAILED [{ev.data.get('error_code')}]: "
                            f"{ev.data.get('error_message')}"),
                         event="transfer", stage=ev.stage, transfer_id=ev.data.get("transfer_id"),
                         code=ev.data.get("error_code"))
                elif ev.name == "judge":
                    w = f" {ev.data['weight']:.2f}" if ev.data["verdict"] == "down-weight" else ""
                    _log(f"[stage {ev.stage}]   verdict on {ev.data['teacher']}: "
                         f"{ev.data['verdict']}{w} ({ev.data['reason']})", event="judge",
                         stage=ev.stage, teacher=ev.data["teacher"])
                elif ev.name == "self_replay":
                    _log(f"[stage {ev.stage}]   self-replay: {ev.data['samples']} samples of "
                         f"{ev.data['classes']} remembered classes", event="self_replay", stage=ev.stage)
                elif ev.name == "distil":
                    losses = ev.data.get("losses") or [float("nan")]
                    _log(f"[stage {ev.stage}]   distilled ({len(losses)} epochs, loss {losses[-1]:.3f})",
                         event="distil", stage=ev.stage)
                elif ev.name == "evaluate" and ev.data.get("top1") is not None:
                    _log(f"[stage {ev.stage}]   top-1 accuracy {ev.data['top1']:.3f}", event="evaluate",
                         stage=ev.stage)
                elif ev.name == "stage_end" and ev.data.get("verdict") == "refuse" \
                        and out_path is not None:  # not learned; its lineage names the refusal
                    learner.student.save(out_path)
                    _log(f"[stage {ev.stage}]   samples paid for, not learned; the student is "
                         f"kept ({out_path} records the refusal)", event="stage_end", stage=ev.stage)
                elif ev.name == "stage_end" and ev.data.get("ok") and out_path is not None:
                    try:
                        learner.student.save(out_path)
                    except OwdlError as exc:  # a full disk: said in one line, the run goes on
                        unsaved[ev.stage] = f"cannot save the model: {exc}"
                        _log(f"owdl: error [model]: stage {ev.stage}: {unsaved[ev.stage]}; what "
                             f"it learned stays in memory only (its delivery stays in the inbox, "
                             f"if it was kept)")
                        return
                    saved[ev.stage] = str(out_path)
                    _log(f"[stage {ev.stage}]   model saved to {out_path}", event="stage_end",
                         stage=ev.stage)
                    if inbox is not None:  # learned and saved: the kept delivery is done
                        inbox.forget(_learned_ids(learner.student))

            if any("prior" in c.params for c in candidates):
                _log(f"owdl: view prior from {len(own_views[1])} own views in {args.views}"
                     if own_views is not None else
                     "owdl: no --views: questioners that take a view prior (lookalike) use the "
                     "built-in rank prior and a uniform place affinity")
            saved: dict[int, str] = {}
            unsaved: dict[int, str] = {}
            if evaluation is None:
                _log("owdl: no --test set: stages are not evaluated (give --test FILE.npz with x, cls)")
            learner = ContinualLearner(student, candidates, budget, config,
                                       codec=codecs,
                                       evaluation=evaluation, checkpoint_dir=args.checkpoints,
                                       on_event=progress, own_views=own_views, ledger=ledger)
            stage0 = learner.evaluate(student)
            if stop is None:
                reports = learner.run(links)
                if serve_stop is not None:
                    _report_student(args, stage0, reports, saved, unsaved)
                    serving = _Serving(session, args, ledger, metrics, server)
                    serving.serve(learner.student)
                    serve_stop.wait()
                    return 0
            else:
                on_learned = None
                if args.serve:  # teach what it knows now, and again after every stage it learns
                    serving = _Serving(session, args, ledger, metrics, server)
                    serving.serve(learner.student)

                    def on_learned() -> None:
                        assert serving is not None
                        serving.serve(learner.student)

                reports = _follow(learner, links, disc, session, args, ledger, candidates,
                                  excluded, stop, on_learned=on_learned, inbox=inbox)
    finally:
        if serving is not None:
            serving.close()
        if server is not None:
            server.close()
        close_session(session)
        ledger.close()
    return _report_student(args, stage0, reports, saved, unsaved)


def _learned_ids(model: Any) -> list[str]:
    """Transfer ids the model has learned from (its lineage's stages)."""
    return [str(st["transfer_id"]) for st in model.meta.extra.get("stages", [])
            if st.get("transfer_id")]


def _report_student(args: argparse.Namespace, stage0: Any, reports: list[Any],
                    saved: dict[int, str], unsaved: dict[int, str] | None = None) -> int:
    """Print what the student did (text or json) and the exit code it earns."""
    out = {"robot": args.robot, "questioner": args.questioner, "T": args.max_per_class,
           "questioners": [r.questioner for r in reports],
           "codecs": [r.codec for r in reports],
           "stage0": None if stage0 is None else stage0.top1,
           "stages": [{"stage": r.stage, "teacher": r.teacher, "ok": r.ok,
                       "error_code": r.error_code, "top1": None if r.evaluation is None else r.evaluation.top1,
                       "error_message": r.error_message,
                       "bought": 0 if r.transfer.get("from_inbox") else r.bought,
                       "learned_from_kept": r.bought if r.transfer.get("from_inbox") else 0,
                       "self_replay": r.self_replay,
                       "questions": r.questions_used, "bytes": r.reply_bytes,
                       "checkpoint": r.checkpoint, "model": saved.get(r.stage),
                       "wall_s": round(r.wall_s, 3), "verdict": r.verdict,
                       "ledger_error": r.ledger_error,
                       "save_error": (unsaved or {}).get(r.stage)} for r in reports]}
    if args.format == "json":
        print(json.dumps(out))
    else:
        def acc(v: float | None) -> str:
            return "not evaluated (no --test)" if v is None else f"{v:.3f}"

        print(f"stage 0 (own data): top-1 {acc(out['stage0'])}")
        for st in out["stages"]:
            kept = f", model → {st['model']}" if st["model"] else ", student kept"
            v = st["verdict"]
            judged = "" if v is None else f", verdict {v['verdict']}" + (
                f" {v['weight']:.2f}" if v["verdict"] == "down-weight" else "")
            got = (f"learned from {st['learned_from_kept']} kept samples; nothing bought"
                   if st["learned_from_kept"] else f"{st['bought']} samples bought, {st['bytes']} B")
            print(printable(f"stage {st['stage']} ({st['teacher']}): "
                            f"{'ok' if st['ok'] else st['error_code']}, top-1 {acc(st['top1'])}, "
                            f"{got}{judged}{kept}"))
            if not st["ok"] and st["error_message"]:
                print(printable("  " + st["error_message"].replace("\n", "\n  ")))
    unrecorded = [st for st in out["stages"] if st["ledger_error"]]
    for st in unrecorded:
        _log(f"owdl: error [ledger]: stage {st['stage']} ({st['teacher']}) is not in the "
             f"student's ledger: {st['ledger_error']}")
    # meeting teachers and learning from none of them is a failed command (a student that
    # moved on past a refusing teacher and learned from the next one is not), unless
    # following: teachers come and go there, and it ends on a signal
    stages = out["stages"]
    nothing = bool(stages) and not args.follow and not any(st["ok"] for st in stages)
    if nothing:
        codes = ", ".join(f"{st['teacher']}: {st['error_code']}" for st in stages)
        _log(printable(f"owdl: error [{stages[-1]['error_code']}]: the student learned from none "
                       f"of the {len(stages)} teacher(s) it met ({codes}); it was kept unchanged"))
    return 2 if unrecorded or nothing or unsaved else 0


# -- router / peers / transfer ------------------------------------------------------------

def cmd_router(args: argparse.Namespace) -> int:
    from owdl_mesh.mesh import ZenohOptions

    opts = ZenohOptions.from_args(args)
    if opts.mode is None:
        opts = ZenohOptions(mode="router", connect=opts.connect, listen=opts.listen,
                            config_file=opts.config_file, cfg=opts.cfg,
                            multicast_scouting=opts.multicast_scouting)
    from owdl_mesh.cli.logs import configure

    configure(args.log_format, robot=args.robot, fleet=args.fleet)
    stop = _stop_event()
    session = open_cli_session(opts)
    server = None
    try:
        if args.metrics:
            from owdl_mesh.mesh.metrics import RouterMetrics

            server = _metrics_server(args, RouterMetrics(session, robot=args.robot,
                                                         fleet=args.fleet).registry)
        _ready(role="router", zid=str(session.info.zid()), listen=list(opts.listen),
               **({"metrics": server.address} if server is not None else {}))
        _log("owdl: router running (Ctrl-C to stop)", event="serving")
        stop.wait()
    finally:
        if server is not None:
            server.close()
        close_session(session)
    return 0


def cmd_peers(args: argparse.Namespace) -> int:
    from owdl_mesh.errors import OwdlError
    from owdl_mesh.mesh import ZenohOptions, ZenohTeacher, alive_robots

    session = open_cli_session(ZenohOptions.from_args(args))
    try:
        robots = alive_robots(session, args.fleet, timeout=args.timeout)
        rows: list[dict[str, Any]] = []
        for r in robots:
            try:
                link = ZenohTeacher(session, args.fleet, r, requester=args.robot, timeout=args.timeout)
                card = link.card()
                rows.append({"robot": r, "card": card.to_dict(), "load": link.load,
                             "metrics": link.metrics_address})
            except OwdlError as exc:
                rows.append({"robot": r, "error": f"[{exc.code}] {exc}"})
    finally:
        close_session(session)
    if args.format == "json":
        print(json.dumps({"fleet": args.fleet, "peers": rows}))
        return 0
    if args.format == "prometheus-sd":
        print(json.dumps(prometheus_targets(args.fleet, rows), indent=2))
        return 0
    if not rows:
        print(f"no teachers alive in fleet {args.fleet!r}")
    for row in rows:
        c = row.get("card")
        if c is None:
            print(printable(f"{row['robot']}: {row['error']}"))
            continue
        caps = c["caps"]
        print(f"{row['robot']}: kinds {','.join(c['kinds'])}; replay {'yes' if c['replay'] else 'no'}; "
              f"caps T'={caps['max_questions']} T={caps['max_per_class']} total={caps['max_total']}; "
              f"classes {c['classes'] if c['classes'] is not None else 'undisclosed'}; "
              f"features {c.get('feature_space') or 'undeclared'}; "
              f"protocol v{c['protocol_version']}" + _load_text(row.get("load")))
    return 0


def _load_text(load: dict[str, float] | None) -> str:
    if load is None:
        return ""
    return (f"; load {load['queued']:g} queued, {load['running']:g}/{load['workers']:g} running, "
            f"{load['recent']:g} in the last minute")


def prometheus_targets(fleet: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """A Prometheus ``file_sd`` targets list from ``owdl peers`` rows (its ``--format json``
    ``peers``): one entry per teacher that announces a metrics endpoint, labelled with its
    robot id and fleet. Teachers without ``--metrics`` are left out."""
    return [{"targets": [row["metrics"]], "labels": {"robot": row["robot"], "fleet": fleet,
                                                     "role": "teacher"}}
            for row in rows if row.get("metrics")]


def cmd_transfer(args: argparse.Namespace) -> int:
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.link import pick_kind

    program = load_named(args.questioner)
    params: dict[str, Any] = {}
    for item in args.param or ():
        name, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"--param takes NAME=VALUE (got {item!r})")
        params[name] = _scalar(value)
    # the buyer's own record, by default as for `owdl peer student`: without it the teacher's
    # delivered rows had no counterpart and `owdl audit --against` said DISAGREE
    ledger = Ledger(args.ledger or f"{args.robot}.ledger.db")
    session = open_cli_session(ZenohOptions.from_args(args))
    try:
        with Discovery(session, args.fleet) as disc:
            wait_for_teachers(disc, args.fleet, args.wait, [args.teacher])
        link = ZenohTeacher(session, args.fleet, args.teacher, requester=args.robot,
                            timeout=args.timeout, ledger=ledger, retry=_retry(args))
        kind = args.kind or pick_kind(link.card(), program)
        budget = Budget(max_questions=args.max_questions, max_per_class=args.max_per_class,
                        max_total=args.max_total, max_replay_per_class=args.replay_per_class,
                        kind=kind)
        result = link.transfer(program, budget, seed=args.seed, params=params or None,
                               codec=args.codec)
    finally:
        close_session(session)
        ledger.close()
    summary = result.summary()
    summary["transfer_id"] = result.extra.get("transfer_id")
    summary["ledger_error"] = result.extra.get("ledger_error")
    if result.ok and args.out and result.samples is not None:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # e.g. runs/two_terminals/
        Path(args.out).write_bytes(result.samples.encode(args.codec))
        summary["out"] = args.out
    if args.format == "json":
        print(json.dumps(summary))
    elif result.ok:  # the layers are the teacher's words: escaped (issue 20: an OSC 52 write)
        print(printable(f"{args.teacher}: {summary['samples']} samples of {len(summary['per_class'])} "
                        f"classes, {summary['questions_used']} questions, {summary['reply_bytes']} "
                        f"bytes (layers: {', '.join(summary['layers'])})"
                        + (f" → {args.out}" if args.out else "")))
    if not result.ok:
        print(printable(f"owdl: error [{result.error_code}]: {result.error_message}"), file=sys.stderr)
        return 2
    if summary["ledger_error"]:  # received, but this robot's audit trail does not show it
        print(f"owdl: error [ledger]: {summary['ledger_error']}", file=sys.stderr)
        return 2
    return 0


def _scalar(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)
