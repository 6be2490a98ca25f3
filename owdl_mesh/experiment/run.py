"""Running the experiment: work units over a spawn process pool, results gathered in order.

Work is split in two phases so both cores stay busy and every unit is reproducible on
its own from the seed:

1. ``prepare`` (one unit per student): train the student's and its teachers' initial
   MLPs and the upper bound, evaluate the stage-0 floor, write the models atomically to
   the run's work directory;
2. ``chain`` (one unit per student × scheme × T): load those models, run the
   :class:`~owdl_mesh.learning.ContinualLearner` through all stages, evaluate each.

Units never share state; each seeds itself from (seed, student, T), so the schemes of one
(student, T) see the same random draws. Worker processes use one torch thread each.

``executor = "ray"`` runs the same units as Ray tasks instead
(:mod:`owdl_mesh.experiment.cluster`), on this machine or a cluster; the rows are the same.
"""

from __future__ import annotations

import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from owdl_mesh.experiment import units
from owdl_mesh.experiment.config import ExperimentConfig
from owdl_mesh.experiment.results import ExperimentResults

__all__ = ["run_experiment"]


def run_experiment(config: ExperimentConfig, *, workdir: str | Path | None = None,
                   progress: bool | Callable[[int, int], None] = False) -> ExperimentResults:
    """Run the scenario of ``config`` and return its results (nothing printed or written).

    ``workdir`` keeps the initial models (default: a temporary directory, removed after).
    ``progress``: True for a tqdm bar on stderr, or a callable ``(done, total)``.
    """
    t0 = time.monotonic()
    engine, address = config.executor_spec()
    if engine == "ray":
        from owdl_mesh.experiment import cluster

        cluster._ray()  # no Ray: say so before the world is built
    world = units.world_of(config)  # build the world (if needed) once, before any worker starts
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="owdl-experiment-")
        workdir = tmp.name
    workdir = str(workdir)
    os.makedirs(workdir, exist_ok=True)
    lies = config.liar_spec()[0] or ("",)
    chains = [(s, sc, t, lie) for s in config.students for sc in config.schemes
              for t in config.t_values for lie in lies]
    total = len(config.students) + len(chains)
    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="experiment", unit="unit", leave=False)

    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if bar is not None:
            bar.update(1)
        elif callable(progress):
            progress(done, total)

    prepared: dict[int, dict[str, Any]] = {}
    rows: dict[tuple[int, str, int, str], list[dict[str, Any]]] = {}
    try:
        if engine == "ray":
            cluster.run_units_on_ray(config, address, world.path, workdir, chains=chains,
                                     prepared=prepared, rows=rows, tick=tick)
        elif config.workers == 1:
            for s in config.students:
                prepared[s] = units.prepare(config, s, workdir)
                tick()
            for s, sc, t, lie in chains:
                rows[(s, sc, t, lie)] = units.chain(config, s, sc, t, workdir, lie)
                tick()
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx,
                                     initializer=units.init_worker) as pool:
                futs = {pool.submit(units.prepare, config, s, workdir): s for s in config.students}
                for f in as_completed(futs):
                    prepared[futs[f]] = f.result()
                    tick()
                cfuts = {pool.submit(units.chain, config, s, sc, t, workdir, lie): (s, sc, t, lie)
                         for s, sc, t, lie in chains}
                for cf in as_completed(cfuts):
                    rows[cfuts[cf]] = cf.result()
                    tick()
    finally:
        if bar is not None:
            bar.close()
        if tmp is not None:
            tmp.cleanup()
    ordered = [r for key in chains for r in rows[key]]
    return ExperimentResults(config=config.to_dict(), prepared=[prepared[s] for s in config.students],
                             rows=ordered, wall_s=time.monotonic() - t0)
