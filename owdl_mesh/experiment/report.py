"""The experiment's text report: the printed tables, the paper's claims, the quality targets.

Every function takes an :class:`~owdl_mesh.experiment.record.RunRecord` and reads
its numbers through :mod:`.aggregation`. Percentages are top-1 accuracy × 100, shown as
``mean ± std`` over students.

Holds
-----
:func:`table`
    The whole printed report (``owdl experiment``): top-1 per scheme × T × stage, bytes per
    transfer, failures, floor, upper bound, routes, forgetting, claims, targets, wall time.
:func:`forgetting_table`
    Final-stage top-1 by the stage that first brought the class, at :func:`~.aggregation.forgetting_t`.
:func:`claims`, :func:`claims_text`
    The paper's claims, each judged by a rule fixed before looking (docs/results.md).
:func:`targets`, :func:`targets_text`
    The quality targets of the data-free schemes in :data:`TARGET_SCHEMES` (docs/results.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from owdl_mesh.experiment.aggregation import (
    class_groups,
    final_stage,
    forgetting,
    forgetting_t,
    group_drift,
    main_rows,
    mean_std,
    reference,
    routes,
    summary,
)
from owdl_mesh.experiment.record import RunRecord

__all__ = ["TARGET_SCHEMES", "T1_BAR", "T10_BAR", "LONG_LIFE_BAR", "fmt_pct", "table",
           "forgetting_table", "trust_table", "claims", "claims_text", "smoke_run", "targets", "targets_text"]

#: Data-free schemes the quality targets (docs/results.md) are judged for, when run.
TARGET_SCHEMES: tuple[str, ...] = ("lookalike",)
#: The schemes of the paper's ordering claim, best first.
_ORDER = ("replay", "mixup", "entropy", "rr")


def fmt_pct(m: float | None, s: float | None) -> str:
    """``"mean ± std"`` in percent (``"—"`` when there is no mean)."""
    return "—" if m is None else f"{100 * m:5.1f} ± {100 * (s or 0):4.1f}"


# -- tables ---------------------------------------------------------------------------------
def table(res: RunRecord) -> str:
    """The printed table: top-1 (%) mean ± std over students per scheme × T × stage."""
    stages = range(1, res.stages + 1)
    head = ["scheme", "T"] + [f"stage {i} top-1 %" for i in stages] + ["bytes/transfer", "failed"]
    lines = []
    summ = {(r["scheme"], r["T"], r["stage"]): r for r in summary(res)}
    for scheme in res.config["schemes"]:
        for t in res.config["t_values"]:
            cells = [scheme, str(t)]
            fails, byts = 0, []
            for i in stages:
                r = summ.get((scheme, t, i))
                cells.append(fmt_pct(r["top1_mean"], r["top1_std"]) if r else "—")
                if r:
                    fails += r["failed"]
                    if r["reply_bytes_mean"] is not None:
                        byts.append(r["reply_bytes_mean"])
            cells.append(f"{np.mean(byts):,.0f}" if byts else "—")
            cells.append(str(fails))
            lines.append(cells)
    widths = [max(len(h), *(len(c[i]) for c in lines)) for i, h in enumerate(head)]

    def fmt_row(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    out = [fmt_row(head), "  ".join("-" * w for w in widths)]
    out += [fmt_row(c) for c in lines]
    out.append("")
    out += _references_text(res)
    out.append(forgetting_table(res))
    out.append(trust_table(res))
    text = claims_text(res)
    if text:
        smaller = smoke_run(res)
        out.append("paper's claims on this run:" if smaller is None else
                   f"paper's claims on this run — {smaller}, so its numbers are not expected to "
                   f"meet them; a claim that does not hold here says nothing about the paper "
                   f"(the full `owdl experiment` is the run they are judged on, docs/results.md):")
        out.append(text)
    text = targets_text(res)
    if text:
        out.append("quality targets (issue 22) on this run:")
        out.append(text)
    out.append(f"wall time: {res.wall_s:.1f} s")
    return "\n".join(out)


def smoke_run(res: RunRecord) -> str | None:
    """How this run is smaller than the full ``owdl experiment`` the claims are judged on
    (another world, fewer students: ``--quick`` is both), or ``None`` when it is not."""
    from owdl_mesh.experiment.config import ExperimentConfig

    full = ExperimentConfig().to_dict()
    world, students = res.config.get("world"), res.config.get("students")
    why = []
    if world is not None and world != full["world"]:
        why.append("a smaller world" if world.get("views_per_class", 0) < full["world"]["views_per_class"]
                   else "another world")
    if students is not None and len(students) < len(full["students"]):
        why.append(f"{len(students)} of the full run's {len(full['students'])} students")
    return f"a smoke run ({', '.join(why)})" if why else None


def _references_text(res: RunRecord) -> list[str]:
    """The lines under the table: the floor, the upper bound and the routes (when run)."""
    fl, ub = reference(res, "floor"), reference(res, "upper")
    out = [f"stage-0 floor (student's own data): {fmt_pct(fl['top1_mean'], fl['top1_std'])} % "
           f"top-1 over {fl['n']} students"]
    if ub["n"]:
        out.append(f"upper bound (supervised, all robots' real data): {fmt_pct(ub['top1_mean'], ub['top1_std'])} %")
    rts = routes(res)
    if rts:
        out.append("initial-model routes (stage-0 top-1): " + ", ".join(
            f"{k} {fmt_pct(v['top1_mean'], v['top1_std'])} %" for k, v in rts.items()))
    return out


def forgetting_table(res: RunRecord) -> str:
    """Stage-final top-1 (%) per scheme on the classes first learned at each stage g."""
    t = forgetting_t(res)
    summ = {(r["scheme"], r["T"], r["stage"]): r for r in summary(res)}
    groups = class_groups(res)
    lines = [f"forgetting at stage {res.stages}, T = {t}: top-1 % on classes first learned at stage g"]
    lines.append("scheme".ljust(10) + "".join(f"{'stage ' + g[-1]:>16}" for g in groups))
    for scheme in res.config["schemes"]:
        r = summ.get((scheme, t, res.stages))
        if r is None:
            continue
        lines.append(scheme.ljust(10) + "".join(f"{fmt_pct(r[g + '_mean'], r[g + '_std']):>16}" for g in groups))
    return "\n".join(lines)


def trust_table(res: RunRecord) -> str:
    """The students' trust verdicts per scheme × T (and liar mode): with ``liar`` set, the
    final top-1 (%) on the honest robots' classes (the student's and the other teachers')
    and overall, and the verdicts at the liar's stage; else the verdicts of every stage."""
    liar = str(res.config.get("liar") or "")
    modes_text, _, lie_stage = liar.partition("@")
    modes = [m.strip() for m in modes_text.split(",") if m.strip()] or [""]
    title = f"teacher {lie_stage} lies" if liar else "every teacher honest"
    lines = [f"trust checks ({title}):"]
    head = "scheme".ljust(10) + f"{'T':>5}" + (
        f"{'liar':>10}{'honest classes %':>18}{'overall %':>16}" if liar else "")
    lines.append(head + "   verdicts accept / down-weight / refuse" +
                 (f" at stage {lie_stage}" if liar else ", every stage"))
    for scheme in res.config["schemes"]:
        for t in res.config["t_values"]:
            for mode in modes:
                sel = [r for r in res.rows if r["scheme"] == scheme and r["T"] == t
                       and r.get("liar", "") == mode]
                if not sel:
                    continue
                fin = [max((r for r in sel if r["student"] == s), key=lambda r: r["stage"])
                       for s in sorted({r["student"] for r in sel})]
                judged = [r for r in sel if r.get("verdict") and (not liar or str(r["stage"]) == lie_stage)]
                counts = [sum(r["verdict"] == v for r in judged) for v in ("accept", "down-weight", "refuse")]
                cells = scheme.ljust(10) + f"{t:>5}"
                if liar:
                    hm, hs, _ = mean_std([r.get("acc_honest") for r in fin])
                    om, os_, _ = mean_std([r["top1"] for r in fin])
                    cells += f"{mode:>10}{fmt_pct(hm, hs):>18}{fmt_pct(om, os_):>16}"
                lines.append(cells + f"   {counts[0]} / {counts[1]} / {counts[2]}")
    return "\n".join(lines)


