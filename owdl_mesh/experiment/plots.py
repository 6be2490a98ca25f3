"""The experiment's figures (matplotlib, Agg backend; imported only when plotting).

:func:`plot` draws three PNGs from an
:class:`~owdl_mesh.experiment.record.RunRecord`, all on the final stage's
numbers from :mod:`.aggregation` (mean ± std over students):

``top1_vs_T.png``
    top-1 against T (log axis) per scheme, with the stage-0 floor and the upper bound.
``forgetting.png``
    top-1 per scheme by the stage that first brought the class, at
    :func:`~.aggregation.forgetting_t`.
``top1_vs_bytes.png``
    top-1 (mean ± std) against the reply bytes per transfer (log axis) with the run's codec,
    each point labelled with its T.
``top1_vs_stage.png``
    top-1 (mean ± std) after every stage, one line per scheme and T, from the stage-0 floor;
    the life-long view of a run of many stages.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from owdl_mesh.experiment.aggregation import class_groups, forgetting_t, reference, summary
from owdl_mesh.experiment.record import RunRecord

__all__ = ["plot", "forgetting_figure", "top1_vs_bytes_figure"]


def plot(res: RunRecord, out_dir: str | Path) -> list[Path]:
    """Draw ``top1_vs_T.png``, ``forgetting.png``, ``top1_vs_bytes.png`` and
    ``top1_vs_stage.png`` into ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summ = summary(res)
    return [_top1_vs_t(res, summ, out / "top1_vs_T.png"),
            _forgetting(res, summ, out / "forgetting.png"),
            _top1_vs_bytes(res, summ, out / "top1_vs_bytes.png"),
            _top1_vs_stage(res, summ, out / "top1_vs_stage.png")]


def _top1_vs_stage(res: RunRecord, summ: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib.pyplot as plt

    fl, ub = reference(res, "floor"), reference(res, "upper")
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for scheme in res.config["schemes"]:
        for t in res.config["t_values"]:
            rs = sorted((r for r in summ if r["scheme"] == scheme and r["T"] == t
                         and r["top1_mean"] is not None), key=lambda r: r["stage"])
            if not rs:
                continue
            xs, ys = [r["stage"] for r in rs], [100 * r["top1_mean"] for r in rs]
            es = [100 * r["top1_std"] for r in rs]
            if fl["top1_mean"] is not None:  # every line starts from the student's own model
                xs, ys, es = [0, *xs], [100 * fl["top1_mean"], *ys], [100 * fl["top1_std"], *es]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=f"{scheme}, T = {t}")
    if ub["top1_mean"] is not None:
        ax.axhline(100 * ub["top1_mean"], color="black", ls="--",
                   label="upper bound (all the robots' real views)")
    ax.set_xticks(range(res.stages + 1))
    ax.set_xlabel("stage (teachers met)")
    ax.set_ylabel("top-1 % (test views of every place of the run)")
    ax.set_title(f"top-1 after every stage ({len(res.prepared)} students)")
    return _finish(fig, ax, path)


