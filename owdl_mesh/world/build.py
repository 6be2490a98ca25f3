"""Building a synthetic world: render in parallel, build scene graphs, train the GCN.

::

    build_world_dir(config, out)
    ├── render + scene graphs, per (session, block of classes), in spawn workers
    │     synthetic.render_views → perception.scene_graph.build_scene_graphs
    ├── train_embedding: the GCN on the embedding session (as soon as it is rendered,
    │     while the workers render the other sessions)
    └── cache.write_world: P(c | view) for every view of every session → <out>/

Holds
-----
:func:`build_world_dir`
    The whole build into a directory that must not exist yet.
:func:`train_embedding`
    The embedding GCN from a world's or an NCLT config's ``gcn_*`` settings (the NCLT
    reader trains with it too).

Workers use the ``spawn`` start method (never ``fork``: zenoh may be loaded in this
process); their per-process state is :data:`_WORKER`.
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from owdl_mesh.errors import WorldError
from owdl_mesh.perception.scene_graph import PackedGraphs
from owdl_mesh.world.cache import write_world
from owdl_mesh.world.config import WorldConfig
from owdl_mesh.world.gcn_settings import GCNSettings
from owdl_mesh.world.sessions import EMBEDDING_SESSION, TEST_SESSION, TRAINING_SESSIONS

if TYPE_CHECKING:  # pragma: no cover
    from owdl_mesh.perception.gcn import GCN

__all__ = ["build_world_dir", "train_embedding"]

_WORKER: dict[str, Any] = {}

#: One render task's result: graphs, poses ``(n, 3)`` float32, classes ``(n,)`` int64.
_Part = tuple[PackedGraphs, np.ndarray, np.ndarray]


def _worker_init(config_dict: dict[str, Any]) -> None:
    from owdl_mesh.world.synthetic import Campus

    cfg = WorldConfig.from_dict(config_dict)
    _WORKER["campus"] = Campus(cfg)
    _WORKER["ground"] = {}


def _render_task(session: str, classes: list[int]) -> _Part:
    """Render and build graphs for the session's views of each class (in a worker)."""
    from owdl_mesh.perception.scene_graph import build_scene_graphs
    from owdl_mesh.world.synthetic import render_views, sample_poses, session_scene

    campus = _WORKER["campus"]
    views = np.arange(campus.config.views_in(session))
    parts, poses, cls = [], [], []
    for c in classes:
        scene = session_scene(campus, session, c, _WORKER["ground"])
        pose, pitch, rngs = sample_poses(campus, session, c, views)
        maps = render_views(campus, scene, pose, pitch, rngs)
        parts.append(build_scene_graphs(maps, checked=True))
        poses.append(pose.astype(np.float32))
        cls.append(np.full(len(views), c, dtype=np.int64))
    return PackedGraphs.concatenate(parts), np.concatenate(poses), np.concatenate(cls)