# -- the paper's claims ---------------------------------------------------------------------
def claims(res: RunRecord) -> list[dict[str, Any]]:
    """The paper's claims, each judged on this run by a rule fixed before looking (see docs/results.md).

    All on the final stage's top-1 (mean over students). Returns ``[{claim, rule, holds,
    numbers}]``; ``holds`` is None when a scheme the claim needs was not run.
    """
    top1 = {key: r["top1_mean"] for key, r in final_stage(res).items()}
    ts = list(res.config["t_values"])
    have = set(res.config["schemes"])
    out: list[dict[str, Any]] = []
    if set(_ORDER) <= have:
        out.append(_claim_order(top1, ts))
    if {"entropy", "rr"} <= have:
        out += _claims_entropy_vs_rr(top1, ts)
    if "random" in have:
        out.append(_claim_random_fails(res, top1, ts))
    out += _claims_forgetting(res, have)
    return out


def _claim_order(top1: dict[tuple[str, int], float], ts: list[int]) -> dict[str, Any]:
    """``replay`` > ``mixup`` > ``entropy`` > ``rr``, on the final top-1 averaged over the T sweep."""
    means = {s: float(np.mean([top1[(s, t)] for t in ts])) for s in _ORDER}
    per_t = sum(top1[("replay", t)] > top1[("mixup", t)] > top1[("entropy", t)] > top1[("rr", t)]
                for t in ts)
    return {"claim": "replay > mixup > entropy > rr",
            "rule": "strict order of stage-final top-1 averaged over the T sweep",
            "holds": means["replay"] > means["mixup"] > means["entropy"] > means["rr"],
            "numbers": {**{s: round(100 * v, 1) for s, v in means.items()},
                        "T values where the full order holds": f"{per_t}/{len(ts)}"}}


