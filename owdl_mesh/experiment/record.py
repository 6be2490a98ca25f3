"""What the experiment's summaries, report and plots read: :class:`RunRecord`.

:class:`~owdl_mesh.experiment.results.ExperimentResults` is one (it holds a run and offers
:mod:`.aggregation`, :mod:`.report` and :mod:`.plots` as methods); those modules take any
:class:`RunRecord`, so they depend on this small contract and never on the results class.
"""

from __future__ import annotations

from typing import Any, Protocol

__all__ = ["RunRecord"]


class RunRecord(Protocol):
    """One experiment run as plain data (the fields of ``results.json``).

    ``config`` is the run's :meth:`ExperimentConfig.to_dict` (schemes, ``t_values``,
    ``stages``, …), ``prepared`` one entry per student (its robots, floor, upper bound,
    class groups), ``rows`` one per student × scheme × T × stage, ``wall_s`` the run's
    wall time; ``TARGET_SCHEMES`` the data-free schemes the quality targets judge.
    """

    config: dict[str, Any]
    prepared: list[dict[str, Any]]
    rows: list[dict[str, Any]]
    wall_s: float
    TARGET_SCHEMES: tuple[str, ...]

    @property
    def stages(self) -> int:
        """Teachers met per student (``config["stages"]``)."""
        ...