def _top1_vs_t(res: RunRecord, summ: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib.pyplot as plt

    last = res.stages
    fl, ub = reference(res, "floor"), reference(res, "upper")
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for scheme in res.config["schemes"]:
        rs = [r for r in summ if r["scheme"] == scheme and r["stage"] == last and r["top1_mean"] is not None]
        if rs:
            ax.errorbar([r["T"] for r in rs], [100 * r["top1_mean"] for r in rs],
                        yerr=[100 * r["top1_std"] for r in rs], marker="o", capsize=3, label=scheme)
    if fl["top1_mean"] is not None:
        ax.axhline(100 * fl["top1_mean"], color="grey", ls=":", label="stage-0 floor")
    if ub["top1_mean"] is not None:
        ax.axhline(100 * ub["top1_mean"], color="black", ls="--", label="upper bound")
    ax.set_xscale("log")
    ts = list(res.config["t_values"])
    ax.set_xticks(ts, [str(t) for t in ts])
    ax.minorticks_off()
    ax.set_xlabel("T (samples per class bought from each teacher)")
    ax.set_ylabel(f"top-1 accuracy after stage {last} (%)")
    ax.set_title(f"Top-1 vs KT cost (mean ± std over {len(res.prepared)} students)")
    return _finish(fig, ax, path)


def _forgetting(res: RunRecord, summ: list[dict[str, Any]], path: Path) -> Path:
    fig, ax = forgetting_figure(res, summ)
    return _finish(fig, ax, path, grid_axis="y", legend=False)


def forgetting_figure(res: RunRecord, summ: list[dict[str, Any]]) -> tuple[Any, Any]:
    """``forgetting.png``'s figure and axes, not yet saved.

    Every bar carries its value above it, so a class group a scheme forgot entirely (0 %)
    still shows (a zero-height bar is otherwise invisible); the legend sits below the axes,
    where it cannot cover a bar.
    """
    import matplotlib.pyplot as plt

    last = res.stages
    t = forgetting_t(res)
    groups = class_groups(res)
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    schemes = [s for s in res.config["schemes"]
               if any(r["scheme"] == s and r["T"] == t and r["stage"] == last for r in summ)]
    width = 0.8 / max(1, len(groups))
    top = 0.0
    for gi, g in enumerate(groups):
        vals, errs = [], []
        for s in schemes:
            r = next(r for r in summ if r["scheme"] == s and r["T"] == t and r["stage"] == last)
            vals.append(100 * (r[g + "_mean"] or 0.0))
            errs.append(100 * (r[g + "_std"] or 0.0))
        xs = np.arange(len(schemes)) + (gi - (len(groups) - 1) / 2) * width
        bars = ax.bar(xs, vals, width, yerr=errs, capsize=2, label=f"classes of stage {g[-1]}",
                      edgecolor="black", linewidth=0.6)
        ax.bar_label(bars, labels=[f"{v:.0f}" for v in vals], padding=2, fontsize=7)
        top = max([top, *(v + e for v, e in zip(vals, errs))])
    ax.set_ylim(0, max(10.0, top * 1.12 + 4))  # room for the value labels
    ax.set_xticks(np.arange(len(schemes)), schemes)
    ax.set_ylabel(f"top-1 at stage {last} (%)")
    ax.set_title(f"Forgetting: stage-{last} top-1 by the stage that brought the class (T = {t})", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=max(1, len(groups)),
              frameon=False)
    return fig, ax


def _top1_vs_bytes(res: RunRecord, summ: list[dict[str, Any]], path: Path) -> Path:
    fig, ax = top1_vs_bytes_figure(res, summ)
    return _finish(fig, ax, path)


def top1_vs_bytes_figure(res: RunRecord, summ: list[dict[str, Any]]) -> tuple[Any, Any]:
    """``top1_vs_bytes.png``'s figure and axes, not yet saved: top-1 mean ± std over the
    students (error bars) against the mean reply bytes, each point labelled with its T."""
    import matplotlib.pyplot as plt

    last = res.stages
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    at: dict[tuple[float, int], None] = {}
    for scheme in res.config["schemes"]:
        rs = [r for r in summ if r["scheme"] == scheme and r["stage"] == last
              and r["top1_mean"] is not None and r["reply_bytes_mean"]]
        if rs:
            xs, ys = [r["reply_bytes_mean"] for r in rs], [100 * r["top1_mean"] for r in rs]
            ax.errorbar(xs, ys, yerr=[100 * (r["top1_std"] or 0.0) for r in rs], marker="o",
                        capsize=3, label=scheme)
            at.update({(round(x), r["T"]): None for x, r in zip(xs, rs)})
    for x, t in at:  # schemes that send the same bytes at a T share one label, on the x axis
        ax.annotate(f"T={t}", (x, 0), xycoords=("data", "axes fraction"), xytext=(0, 4),
                    textcoords="offset points", ha="center", fontsize=7, color="dimgrey")
    ax.set_xscale("log")
    ax.margins(x=0.08)
    ax.set_xlabel(f"reply bytes per transfer (codec {res.config.get('codec', 'plain')})")
    ax.set_ylabel(f"top-1 after stage {last} (%)")
    ax.set_title(f"Top-1 vs bytes per transfer (mean ± std over {len(res.prepared)} students)")
    return fig, ax


def _finish(fig: Any, ax: Any, path: Path, grid_axis: str = "both", legend: bool = True) -> Path:
    """The common tail of every plot: light grid, small legend (unless the figure placed its
    own), tight layout, PNG, close."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3, axis=grid_axis)
    if legend:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