def _claims_entropy_vs_rr(top1: dict[tuple[str, int], float], ts: list[int]) -> list[dict[str, Any]]:
    """``entropy`` >= ``rr`` at every T, and by much more at small T than at large T."""
    gaps = {t: top1[("entropy", t)] - top1[("rr", t)] for t in ts}
    k = max(1, len(ts) // 3)
    small, large = float(np.mean([gaps[t] for t in ts[:k]])), float(np.mean([gaps[t] for t in ts[-k:]]))
    return [{"claim": "entropy >= rr at every T",
             "rule": "entropy's top-1 >= rr's at each T (0.5-point tolerance)",
             "holds": all(g >= -0.005 for g in gaps.values()),
             "numbers": {f"T={t}": round(100 * g, 1) for t, g in gaps.items()}},
            {"claim": "entropy much better than rr at small T",
             "rule": f"mean gap over the {k} smallest T > 0 and > mean gap over the {k} largest T",
             "holds": small > 0 and small > large,
             "numbers": {"gap small T (points)": round(100 * small, 1),
                         "gap large T (points)": round(100 * large, 1)}}]


def _claim_random_fails(res: RunRecord, top1: dict[tuple[str, int], float],
                        ts: list[int]) -> dict[str, Any]:
    """``random``'s best final top-1 over T is within 2 points of the stage-0 floor."""
    floor = reference(res, "floor")["top1_mean"]
    best = max(top1[("random", t)] for t in ts)
    return {"claim": "random fails",
            "rule": "random's best top-1 over T is within 2 points of the stage-0 floor (or below)",
            "holds": best <= floor + 0.02,
            "numbers": {"random best": round(100 * best, 1), "floor": round(100 * floor, 1)}}


def _claims_forgetting(res: RunRecord, have: set[str]) -> list[dict[str, Any]]:
    """``replay`` barely forgets; ``mixup`` forgets least of the non-replay schemes that were run."""
    last = res.stages
    t = forgetting_t(res)
    out: list[dict[str, Any]] = []
    if "replay" in have:
        r = forgetting(res, "replay", t)
        out.append({"claim": "replay barely forgets",
                    "rule": f"forgetting (top-1 on old classes right after learning them − at stage {last}, "
                            f"mean over groups), T={t}, <= 5 points",
                    "holds": None if r is None else r <= 0.05,
                    "numbers": {"replay forgetting (points)": None if r is None else round(100 * r, 1)}})
    rest = [s for s in ("entropy", "rr", "random") if s in have]
    if "mixup" in have and rest:
        fg = {s: forgetting(res, s, t) for s in ["mixup"] + rest}
        known = {s: v for s, v in fg.items() if v is not None}
        ok = len(known) == len(fg)
        out.append({"claim": "mixup forgets least of the rest",
                    "rule": f"mixup's forgetting (T={t}) < that of " + ", ".join(rest),
                    "holds": (all(known["mixup"] < known[s] for s in rest) if ok else None),
                    "numbers": {f"{s} forgetting (points)": None if v is None else round(100 * v, 1)
                                for s, v in fg.items()}})
    return out


def claims_text(res: RunRecord) -> str:
    """One line per claim: holds / does not hold / n/a, its numbers and its rule."""
    lines = []
    for c in claims(res):
        mark = {True: "holds", False: "does not hold", None: "n/a"}[c["holds"]]
        nums = ", ".join(f"{k} {v}" for k, v in c["numbers"].items())
        lines.append(f"- {c['claim']}: {mark} ({nums}; rule: {c['rule']})")
    return "\n".join(lines)


# -- the quality targets --------------------------------------------------------------------
#: Issue 22's bar at T = 1 per teacher type, as a fraction of the supervised upper bound.
T1_BAR = {"mlp": 0.93, "retrieval": 0.85, "label": 0.85}
#: The bar at T = 10 for a probs (``mlp``) teacher, and after a long life (more than three
#: stages) at T = 5.
T10_BAR, LONG_LIFE_BAR = 0.97, 0.90


def targets(res: RunRecord) -> list[dict[str, Any]]:
    """The quality targets of a data-free scheme (issue 22's; docs/results.md), by rules fixed before the final run.

    On the final stage, means over students; UB is the supervised upper bound (and UB on a
    class group, its accuracy on those classes). Up to three stages: (1) ≥ ``T1_BAR`` of the
    teacher type × UB at T = 1; (2) a probs teacher ≥ 0.97 × UB at T = 10. More than three
    stages (a long life): (1′) ≥ 0.90 × UB at T = 5; (2′) the final stage's wall time
    within 2× stage 1's. Always: (3) ≥ replay at every T of the sweep (no tolerance); (4) at
    T = 10 (T = 5 in a long life) the student's own classes within 5 points of the upper
    bound on them, and (5) every teacher's classes within 10 points of their accuracy right
    after the stage that brought them. A rule whose inputs were not run is left out. The
    schemes judged are ``res.TARGET_SCHEMES`` (default :data:`TARGET_SCHEMES`).
    """
    summ = final_stage(res)
    ts = list(res.config["t_values"])
    upper = reference(res, "upper")
    ub = upper["top1_mean"]
    long_life = res.stages > 3
    kind = res.config.get("teacher_type", "mlp")
    bars = [(5, LONG_LIFE_BAR)] if long_life else [(1, T1_BAR.get(kind, 0.85))]
    if not long_life and kind == "mlp":
        bars.append((10, T10_BAR))
    group_t = 5 if long_life else 10
    out: list[dict[str, Any]] = []
    for s in res.TARGET_SCHEMES:
        if s not in res.config["schemes"]:
            continue
        for t, frac in bars:
            if ub is not None and (s, t) in summ:
                a = summ[(s, t)]["top1_mean"]
                out.append({"scheme": s, "target": f">= {frac:.2f} x upper bound at T={t}",
                            "holds": a >= frac * ub,
                            "numbers": {"top-1": round(100 * a, 1), "x UB": round(a / ub, 3),
                                        "needed": round(100 * frac * ub, 1)}})
        if long_life:
            ratio = _stage_time_ratio(res, s, group_t)
            if ratio is not None:
                out.append({"scheme": s, "target": f"T={group_t}: stage {res.stages} time within 2x stage 1's",
                            "holds": ratio <= 2.0, "numbers": {"ratio": round(ratio, 2)}})
        if "replay" in res.config["schemes"]:
            gaps = {t: summ[(s, t)]["top1_mean"] - summ[("replay", t)]["top1_mean"]
                    for t in ts if (s, t) in summ and ("replay", t) in summ}
            if gaps:
                out.append({"scheme": s, "target": ">= replay at every T",
                            "holds": all(g >= 0 for g in gaps.values()),
                            "numbers": {f"T={t}": round(100 * g, 1) for t, g in gaps.items()}})
        if group_t not in ts:
            continue
        own, own_ub = summ.get((s, group_t), {}).get("acc_s0_mean"), upper.get("acc_s0_mean")
        if own is not None and own_ub is not None:
            out.append({"scheme": s, "target": f"T={group_t}: own classes within 5 points of the upper bound on them",
                        "holds": own >= own_ub - 0.05,
                        "numbers": {"own": round(100 * own, 1), "upper bound on them": round(100 * own_ub, 1),
                                    "gap": round(100 * (own - own_ub), 1)}})
        drift = {g: d for g, d in (group_drift(res, s, group_t) or {}).items() if g > 0}
        if drift:
            out.append({"scheme": s,
                        "target": f"T={group_t}: teachers' classes within 10 points of right after their stage",
                        "holds": all(d <= 0.10 for d in drift.values()),
                        "numbers": {f"group {g} drop": round(100 * d, 1) for g, d in drift.items()}})
    return out


def _stage_time_ratio(res: RunRecord, scheme: str, t: int) -> float | None:
    """Mean over students of the final stage's ``wall_s`` ÷ stage 1's, at ``T = t``."""
    ratios = []
    for p in res.prepared:
        walls = {r["stage"]: r.get("wall_s") for r in main_rows(res)
                 if r["student"] == p["student"] and r["scheme"] == scheme and r["T"] == t}
        first, last = walls.get(1), walls.get(res.stages)
        if first and last is not None:
            ratios.append(last / first)
    return float(np.mean(ratios)) if ratios else None


def targets_text(res: RunRecord) -> str:
    """One line per target: met / missed and its numbers."""
    lines = []
    for c in targets(res):
        mark = "met" if c["holds"] else "missed"
        nums = ", ".join(f"{k} {v}" for k, v in c["numbers"].items())
        lines.append(f"- {c['scheme']} {c['target']}: {mark} ({nums})")
    return "\n".join(lines)
