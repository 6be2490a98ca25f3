"""``owdl audit LEDGER --transfers [--since WHEN] [--peer ROBOT] [--format text|json|csv]``.

One row per transfer (:func:`owdl_mesh.ledger.query.transfer_rows`): when it started, with
whom, which questioner, what was granted, what the questioner used (failed transfers too),
what came back and how it ended, then one line of totals over the rows shown. That answers
"what did robot X spend, on what, when, and what did it get" in one command:
``owdl audit teacher-1.ledger.db --transfers --peer X`` on a teacher's ledger, or the
student's own ledger with no filter.

``--format json`` prints ``{"ledger", "verified", "rows", "filters", "transfers": [...],
"totals"}``; ``csv`` one header line and one line per transfer (no totals), for
spreadsheets. The chain is verified first either way (a tampered ledger is an error, not
a listing).
"""

from __future__ import annotations

import csv
import json
import sys
from typing import Any, TextIO

from owdl_mesh.cli.safe_text import printable

__all__ = ["list_transfers", "print_transfers", "CSV_COLUMNS"]

#: The columns of ``--format csv``, in order.
CSV_COLUMNS = ("started_utc", "transfer_id", "role", "robot_id", "peer", "questioner",
               "status", "outcome", "granted_max_questions", "granted_max_per_class",
               "granted_kind", "questions_used", "samples", "classes", "bytes", "error_code",
               "error_message", "verdict", "updated_utc", "questioner_sha256")


def list_transfers(path: str, *, since: str | None = None, peer: str | None = None) -> dict[str, Any]:
    """The ``--transfers`` report of ledger ``path`` (verified) as a dict (see the module docstring)."""
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.ledger.query import iso_utc, parse_since, transfer_rows

    t0 = parse_since(since) if since is not None else None
    with Ledger(path, readonly=True) as led:
        n = led.verify()
        rows = transfer_rows(led, since=t0, peer=peer)
    items = [r.to_dict() for r in rows]
    classes: set[str] = set()
    for r in items:
        if r["status"] == "delivered":
            classes |= set(r["per_class"])
    totals = {"transfers": len(items),
              "delivered": sum(r["status"] == "delivered" for r in items),
              "unacknowledged": sum(r["status"] == "unacknowledged" for r in items),
              "failed": sum(r["status"] == "failed" for r in items),
              "questions_used": sum(r["questions_used"] for r in items),
              "samples_delivered": sum(r["samples"] for r in items if r["status"] == "delivered"),
              "bytes_delivered": sum(r["bytes"] for r in items if r["status"] == "delivered"),
              "classes_delivered": len(classes)}
    return {"ledger": path, "verified": True, "rows": n,
            "filters": {"since": since, "since_utc": None if t0 is None else iso_utc(t0),
                        "peer": peer},
            "transfers": items, "totals": totals}


def _csv_row(r: dict[str, Any]) -> list[Any]:
    g = r["granted"]
    flat = {**r, "granted_max_questions": g.get("max_questions", ""),
            "granted_max_per_class": g.get("max_per_class", ""), "granted_kind": g.get("kind", ""),
            "classes": " ".join(f"{c}:{n}" for c, n in r["per_class"].items()),
            "error_message": r["error_message"] or "", "error_code": r["error_code"] or "",
            "verdict": r.get("verdict") or ""}
    return [flat[c] for c in CSV_COLUMNS]


def _one_line(text: str | None, limit: int = 100) -> str:
    s = " / ".join(line.strip() for line in (text or "").splitlines() if line.strip())
    return s if len(s) <= limit else s[:limit - 1] + "…"


def print_transfers(report: dict[str, Any], fmt: str, out: TextIO | None = None) -> None:
    """Write ``report`` (:func:`list_transfers`) to ``out`` (default stdout) as text, json or csv."""
    out = sys.stdout if out is None else out
    if fmt == "json":
        print(json.dumps(report), file=out)
        return
    items = report["transfers"]
    if fmt == "csv":
        w = csv.writer(out, lineterminator="\n")
        w.writerow(CSV_COLUMNS)
        for r in items:
            # a spreadsheet runs a cell that starts with = + - @ as a formula: quote it
            w.writerow([f"'{v}" if isinstance(v, str) and v[:1] != "" and v[0] in "=+-@" else v
                        for v in _csv_row(r)])
        return
    f = report["filters"]
    scope = ", ".join(x for x in (f"peer {f['peer']}" if f["peer"] else "",
                                  f"since {f['since_utc']}" if f["since_utc"] else "") if x)
    print(printable(f"{report['ledger']}: chain verified, {report['rows']} rows; "
                    f"{len(items)} transfers{' (' + scope + ')' if scope else ''}"), file=out)
    if not items:
        return
    verdicts = any(r.get("verdict") for r in items)
    print(f"{'started (UTC)':<20} {'role':<7} {'peer':<14} {'questioner':<12} {'status':<14} "
          f"{'granted':>11} {'questions':>9} {'samples':>7} {'bytes':>9}  "
          + (f"{'verdict':<11} " if verdicts else "") + "got / why", file=out)
    for r in items:
        g = r["granted"]
        granted = f"{g['max_questions']}/{g['max_per_class']}" if g else "-"
        if r["status"] == "failed":
            got = f"[{r['error_code']}] {_one_line(r['error_message'])}"
        else:
            got = (f"{len(r['per_class'])} classes "
                   + ",".join(f"{c}:{n}" for c, n in r["per_class"].items()))
            if r["status"] == "unacknowledged":
                got = "sent, no receipt: " + got
        print(printable(
            f"{r['started_utc']:<20} {r['role']:<7} {r['peer']:<14} {r['questioner']:<12} "
            f"{r['status']:<14} {granted:>11} {r['questions_used']:>9} {r['samples']:>7} "
            f"{r['bytes']:>9}  " + (f"{r.get('verdict') or '-':<11} " if verdicts else "") + got),
            file=out)
    t = report["totals"]
    print(f"total: {t['transfers']} transfers ({t['delivered']} delivered, {t['unacknowledged']} "
          f"sent without a receipt, {t['failed']} failed); {t['questions_used']} questions used "
          f"(failed transfers included); {t['samples_delivered']} samples of "
          f"{t['classes_delivered']} classes delivered, {t['bytes_delivered']} B", file=out)
    print("granted: T′ questions / T samples per class", file=out)