def _run_tasks(config: WorldConfig, tasks: list[tuple[str, list[int]]], workers: int,
               progress: bool, on_session_done: Any) -> dict[str, list[_Part]]:
    """Run render tasks; call ``on_session_done(session, results)`` when a session completes."""
    from tqdm import tqdm

    results: dict[str, list[_Part]] = {}
    per_session: dict[str, dict[int, Any]] = {s: {} for s, _ in tasks}
    n_of: dict[str, int] = {}
    for s, _ in tasks:
        n_of[s] = n_of.get(s, 0) + 1
    total_views = sum(len(c) * config.views_in(s) for s, c in tasks)
    bar = tqdm(total=total_views, desc="render + scene graphs", unit="view", unit_scale=True,
               file=sys.stderr, disable=not progress, leave=False)

    def finish(i: int, res: Any) -> None:
        s = tasks[i][0]
        per_session[s][i] = res
        bar.update(len(res[2]))
        if len(per_session[s]) == n_of[s]:
            results[s] = [per_session[s][j] for j in sorted(per_session[s])]
            if s == EMBEDDING_SESSION:
                # Training blocks this loop (not the workers): say so, and let the GCN's own
                # per-epoch bar move meanwhile, rather than look stuck for a minute.
                bar.set_description_str(f"rendering goes on; training the GCN on {s}")
                bar.refresh()
            on_session_done(s, results[s])
            if s == EMBEDDING_SESSION:
                # the render rate must not count the training pause (it showed ETA 18:37)
                bar.unpause()
            bar.set_description_str("render + scene graphs")

    try:
        if workers <= 1:
            _worker_init(config.to_dict())
            for i, (s, cl) in enumerate(tasks):
                finish(i, _render_task(s, cl))
        else:
            ctx = get_context("spawn")  # never fork: zenoh may be loaded in this process
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                     initializer=_worker_init,
                                     initargs=(config.to_dict(),)) as pool:
                futs: list[Future[_Part]] = [pool.submit(_render_task, s, cl) for s, cl in tasks]
                # Consume in submission order: the embedding session is first, so its GCN
                # trains here while the workers render the other sessions.
                try:
                    for i, fu in enumerate(futs):
                        finish(i, fu.result())
                except BrokenProcessPool as exc:
                    raise WorldError(
                        "a world-building worker died (out of memory, or the calling script "
                        "lacks an `if __name__ == '__main__':` guard, which the spawn start "
                        f"method needs): {exc}") from None
                except BaseException:
                    for fu in futs:
                        fu.cancel()
                    raise
    finally:
        bar.close()
    return results


def _merge(parts: list[_Part]) -> _Part:
    return (PackedGraphs.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]))


def build_world_dir(config: WorldConfig, out: Path, *, progress: bool = True,
                    workers: int | None = None) -> None:
    """Build the synthetic world into directory ``out`` (must not exist)."""
    from owdl_mesh.world.synthetic import Campus

    t0 = time.perf_counter()
    n_workers = max(1, min(workers or (os.cpu_count() or 1), 16))
    campus = Campus(config)
    classes = list(range(config.n_classes))
    block = max(1, min(10, -(-config.n_classes // (4 * n_workers))))
    order = [EMBEDDING_SESSION] + [s for s in config.sessions if s != EMBEDDING_SESSION]
    tasks = [(s, classes[i:i + block]) for s in order for i in range(0, len(classes), block)]
    state: dict[str, Any] = {}

    def on_done(session: str, parts: list[_Part]) -> None:
        if session != EMBEDDING_SESSION:
            return
        pg, _, cls = _merge(parts)
        t1 = time.perf_counter()
        state["model"] = train_embedding(config, pg, cls, config.n_classes, progress=progress)
        state["train_s"] = time.perf_counter() - t1

    results = _run_tasks(config, tasks, n_workers, progress, on_done)
    t_render = time.perf_counter() - t0
    data = {s: _merge(results[s]) for s in config.sessions}
    g = campus.grid
    write_world(out, data, state["model"], g, config.k, source="synthetic",
                cache_key=config.cache_key(), config=config.to_dict(),
                test_session=TEST_SESSION if TEST_SESSION in config.sessions else config.sessions[-1],
                embedding_session=EMBEDDING_SESSION,
                training_sessions=[s for s in TRAINING_SESSIONS if s in config.sessions],
                timings={"render_graphs_train": t_render, "train_gcn": state["train_s"]},
                extra={"workers": n_workers}, t0=t0)


def train_embedding(config: GCNSettings, graphs: PackedGraphs, cls: np.ndarray, n_classes: int,
                    progress: bool = False) -> GCN:
    """Train the embedding GCN with the ``gcn_*`` settings of a world or NCLT config.

    On one torch thread: the render workers have the other cores, and the weights must not
    depend on the machine's thread count. ``progress``: a per-epoch bar on stderr (the
    GCN trains for ~40 s on the quick world; without it the build looked frozen).
    """
    import torch

    from owdl_mesh.perception.gcn import train_gcn

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return train_gcn(graphs, cls, n_classes, **config.gcn_training(), progress=progress)
    finally:
        torch.set_num_threads(threads)

