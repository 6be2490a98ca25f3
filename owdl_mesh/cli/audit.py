"""``owdl audit LEDGER [--against OTHER] [--export OUT.db]``: verify a ledger's hash chain, print
totals, reconcile, and write a safe copy for an auditor.

``--export`` copies the ledger with SQLite's backup API (consistent while a peer appends;
one self-contained file) and verifies the copy; copy a live ledger this way, not with ``cp``.

``--transfers`` lists one row per transfer instead (:mod:`owdl_mesh.cli.audit_transfers`,
``--since``/``--peer`` filters, ``--format json|csv``).

Exit codes: 0 verified (and reconciled, with ``--against``); 2 tampered, unreadable, failing
SQLite's integrity check (``[ledger.corrupt]``, e.g. a damaged index), or the two ledgers
disagree (the error line names the first problem).

A reconciliation labels what faults leave behind without calling it a disagreement
(docs/deployment.md, "After a fault"): replies *sent, not acknowledged* (the teacher served
them, no receipt came and the student has no delivery: never delivered on either side),
*receipt lost* (the student has them, its receipt did not reach the teacher), transfers
*failed on both sides, cancelled by a fault* (the teacher granted and began, a router, link
or peer fault stopped it, the student never got a reply), and failed transfers only one
side saw. Disagreements are deliveries only one side records and rows
whose fields differ.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from owdl_mesh.cli.safe_text import printable


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``audit`` to ``sub``."""
    p = sub.add_parser("audit", help="verify a transfer ledger, print per-peer/per-class totals, "
                       "reconcile a teacher's ledger against a student's")
    p.add_argument("ledger", help="ledger file (SQLite)")
    p.add_argument("--against", metavar="LEDGER",
                   help="the other side's ledger: reconcile the two by transfer id")
    p.add_argument("--teacher-id", metavar="ID",
                   help="with --against: the teacher's robot id (default: its ledger's owner)")
    p.add_argument("--student-id", metavar="ID",
                   help="with --against: the student's robot id (default: its ledger's owner; "
                   "needed when the student's ledger is empty or was lost)")
    p.add_argument("--export", metavar="OUT.db",
                   help="write a verified, self-contained copy of LEDGER to a new file")
    p.add_argument("--transfers", action="store_true",
                   help="one row per transfer instead of totals: when, with whom, questioner, "
                   "granted budget, questions used (failed transfers too), samples, outcome")
    p.add_argument("--since", metavar="WHEN",
                   help="with --transfers: only transfers started since WHEN (30m, 2h, 7d, "
                   "2026-12-19, 2026-12-19T21:00 UTC, or POSIX seconds)")
    p.add_argument("--peer", metavar="ROBOT",
                   help="with --transfers: only transfers with ROBOT (the student on a "
                   "teacher's ledger, the teacher on a student's)")
    p.add_argument("--format", choices=("text", "json", "csv"), default="text",
                   help="text for people, json for scripts, csv (with --transfers) for spreadsheets")
    p.set_defaults(func=cmd_audit)


def audit(path: str, against: str | None = None, export: str | None = None, *,
          teacher_id: str | None = None, student_id: str | None = None) -> dict[str, Any]:
    """The audit report of ``path`` (and of its reconciliation with ``against``) as a dict.

    ``teacher_id``/``student_id``: the two robots reconciled (default: each ledger's owner,
    :func:`~owdl_mesh.ledger.reconcile`).

    ``export``: also copy ``path`` there (:meth:`Ledger.export`); the report's ``export``
    names it and its verified row count.

    Raises :class:`~owdl_mesh.errors.LedgerTampered` / :class:`LedgerError` when a chain
    does not verify or a file cannot be read.
    """
    from owdl_mesh.ledger import Ledger, reconcile

    with Ledger(path, readonly=True) as led:
        rows = led.verify()
        entries = led.entries()
        out: dict[str, Any] = {"ledger": path, "verified": True, "rows": rows,
               "robots": sorted({e.robot_id for e in entries}),
               "roles": sorted({e.role for e in entries}), **led.totals(),
               "verdicts": verdicts(entries)}
        if export is not None:
            out["export"] = {"ledger": export, "rows": led.export(export)}
        if against is not None:
            with Ledger(against, readonly=True) as other:
                out["against"] = {"ledger": against, "rows": other.verify()}
                t, s = _sides(led, {e.role for e in entries}, other)
                out["reconciliation"] = reconcile(t, s, teacher_id=teacher_id,
                                                  student_id=student_id).to_dict()
    return out


def verdicts(entries: list[Any]) -> list[dict[str, Any]]:
    """The student's trust verdicts in ``entries``, oldest first: each judged transfer (its
    newest row carries the verdict) and each teacher refused for its feature space."""
    newest = {(e.role, e.transfer_id): e for e in entries}
    out = []
    for e in newest.values():
        if e.role != "student":
            continue
        if e.verdict is not None:
            ev = dict(e.evidence or {})
            out.append({"transfer_id": e.transfer_id, "time": e.time, "teacher": e.teacher_id,
                        "verdict": e.verdict, "weight": ev.pop("weight", None),
                        "reason": ev.pop("reason", ""), "samples": e.samples,
                        "feature_space": e.feature_space, "evidence": ev})
        elif e.error_code == "trust.feature_space":
            out.append({"transfer_id": e.transfer_id, "time": e.time, "teacher": e.teacher_id,
                        "verdict": "refuse", "weight": 0.0, "reason": e.error_message or "",
                        "samples": 0, "feature_space": e.feature_space, "evidence": {}})
    return sorted(out, key=lambda v: v["time"])


