"""What an experiment returns: :class:`ExperimentResults` (rows, files, and views of them).

Row fields (one per student × scheme × T × stage): ``student scheme T stage teacher ok
error_code top1 acc_s0 … acc_s<stages> bought self_replay train_size reply_bytes
questions_used wall_s``. ``acc_s<g>`` is the stage-g accuracy on the test views of the
classes first brought at stage g (0 = the student's own), the forgetting analysis;
``reply_bytes`` is ``SampleSet.count_bytes`` of the reply with the run's codec;
``params_bytes`` the questioner parameters sent with the request (the ``lookalike`` view
prior), msgpack-encoded as on the wire; ``transfer_s judge_s self_replay_s distil_s`` where
the stage's ``wall_s`` went (:attr:`StageReport.timings`; a stage that learned nothing has
the first two). Standard
deviations are population std (ddof = 0) over students.

This module holds the data and its files (JSON, CSV); the methods that summarise, report
and draw delegate to :mod:`.aggregation` (mean ± std, references, forgetting),
:mod:`.report` (tables, the paper's claims, the quality targets) and :mod:`.plots`.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from owdl_mesh.experiment import aggregation, plots, report

__all__ = ["ExperimentResults", "TIMING_FIELDS"]

#: The row and prepared-unit fields that are measured times, seconds: everything else in a
#: row depends only on the config and its seeds (not on the executor, the load or the box).
TIMING_FIELDS = ("wall_s", "transfer_s", "judge_s", "self_replay_s", "distil_s")

_CSV_FIELDS_HEAD = ["student", "scheme", "T", "stage", "teacher", "ok", "error_code", "top1"]
_CSV_FIELDS_TAIL = ["liar", "acc_honest", "verdict", "trust_weight", "bought", "self_replay", "train_size",
                    "reply_bytes", "params_bytes",
                    "questions_used", *TIMING_FIELDS]


@dataclass
class ExperimentResults:
    """What :func:`~owdl_mesh.experiment.run_experiment` returns (JSON-ready fields)."""

    config: dict[str, Any]
    prepared: list[dict[str, Any]]
    rows: list[dict[str, Any]]
    wall_s: float

    #: Data-free schemes the quality targets (docs/results.md) are judged for, when run.
    TARGET_SCHEMES = report.TARGET_SCHEMES

    @property
    def stages(self) -> int:
        """How many learning stages each student ran (the config's ``stages``)."""
        return int(self.config["stages"])

    # -- summaries (owdl_mesh.experiment.aggregation) ---------------------------------------
    def summary(self) -> list[dict[str, Any]]:
        """Mean/std over students per (scheme, T, stage), in config order."""
        return aggregation.summary(self)

    def reference(self, which: str) -> dict[str, Any]:
        """Mean/std over students of the stage-0 ``floor`` or the supervised ``upper`` bound."""
        return aggregation.reference(self, which)

    def routes(self) -> dict[str, dict[str, Any]] | None:
        """Stage-0 top-1 of both initial-model routes (when ``compare_routes`` was set)."""
        return aggregation.routes(self)

    def forgetting_t(self) -> int:
        """The T the forgetting analysis is read at (nearest the config's ``forgetting_t``)."""
        return aggregation.forgetting_t(self)

    def forgetting(self, scheme: str, t: int) -> float | None:
        """Mean drop of old classes' accuracy by the final stage (see :func:`.aggregation.forgetting`)."""
        return aggregation.forgetting(self, scheme, t)

    def group_drift(self, scheme: str, t: int) -> dict[int, float] | None:
        """That drop per class group g (see :func:`.aggregation.group_drift`)."""
        return aggregation.group_drift(self, scheme, t)

    # -- text (owdl_mesh.experiment.report) -------------------------------------------------
    def table(self) -> str:
        """The printed table: top-1 (%) mean ± std over students per scheme × T × stage."""
        return report.table(self)

    def forgetting_table(self) -> str:
        """The printed forgetting table: stage-final top-1 (%) per scheme on the classes
        first learned at each stage g (see :func:`.report.forgetting_table`)."""
        return report.forgetting_table(self)

    def claims(self) -> list[dict[str, Any]]:
        """The paper's claims, each judged on this run by a rule fixed before looking
        (see :func:`.report.claims` and docs/results.md)."""
        return report.claims(self)

    def claims_text(self) -> str:
        """:meth:`claims` as text, one line each: holds / does not hold / n/a, its numbers
        and its rule."""
        return report.claims_text(self)

    def targets(self) -> list[dict[str, Any]]:
        """The quality targets of the data-free schemes (see :func:`.report.targets`)."""
        return report.targets(self)

    def targets_text(self) -> str:
        """:meth:`targets` as text, one line each: met / missed and its numbers."""
        return report.targets_text(self)

    # -- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The whole result as JSON-ready data (format ``owdl.experiment`` version 1): the
        raw ``config``, ``prepared`` and ``rows`` that :meth:`read_json` reads back, plus the
        summaries, claims and targets derived from them (recomputed on reading)."""
        return {"format": "owdl.experiment", "version": 1, "config": self.config,
                "wall_s": self.wall_s, "floor": self.reference("floor"), "upper": self.reference("upper"),
                "routes": self.routes(), "claims": self.claims(), "targets": self.targets(),
                "summary": self.summary(), "prepared": self.prepared, "rows": self.rows}

    def write_json(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` to ``path`` atomically (a reader never sees half a file);
        returns the path written."""
        from owdl_mesh.localizers.model_file import atomic_write

        data = json.dumps(self.to_dict(), indent=1, sort_keys=False).encode()
        return atomic_write(path, lambda f: f.write(data))

    def write_csv(self, path: str | Path) -> Path:
        """Write one CSV line per row (student × scheme × T × stage), a column per class
        group between the fixed ones; parent directories are made; returns the path."""
        fields = _CSV_FIELDS_HEAD + aggregation.class_groups(self) + _CSV_FIELDS_TAIL
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            w.writeheader()
            for r in self.rows:
                w.writerow(r)
        return p

    @classmethod
    def read_json(cls, path: str | Path) -> ExperimentResults:
        """Results from a file :meth:`write_json` wrote; only the raw fields are read.

        Raises
        ------
        OSError, json.JSONDecodeError, KeyError
            The file is unreadable, not JSON, or lacks ``config``/``prepared``/``rows``/``wall_s``.
        """
        d = json.loads(Path(path).read_text())
        return cls(config=d["config"], prepared=d["prepared"], rows=d["rows"], wall_s=d["wall_s"])

    # -- plots (owdl_mesh.experiment.plots) -------------------------------------------------
    def plot(self, out_dir: str | Path) -> list[Path]:
        """Draw ``top1_vs_T.png``, ``forgetting.png`` and ``top1_vs_bytes.png`` (matplotlib Agg)."""
        return plots.plot(self, out_dir)
