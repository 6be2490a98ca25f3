"""``owdl router``, ``owdl peers`` and ``owdl transfer``: a fleet's router, who is in it, and
one transfer by hand."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from owdl_mesh.cli.peering import (
    DEFAULT_FLEET,
    close_session,
    leaves_no_empty_ledger,
    metrics_server,
    open_cli_session,
    ops_arguments,
    ready,
    retries_argument,
    retry_policy,
    say,
    stop_event,
    wait_for_teachers,
)
from owdl_mesh.cli.questioner import load_named
from owdl_mesh.cli.safe_text import printable
from owdl_mesh.errors import ConfigError
from owdl_mesh.transfer.budget import DEFAULT_QUESTIONS

__all__ = ["register", "cmd_router", "cmd_peers", "cmd_transfer", "prometheus_targets"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``router``, ``peers`` and ``transfer`` to ``sub``."""
    from owdl_mesh.mesh.config import add_zenoh_arguments

    r = sub.add_parser("router", help="run a Zenoh router (a Python session in router mode)")
    r.add_argument("--robot", default="router", help="this router's name in its logs and metrics")
    r.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet named in its logs and metrics")
    ops_arguments(r)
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
    x.add_argument("--max-questions", type=int, default=DEFAULT_QUESTIONS, help="T′: questions asked")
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
    retries_argument(x)
    x.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    add_zenoh_arguments(x)
    x.set_defaults(func=leaves_no_empty_ledger(cmd_transfer))


def cmd_router(args: argparse.Namespace) -> int:
    """``owdl router``: a Zenoh router (mode ``router`` unless ``--mode`` says otherwise) for
    the fleet, with ``--metrics`` served beside it, until SIGINT/SIGTERM; returns 0.
    """
    from owdl_mesh.mesh import ZenohOptions

    opts = ZenohOptions.from_args(args)
    if opts.mode is None:
        opts = ZenohOptions(mode="router", connect=opts.connect, listen=opts.listen,
                            config_file=opts.config_file, cfg=opts.cfg,
                            multicast_scouting=opts.multicast_scouting)
    from owdl_mesh.cli.logs import configure

    configure(args.log_format, robot=args.robot, fleet=args.fleet)
    stop = stop_event()
    session = open_cli_session(opts)
    server = None
    try:
        if args.metrics:
            from owdl_mesh.mesh.metrics import RouterMetrics

            server = metrics_server(args, RouterMetrics(session, robot=args.robot,
                                                         fleet=args.fleet).registry)
        ready(role="router", zid=str(session.info.zid()), listen=list(opts.listen),
               **({"metrics": server.address} if server is not None else {}))
        say("owdl: router running (Ctrl-C to stop)", event="serving")
        stop.wait()
    finally:
        if server is not None:
            server.close()
        close_session(session)
    return 0


def cmd_peers(args: argparse.Namespace) -> int:
    """``owdl peers``: every teacher alive in the fleet with its card and load (a row with the
    error for one that does not answer), as text, JSON or Prometheus HTTP service-discovery
    targets; returns 0, also when none is alive.
    """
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
    """``owdl transfer``: one transfer from ``--teacher`` with ``--questioner`` under the
    requested budget, recorded in this robot's ledger; the samples go to ``--out``.

    Returns 0, or 2 when the transfer failed or was received but could not be recorded
    (both said on stderr as ``owdl: error [code]: …``).
    """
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
                            timeout=args.timeout, ledger=ledger, retry=retry_policy(args))
        kind = args.kind or pick_kind(link.card(), program)
        budget = Budget(max_questions=args.max_questions, max_per_class=args.max_per_class,
                        max_total=args.max_total, max_replay_per_class=args.replay_per_class,
                        kind=kind)
        result = link.transfer(program, budget, seed=args.seed, params=params or None,
                               codec=args.codec)
    finally:
        close_session(session)
        ledger.close()
    summary = result.summary()  # transfer_id included; ledger_error only when set:
    summary["ledger_error"] = result.ledger_error  # scripts read it always
    if result.ok and args.out and result.samples is not None:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # e.g. runs/two_terminals/
        Path(args.out).write_bytes(result.samples.encode(args.codec))
        summary["out"] = args.out
    if args.format == "json":
        print(json.dumps(summary))
    elif result.ok:  # the layers are the teacher's words: escaped (an OSC 52 write, say)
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