def _cmd_transfers(args: argparse.Namespace) -> int:
    """``--transfers`` (:mod:`owdl_mesh.cli.audit_transfers`): a listing, not a reconciliation."""
    from owdl_mesh.cli.audit_transfers import list_transfers, print_transfers
    from owdl_mesh.errors import ConfigError

    if not args.transfers:
        flag = "--format csv" if args.format == "csv" else "--since" if args.since is not None else "--peer"
        raise ConfigError(f"{flag} lists transfers: add --transfers")
    if args.against or args.export:
        raise ConfigError("--transfers lists one ledger; run --against/--export without it")
    print_transfers(list_transfers(args.ledger, since=args.since, peer=args.peer), args.format)
    return 0


def _sides(led: Any, roles: set[str], other: Any) -> tuple[Any, Any]:
    """(teacher's ledger, student's ledger): by the rows each holds, else argument order.

    An empty ledger (a teacher killed before its first row, a lost student file) takes the
    role the other one leaves; two empty ones are LEDGER = teacher, OTHER = student.
    """
    other_roles = {e.role for e in other.entries()}
    if "teacher" in roles:
        return led, other
    if "teacher" in other_roles or "student" in roles:
        return other, led
    return led, other


def cmd_audit(args: argparse.Namespace) -> int:
    """``owdl audit``: verify a ledger's hash chain and print its per-peer totals, verdicts and,
    with ``--against``, its reconciliation with the other side's ledger (``--transfers``,
    ``--since``, ``--peer`` or ``--format csv`` list the transfers instead).

    Returns 0; raises :class:`~owdl_mesh.errors.LedgerTampered` for a broken chain and
    :class:`~owdl_mesh.errors.LedgerError` when the two ledgers disagree (the CLI exits 2).
    """
    from owdl_mesh.errors import LedgerError

    if args.transfers or args.since is not None or args.peer is not None or args.format == "csv":
        return _cmd_transfers(args)
    report = audit(args.ledger, args.against, args.export, teacher_id=args.teacher_id,
                   student_id=args.student_id)
    rec = report.get("reconciliation")
    if args.format == "json":
        print(json.dumps(report))
    else:
        print(f"{args.ledger}: chain verified, {report['rows']} rows "
              f"({', '.join(report['roles']) or 'empty'}; robot {', '.join(report['robots']) or '-'})")
        print(f"{'peer':<20} {'delivered':>9} {'unacked':>7} {'failed':>6} {'samples':>8} "
              f"{'questions':>10} {'bytes':>10}")
        for peer, t in report["per_peer"].items():
            print(f"{peer:<20} {t['transfers']:>9} {t['unacknowledged']:>7} {t['failed']:>6} "
                  f"{t['samples']:>8} {t['questions']:>10} {t['bytes']:>10}")
        if any(t["unacknowledged"] for t in report["per_peer"].values()):
            print("unacked: replies sent without a delivery receipt (not counted as delivered)")
        if "export" in report:
            print(f"exported to {args.export}: chain verified, {report['export']['rows']} rows")
        if report["per_class"]:
            print("samples per class: " + ", ".join(f"{c}:{n}" for c, n in report["per_class"].items()))
        if report["verdicts"]:
            print("trust verdicts (the student's checks on what it bought; refused: paid for, "
                  "not learned):")
            for v in report["verdicts"]:
                w = f" {v['weight']:.2f}" if v["verdict"] == "down-weight" else ""
                print(printable(f"  {v['teacher']:<18} {v['verdict']}{w:<6} {v['samples']:>5} "
                                f"samples  {v['transfer_id'][:12]}  {v['reason']}"))
        if rec is not None:
            print(f"reconciled teacher {rec['teacher_id']} with student {rec['student_id']} "
                  f"({args.against}): {rec['matched']} transfers agree"
                  + ("" if rec["ok"] else f"; DISAGREE — delivered only on the teacher / only "
                     f"on the student: {rec['only_teacher']} / {rec['only_student']}; mismatches: "
                     f"{len(rec['mismatches'])}"))
            if rec["unacknowledged"]:
                print(f"sent, not acknowledged (the student never recorded them; not delivered, "
                      f"not a discrepancy): {', '.join(rec['unacknowledged'])}")
            if rec.get("cancelled"):
                print(f"failed on both sides, cancelled by a fault (the teacher granted and "
                      f"began, the student never got the reply; not delivered, not a "
                      f"discrepancy): {', '.join(rec['cancelled'])}")
            if rec["receipt_lost"]:
                print(f"delivered, receipt lost (the student has them; its receipt never reached "
                      f"the teacher): {', '.join(rec['receipt_lost'])}")
            for side in ("teacher", "student"):
                if rec[f"failed_only_{side}"]:
                    print(f"failed transfers only the {side} recorded (not a discrepancy): "
                          f"{', '.join(rec[f'failed_only_{side}'])}")
    if rec is not None and not rec["ok"]:
        raise LedgerError(f"ledgers {args.ledger} and {args.against} disagree: "
                          f"{len(rec['mismatches'])} mismatching, {len(rec['only_teacher'])} "
                          f"acknowledged deliveries only on the teacher, "
                          f"{len(rec['only_student'])} deliveries only on the student")
    return 0
