"""Aggregation of an experiment's rows: mean ± std over students, references, forgetting.

Every function takes an :class:`~owdl_mesh.experiment.record.RunRecord` and
returns plain data; :mod:`.report` and :mod:`.plots` draw on them. Means and standard
deviations are over students, population std (ddof = 0); ``None``/NaN values are left out.

Holds
-----
:func:`mean_std`
    ``(mean, std, n)`` of the values that are present.
:func:`class_groups`
    The per-group accuracy fields, ``acc_s0 … acc_s<stages>``.
:func:`summary`, :func:`final_stage`
    One row per (scheme, T, stage) in config order; the final stage's rows by (scheme, T).
:func:`reference`, :func:`routes`
    The stage-0 floor or the supervised upper bound; both initial-model routes.
:func:`forgetting_t`, :func:`drops`, :func:`forgetting`, :func:`group_drift`
    The forgetting analysis: how much of class group g's accuracy right after stage g
    is left at the final stage (group 0, the student's own, from the stage-0 floor).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from owdl_mesh.experiment.record import RunRecord

__all__ = ["mean_std", "main_rows", "class_groups", "summary", "final_stage", "reference", "routes",
           "forgetting_t", "drops", "forgetting", "group_drift"]


def mean_std(values: list[float | None]) -> tuple[float | None, float | None, int]:
    """``(mean, population std, n)`` over the values that are neither None nor NaN.

    ``(None, None, 0)`` when none is left.
    """
    v = [float(a) for a in values if a is not None and not (isinstance(a, float) and math.isnan(a))]
    if not v:
        return None, None, 0
    return float(np.mean(v)), float(np.std(v)), len(v)


def main_rows(res: RunRecord) -> list[dict[str, Any]]:
    """The rows the main tables are made of: with ``liar`` set, those of its ``honest``
    mode when it ran, else of its first mode (the trust table shows every mode)."""
    modes = [m.strip() for m in str(res.config.get("liar") or "").partition("@")[0].split(",")
             if m.strip()]
    if not modes:
        return res.rows
    mode = "honest" if "honest" in modes else modes[0]
    return [r for r in res.rows if r.get("liar", mode) == mode]


def class_groups(res: RunRecord) -> list[str]:
    """``["acc_s0", …, "acc_s<stages>"]``: accuracy on the classes first brought at stage g."""
    return [f"acc_s{g}" for g in range(res.stages + 1)]


def summary(res: RunRecord) -> list[dict[str, Any]]:
    """Mean/std over students per (scheme, T, stage), in config order."""
    out = []
    for scheme in res.config["schemes"]:
        for t in res.config["t_values"]:
            for stage in range(1, res.stages + 1):
                sel = [r for r in main_rows(res) if r["scheme"] == scheme and r["T"] == t
                       and r["stage"] == stage]
                if not sel:
                    continue
                m, s, n = mean_std([r["top1"] for r in sel])
                row: dict[str, Any] = {"scheme": scheme, "T": t, "stage": stage, "top1_mean": m,
                                       "top1_std": s, "n": n, "failed": sum(not r["ok"] for r in sel),
                                       "error_codes": sorted({r["error_code"] for r in sel if r["error_code"]}),
                                       "reply_bytes_mean": mean_std([r["reply_bytes"] for r in sel])[0],
                                       "params_bytes_mean": mean_std([r.get("params_bytes", 0) for r in sel])[0],
                                       "bought_mean": mean_std([r["bought"] for r in sel])[0]}
                for g in class_groups(res):
                    gm, gs, _ = mean_std([r.get(g) for r in sel])
                    row[f"{g}_mean"], row[f"{g}_std"] = gm, gs
                out.append(row)
    return out


def final_stage(res: RunRecord) -> dict[tuple[str, int], dict[str, Any]]:
    """The :func:`summary` rows of the final stage, keyed by ``(scheme, T)``."""
    return {(r["scheme"], r["T"]): r for r in summary(res) if r["stage"] == res.stages}


def reference(res: RunRecord, which: str) -> dict[str, Any]:
    """Mean/std over students of the stage-0 ``floor`` or the supervised ``upper`` bound."""
    sel = [p[which] for p in res.prepared if which in p]
    m, s, n = mean_std([r["top1"] for r in sel])
    out: dict[str, Any] = {"top1_mean": m, "top1_std": s, "n": n}
    for g in class_groups(res):
        out[f"{g}_mean"], out[f"{g}_std"] = mean_std([r.get(g) for r in sel])[:2]
    return out


def routes(res: RunRecord) -> dict[str, dict[str, Any]] | None:
    """Stage-0 top-1 of both initial-model routes (when ``compare_routes`` was set)."""
    sel = [p["routes"] for p in res.prepared if "routes" in p]
    if not sel:
        return None
    return {k: dict(zip(("top1_mean", "top1_std", "n"), mean_std([r[k] for r in sel]))) for k in sel[0]}


def forgetting_t(res: RunRecord) -> int:
    """The T of the sweep nearest the config's ``forgetting_t`` (default 10; ties: the smaller)."""
    ts: list[int] = res.config["t_values"]
    want = int(res.config.get("forgetting_t", 10))
    return min(ts, key=lambda t: (abs(t - want), t))


def drops(res: RunRecord, scheme: str, t: int) -> list[tuple[int, float]]:
    """``(g, acc_g right after stage g − acc_g at the final stage)`` per student and group
    g < stages; group 0 (the student's own) is measured from the stage-0 floor."""
    last = res.stages
    out = []
    for p in res.prepared:
        rows = {r["stage"]: r for r in main_rows(res)
                if r["student"] == p["student"] and r["scheme"] == scheme and r["T"] == t}
        if last not in rows:
            continue
        for g in range(last):
            before = p["floor"].get(f"acc_s{g}") if g == 0 else rows.get(g, {}).get(f"acc_s{g}")
            after = rows[last].get(f"acc_s{g}")
            if before is not None and after is not None:
                out.append((g, before - after))
    return out


def forgetting(res: RunRecord, scheme: str, t: int) -> float | None:
    """Mean over groups g < stages of acc_g(stage g) − acc_g(final stage), over students.

    Group g holds the classes first brought at stage g; group 0 (the student's own) is
    measured from the stage-0 floor. In accuracy units (0.05 = 5 points); 0 = nothing
    forgotten, negative = improved later.
    """
    vals = [d for _, d in drops(res, scheme, t)]
    return float(np.mean(vals)) if vals else None


def group_drift(res: RunRecord, scheme: str, t: int) -> dict[int, float] | None:
    """Per class group g < stages: acc_g right after stage g − acc_g at the final stage
    (mean over students; group 0 from the stage-0 floor), in accuracy units."""
    out: dict[int, list[float]] = {}
    for g, d in drops(res, scheme, t):
        out.setdefault(g, []).append(d)
    return {g: float(np.mean(v)) for g, v in sorted(out.items())} if out else None
