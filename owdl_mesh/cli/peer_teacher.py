"""``owdl peer teacher``: serve a localizer on the mesh (card, localize, transfer, receipt).

The teacher is :class:`~owdl_mesh.mesh.TeacherPeer` around the transport-neutral
:class:`~owdl_mesh.service.TeacherService`; this module only turns flags into it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from owdl_mesh.cli.peering import (
    close_session,
    common_arguments,
    leaves_no_empty_ledger,
    metrics_server,
    open_cli_session,
    ops_arguments,
    ready,
    say,
    stop_event,
)
from owdl_mesh.errors import ConfigError
from owdl_mesh.spec import RECEIPT_WINDOW_S

__all__ = ["add_parser", "cmd_teacher", "load_model", "make_runner"]


def add_parser(roles: Any) -> None:
    """Add ``teacher`` to the ``peer`` roles."""
    from owdl_mesh.mesh.config import add_zenoh_arguments

    t = roles.add_parser("teacher", help="serve a localizer: card, localize and transfer endpoints")
    common_arguments(t)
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
    t.add_argument("--receipt-window", type=float, default=RECEIPT_WINDOW_S, metavar="SECONDS",
                   help="how long a sent reply waits for the student's delivery receipt before "
                   "the ledger records it abandoned (docs/protocol.md §4.6)")
    t.add_argument("--queue-size", type=int, default=16, metavar="N",
                   help="requests that wait for a worker, per op (at most 4 per student)")
    t.add_argument("--transfer-line", type=int, default=256, metavar="N",
                   help="students that can hold a place in line while the transfer queue is "
                   "full (served first-come when room frees up; 0: no line, whoever asks when "
                   "there is room gets it)")
    t.add_argument("--localize-workers", type=int, default=2, help="threads answering localize queries")
    ops_arguments(t, per_requester=True)
    add_zenoh_arguments(t)
    t.set_defaults(func=leaves_no_empty_ledger(cmd_teacher))


def load_model(spec: str) -> tuple[Any, tuple[int, ...] | None]:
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


def lying(loc: Any, classes: tuple[int, ...] | None, spec: str) -> Any:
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


def make_runner(unsandboxed: bool, pool_size: int = 0, memory_mb: int | None = None) -> Any:
    """The runner of a teacher's transfers: the sandbox, or this process (trusted code)."""
    if unsandboxed:
        from owdl_mesh.transfer.runner import InProcessRunner

        say("owdl: warning: questioners run unsandboxed in this process (--unsandboxed)")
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


def _rich(kind: str) -> int:
    from owdl_mesh.transfer.budget import KIND_RICHNESS

    return -KIND_RICHNESS[kind]


def cmd_teacher(args: argparse.Namespace) -> int:
    from owdl_mesh.cli.logs import configure
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.mesh import BudgetPolicy, TeacherPeer, ZenohOptions, load_policy
    from owdl_mesh.mesh.teacher import tune_heap
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.record import TeacherModel

    configure(args.log_format, robot=args.robot, fleet=args.fleet)
    loc, classes = load_model(args.model)
    if args.lie:
        loc = lying(loc, classes, args.lie)
        say(f"owdl: warning: teacher {args.robot} LIES ({args.lie}): a rehearsal of a broken "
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
    runner = make_runner(args.unsandboxed, args.sandbox_pool, memory_mb=args.memory_mb)
    stop = stop_event()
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
            server = metrics_server(args, metrics.registry)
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
            ready(role="teacher", robot=args.robot, fleet=args.fleet, zid=str(session.info.zid()),
                   kinds=list(peer.card.kinds), layers=list(getattr(runner, "layers", ())),
                   **({"metrics": server.address} if server is not None else {}))
            say(f"owdl: teacher {args.robot} serving owdl/{args.fleet}/{args.robot}/* "
                 f"(Ctrl-C to stop)", event="serving")
            stop.wait()
            say(f"owdl: teacher {args.robot} stopping ({peer.stats})", event="stopping")
    finally:
        if server is not None:
            server.close()
        close_session(session)
        ledger.close()
        close = getattr(runner, "close", None)
        if close is not None:
            close()
    return 0
