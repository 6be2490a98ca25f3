"""Results of the experiment: rows, summaries (mean ± std over students), table, files, plots.

Row fields (one per student × scheme × T × stage): ``student scheme T stage teacher ok
error_code top1 acc_s0 … acc_s<stages> bought self_replay train_size reply_bytes
questions_used wall_s``. ``acc_s<g>`` is the stage-g accuracy on the test views of the
classes first brought at stage g (0 = the student's own), the forgetting analysis;
``reply_bytes`` is ``SampleSet.count_bytes`` of the reply with the run's codec;
``params_bytes`` the questioner parameters sent with the request (the ``lookalike`` view
prior), msgpack-encoded as on the wire. Standard
deviations are population std (ddof = 0) over students.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


__all__ = ["ExperimentResults"]

_CSV_FIELDS_HEAD = ["student", "scheme", "T", "stage", "teacher", "ok", "error_code", "top1"]
_CSV_FIELDS_TAIL = ["bought", "self_replay", "train_size", "reply_bytes", "params_bytes",
                    "questions_used", "wall_s"]


def _ms(values: list[float | None]) -> tuple[float | None, float | None, int]:
    v = [float(a) for a in values if a is not None and not (isinstance(a, float) and math.isnan(a))]
    if not v:
        return None, None, 0
    return float(np.mean(v)), float(np.std(v)), len(v)


def _fmt(m: float | None, s: float | None) -> str:
    return "—" if m is None else f"{100 * m:5.1f} ± {100 * (s or 0):4.1f}"


@dataclass
class ExperimentResults:
    """What :func:`~owdl_mesh.experiment.run_experiment` returns (JSON-ready fields)."""

    config: dict[str, Any]
    prepared: list[dict[str, Any]]
    rows: list[dict[str, Any]]
    wall_s: float

    @property
    def stages(self) -> int:
        return int(self.config["stages"])

    def _groups(self) -> list[str]:
        return [f"acc_s{g}" for g in range(self.stages + 1)]

    # -- summaries --------------------------------------------------------------------------
    def summary(self) -> list[dict[str, Any]]:
        """Mean/std over students per (scheme, T, stage), in config order."""
        out = []
        for scheme in self.config["schemes"]:
            for t in self.config["t_values"]:
                for stage in range(1, self.stages + 1):
                    sel = [r for r in self.rows if r["scheme"] == scheme and r["T"] == t and r["stage"] == stage]
                    if not sel:
                        continue
                    m, s, n = _ms([r["top1"] for r in sel])
                    row: dict[str, Any] = {"scheme": scheme, "T": t, "stage": stage, "top1_mean": m,
                                           "top1_std": s, "n": n, "failed": sum(not r["ok"] for r in sel),
                                           "error_codes": sorted({r["error_code"] for r in sel if r["error_code"]}),
                                           "reply_bytes_mean": _ms([r["reply_bytes"] for r in sel])[0],
                                           "params_bytes_mean": _ms([r.get("params_bytes", 0) for r in sel])[0],
                                           "bought_mean": _ms([r["bought"] for r in sel])[0]}
                    for g in self._groups():
                        gm, gs, _ = _ms([r.get(g) for r in sel])
                        row[f"{g}_mean"], row[f"{g}_std"] = gm, gs
                    out.append(row)
        return out

    def reference(self, which: str) -> dict[str, Any]:
        """Mean/std over students of the stage-0 ``floor`` or the supervised ``upper`` bound."""
        sel = [p[which] for p in self.prepared if which in p]
        m, s, n = _ms([r["top1"] for r in sel])
        out: dict[str, Any] = {"top1_mean": m, "top1_std": s, "n": n}
        for g in self._groups():
            out[f"{g}_mean"], out[f"{g}_std"] = _ms([r.get(g) for r in sel])[:2]
        return out

    def routes(self) -> dict[str, dict[str, Any]] | None:
        """Stage-0 top-1 of both initial-model routes (when ``compare_routes`` was set)."""
        sel = [p["routes"] for p in self.prepared if "routes" in p]
        if not sel:
            return None
        return {k: dict(zip(("top1_mean", "top1_std", "n"), _ms([r[k] for r in sel]))) for k in sel[0]}

    # -- text -------------------------------------------------------------------------------
    def table(self) -> str:
        """The printed table: top-1 (%) mean ± std over students per scheme × T × stage."""
        stages = range(1, self.stages + 1)
        head = ["scheme", "T"] + [f"stage {i} top-1 %" for i in stages] + ["bytes/transfer", "failed"]
        lines = []
        summ = {(r["scheme"], r["T"], r["stage"]): r for r in self.summary()}
        for scheme in self.config["schemes"]:
            for t in self.config["t_values"]:
                cells = [scheme, str(t)]
                fails, byts = 0, []
                for i in stages:
                    r = summ.get((scheme, t, i))
                    cells.append(_fmt(r["top1_mean"], r["top1_std"]) if r else "—")
                    if r:
                        fails += r["failed"]
                        if r["reply_bytes_mean"] is not None:
                            byts.append(r["reply_bytes_mean"])
                cells.append(f"{np.mean(byts):,.0f}" if byts else "—")
                cells.append(str(fails))
                lines.append(cells)
        fl, ub = self.reference("floor"), self.reference("upper")
        widths = [max(len(h), *(len(c[i]) for c in lines)) for i, h in enumerate(head)]

        def fmt_row(cells: list[str]) -> str:
            return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))

        out = [fmt_row(head), "  ".join("-" * w for w in widths)]
        out += [fmt_row(c) for c in lines]
        out.append("")
        out.append(f"stage-0 floor (student's own data): {_fmt(fl['top1_mean'], fl['top1_std'])} % "
                   f"top-1 over {fl['n']} students")
        if ub["n"]:
            out.append(f"upper bound (supervised, all robots' real data): {_fmt(ub['top1_mean'], ub['top1_std'])} %")
        routes = self.routes()
        if routes:
            out.append("initial-model routes (stage-0 top-1): " + ", ".join(
                f"{k} {_fmt(v['top1_mean'], v['top1_std'])} %" for k, v in routes.items()))
        out.append(self.forgetting_table())
        claims = self.claims_text()
        if claims:
            out.append("paper's claims on this run:")
            out.append(claims)
        targets = self.targets_text()
        if targets:
            out.append("quality targets (issue 9) on this run:")
            out.append(targets)
        out.append(f"wall time: {self.wall_s:.1f} s")
        return "\n".join(out)

    def forgetting_t(self) -> int:
        ts = self.config["t_values"]
        want = int(self.config.get("forgetting_t", 10))
        return min(ts, key=lambda t: (abs(t - want), t))

    def forgetting_table(self) -> str:
        t = self.forgetting_t()
        summ = {(r["scheme"], r["T"], r["stage"]): r for r in self.summary()}
        groups = self._groups()
        lines = [f"forgetting at stage {self.stages}, T = {t}: top-1 % on classes first learned at stage g"]
        lines.append("scheme".ljust(10) + "".join(f"{'stage ' + g[-1]:>16}" for g in groups))
        for scheme in self.config["schemes"]:
            r = summ.get((scheme, t, self.stages))
            if r is None:
                continue
            lines.append(scheme.ljust(10) + "".join(f"{_fmt(r[g + '_mean'], r[g + '_std']):>16}" for g in groups))
        return "\n".join(lines)

    # -- the paper's claims -----------------------------------------------------------------
    def _drops(self, scheme: str, t: int) -> list[tuple[int, float]]:
        """``(g, acc_g right after stage g − acc_g at the final stage)`` per student and group
        g < stages; group 0 (the student's own) is measured from the stage-0 floor."""
        last = self.stages
        out = []
        for p in self.prepared:
            rows = {r["stage"]: r for r in self.rows
                    if r["student"] == p["student"] and r["scheme"] == scheme and r["T"] == t}
            if last not in rows:
                continue
            for g in range(last):
                before = p["floor"].get(f"acc_s{g}") if g == 0 else rows.get(g, {}).get(f"acc_s{g}")
                after = rows[last].get(f"acc_s{g}")
                if before is not None and after is not None:
                    out.append((g, before - after))
        return out

    def forgetting(self, scheme: str, t: int) -> float | None:
        """Mean over groups g < stages of acc_g(stage g) − acc_g(final stage), over students.

        Group g holds the classes first brought at stage g; group 0 (the student's own) is
        measured from the stage-0 floor. In accuracy units (0.05 = 5 points); 0 = nothing
        forgotten, negative = improved later.
        """
        vals = [d for _, d in self._drops(scheme, t)]
        return float(np.mean(vals)) if vals else None

    def claims(self) -> list[dict[str, Any]]:
        """The paper's claims, each judged on this run by a rule fixed before looking (see docs/results.md).

        All on the final stage's top-1 (mean over students). Returns ``[{claim, rule, holds,
        numbers}]``; ``holds`` is None when a scheme the claim needs was not run.
        """
        last = self.stages
        summ = {(r["scheme"], r["T"]): r for r in self.summary() if r["stage"] == last}
        ts = list(self.config["t_values"])
        have = set(self.config["schemes"])

        def acc(s: str, t: int) -> float:
            return summ[(s, t)]["top1_mean"]

        def mean_over_t(s: str) -> float:
            return float(np.mean([acc(s, t) for t in ts]))

        out: list[dict[str, Any]] = []

        def need(*schemes: str) -> bool:
            return set(schemes) <= have

        order = ["replay", "mixup", "entropy", "rr"]
        if need(*order):
            means = {s: mean_over_t(s) for s in order}
            per_t = sum(acc("replay", t) > acc("mixup", t) > acc("entropy", t) > acc("rr", t) for t in ts)
            out.append({"claim": "replay > mixup > entropy > rr",
                        "rule": "strict order of stage-final top-1 averaged over the T sweep",
                        "holds": means["replay"] > means["mixup"] > means["entropy"] > means["rr"],
                        "numbers": {**{s: round(100 * v, 1) for s, v in means.items()},
                                    "T values where the full order holds": f"{per_t}/{len(ts)}"}})
        if need("entropy", "rr"):
            gaps = {t: acc("entropy", t) - acc("rr", t) for t in ts}
            k = max(1, len(ts) // 3)
            small, large = float(np.mean([gaps[t] for t in ts[:k]])), float(np.mean([gaps[t] for t in ts[-k:]]))
            out.append({"claim": "entropy >= rr at every T",
                        "rule": "entropy's top-1 >= rr's at each T (0.5-point tolerance)",
                        "holds": all(g >= -0.005 for g in gaps.values()),
                        "numbers": {f"T={t}": round(100 * g, 1) for t, g in gaps.items()}})
            out.append({"claim": "entropy much better than rr at small T",
                        "rule": f"mean gap over the {k} smallest T > 0 and > mean gap over the {k} largest T",
                        "holds": small > 0 and small > large,
                        "numbers": {"gap small T (points)": round(100 * small, 1),
                                    "gap large T (points)": round(100 * large, 1)}})
        if need("random"):
            floor = self.reference("floor")["top1_mean"]
            best = max(acc("random", t) for t in ts)
            out.append({"claim": "random fails",
                        "rule": "random's best top-1 over T is within 2 points of the stage-0 floor (or below)",
                        "holds": best <= floor + 0.02,
                        "numbers": {"random best": round(100 * best, 1), "floor": round(100 * floor, 1)}})
        t = self.forgetting_t()
        if need("replay"):
            r = self.forgetting("replay", t)
            out.append({"claim": "replay barely forgets",
                        "rule": f"forgetting (top-1 on old classes right after learning them − at stage {last}, "
                                f"mean over groups), T={t}, <= 5 points",
                        "holds": None if r is None else r <= 0.05,
                        "numbers": {"replay forgetting (points)": None if r is None else round(100 * r, 1)}})
        rest = [s for s in ("entropy", "rr", "random") if s in have]
        if need("mixup") and rest:
            fg = {s: self.forgetting(s, t) for s in ["mixup"] + rest}
            ok = all(v is not None for v in fg.values())
            out.append({"claim": "mixup forgets least of the rest",
                        "rule": f"mixup's forgetting (T={t}) < that of " + ", ".join(rest),
                        "holds": (all(fg["mixup"] < fg[s] for s in rest) if ok else None),
                        "numbers": {f"{s} forgetting (points)": None if v is None else round(100 * v, 1)
                                    for s, v in fg.items()}})
        return out

    def group_drift(self, scheme: str, t: int) -> dict[int, float] | None:
        """Per class group g < stages: acc_g right after stage g − acc_g at the final stage
        (mean over students; group 0 from the stage-0 floor), in accuracy units."""
        out: dict[int, list[float]] = {}
        for g, d in self._drops(scheme, t):
            out.setdefault(g, []).append(d)
        return {g: float(np.mean(v)) for g, v in sorted(out.items())} if out else None

    #: Data-free schemes the quality targets are judged for (issue 9), when run.
    TARGET_SCHEMES = ("lookalike",)

    def targets(self) -> list[dict[str, Any]]:
        """The quality targets of a data-free scheme (issue 9), by rules fixed before the final run.

        On the final stage's top-1, mean over students: (1) ≥ 0.75 × the upper bound at
        T = 1; (2) ≥ 0.95 × the upper bound at T = 10; (3) ≥ replay at every T ≥ 2 of the
        sweep (no tolerance); (4) at T = 10 the student's own classes within 5 points of
        their stage-0 accuracy and every teacher's classes within 10 points of their
        accuracy right after the stage that brought them. A rule whose inputs were not run
        is left out.
        """
        last = self.stages
        summ = {(r["scheme"], r["T"]): r for r in self.summary() if r["stage"] == last}
        ts = list(self.config["t_values"])
        ub = self.reference("upper")["top1_mean"]
        out: list[dict[str, Any]] = []
        for s in self.TARGET_SCHEMES:
            if s not in self.config["schemes"]:
                continue
            for t, frac in ((1, 0.75), (10, 0.95)):
                if ub is not None and (s, t) in summ:
                    a = summ[(s, t)]["top1_mean"]
                    out.append({"scheme": s, "target": f">= {frac:.2f} x upper bound at T={t}",
                                "holds": a >= frac * ub,
                                "numbers": {"top-1": round(100 * a, 1), "x UB": round(a / ub, 3),
                                            "needed": round(100 * frac * ub, 1)}})
            if "replay" in self.config["schemes"]:
                gaps = {t: summ[(s, t)]["top1_mean"] - summ[("replay", t)]["top1_mean"]
                        for t in ts if t >= 2 and (s, t) in summ and ("replay", t) in summ}
                if gaps:
                    out.append({"scheme": s, "target": ">= replay at every T >= 2",
                                "holds": all(g >= 0 for g in gaps.values()),
                                "numbers": {f"T={t}": round(100 * g, 1) for t, g in gaps.items()}})
            drift = self.group_drift(s, 10) if 10 in ts else None
            if drift:
                ok = all(d <= (0.05 if g == 0 else 0.10) for g, d in drift.items())
                out.append({"scheme": s, "target": "T=10: own classes within 5 points, teachers' within 10",
                            "holds": ok, "numbers": {f"group {g} drop": round(100 * d, 1)
                                                     for g, d in drift.items()}})
        return out

    def targets_text(self) -> str:
        lines = []
        for c in self.targets():
            mark = "met" if c["holds"] else "missed"
            nums = ", ".join(f"{k} {v}" for k, v in c["numbers"].items())
            lines.append(f"- {c['scheme']} {c['target']}: {mark} ({nums})")
        return "\n".join(lines)

    def claims_text(self) -> str:
        lines = []
        for c in self.claims():
            mark = {True: "holds", False: "does not hold", None: "n/a"}[c["holds"]]
            nums = ", ".join(f"{k} {v}" for k, v in c["numbers"].items())
            lines.append(f"- {c['claim']}: {mark} ({nums}; rule: {c['rule']})")
        return "\n".join(lines)

    # -- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"format": "owdl.experiment", "version": 1, "config": self.config,
                "wall_s": self.wall_s, "floor": self.reference("floor"), "upper": self.reference("upper"),
                "routes": self.routes(), "claims": self.claims(), "targets": self.targets(), "summary": self.summary(), "prepared": self.prepared,
                "rows": self.rows}

    def write_json(self, path: str | Path) -> Path:
        from owdl_mesh.localizers.model_file import atomic_write

        data = json.dumps(self.to_dict(), indent=1, sort_keys=False).encode()
        return atomic_write(path, lambda f: f.write(data))

    def write_csv(self, path: str | Path) -> Path:
        fields = _CSV_FIELDS_HEAD + self._groups() + _CSV_FIELDS_TAIL
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            w.writeheader()
            for r in self.rows:
                w.writerow(r)
        return p

    @classmethod
    def read_json(cls, path: str | Path) -> "ExperimentResults":
        d = json.loads(Path(path).read_text())
        return cls(config=d["config"], prepared=d["prepared"], rows=d["rows"], wall_s=d["wall_s"])

    # -- plots ------------------------------------------------------------------------------
    def plot(self, out_dir: str | Path) -> list[Path]:
        """Draw ``top1_vs_T.png``, ``forgetting.png`` and ``top1_vs_bytes.png`` (matplotlib Agg)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        summ = self.summary()
        last = self.stages
        paths = []
        fl, ub = self.reference("floor"), self.reference("upper")

        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        for scheme in self.config["schemes"]:
            rs = [r for r in summ if r["scheme"] == scheme and r["stage"] == last and r["top1_mean"] is not None]
            if rs:
                ax.errorbar([r["T"] for r in rs], [100 * r["top1_mean"] for r in rs],
                            yerr=[100 * r["top1_std"] for r in rs], marker="o", capsize=3, label=scheme)
        if fl["top1_mean"] is not None:
            ax.axhline(100 * fl["top1_mean"], color="grey", ls=":", label="stage-0 floor")
        if ub["top1_mean"] is not None:
            ax.axhline(100 * ub["top1_mean"], color="black", ls="--", label="upper bound")
        ax.set_xscale("log")
        ts = list(self.config["t_values"])
        ax.set_xticks(ts, [str(t) for t in ts])
        ax.minorticks_off()
        ax.set_xlabel("T (samples per class bought from each teacher)")
        ax.set_ylabel(f"top-1 accuracy after stage {last} (%)")
        ax.set_title(f"Top-1 vs KT cost (mean ± std over {len(self.prepared)} students)")
        paths.append(_finish(fig, ax, out / "top1_vs_T.png"))

        t = self.forgetting_t()
        groups = self._groups()
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        schemes = [s for s in self.config["schemes"]
                   if any(r["scheme"] == s and r["T"] == t and r["stage"] == last for r in summ)]
        width = 0.8 / max(1, len(groups))
        for gi, g in enumerate(groups):
            vals, errs = [], []
            for s in schemes:
                r = next(r for r in summ if r["scheme"] == s and r["T"] == t and r["stage"] == last)
                vals.append(100 * (r[g + "_mean"] or 0.0))
                errs.append(100 * (r[g + "_std"] or 0.0))
            xs = np.arange(len(schemes)) + (gi - (len(groups) - 1) / 2) * width
            ax.bar(xs, vals, width, yerr=errs, capsize=2, label=f"classes of stage {g[-1]}")
        ax.set_xticks(np.arange(len(schemes)), schemes)
        ax.set_ylabel(f"top-1 at stage {last} (%)")
        ax.set_title(f"Forgetting: stage-{last} top-1 by the stage that brought the class (T = {t})", fontsize=10)
        paths.append(_finish(fig, ax, out / "forgetting.png", grid_axis="y"))

        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        for scheme in self.config["schemes"]:
            rs = [r for r in summ if r["scheme"] == scheme and r["stage"] == last
                  and r["top1_mean"] is not None and r["reply_bytes_mean"]]
            if rs:
                ax.plot([r["reply_bytes_mean"] for r in rs], [100 * r["top1_mean"] for r in rs],
                        marker="o", label=scheme)
        ax.set_xscale("log")
        ax.set_xlabel(f"reply bytes per transfer (codec {self.config.get('codec', 'plain')})")
        ax.set_ylabel(f"top-1 after stage {last} (%)")
        paths.append(_finish(fig, ax, out / "top1_vs_bytes.png"))
        return paths


def _finish(fig: Any, ax: Any, path: Path, grid_axis: str = "both") -> Path:
    """The common tail of every plot: light grid, small legend, tight layout, PNG, close."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3, axis=grid_axis)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
