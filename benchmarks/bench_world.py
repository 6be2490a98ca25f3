"""World benchmark: rendering and scene-graph speed, default-world build and load time, GCN accuracy.

Prints one table. Run::

    .venv/bin/python benchmarks/bench_world.py            # uses/creates the default world in the cache
    .venv/bin/python benchmarks/bench_world.py --views 4000 --cache-dir /tmp/c

Rates: *per core* is one process doing the work alone; *all cores* is ``workers`` spawn
processes rendering and building graphs for disjoint classes at once (the build's own path).
If the default world is in the cache already, its build time is the one recorded in its
``meta.json`` when it was built (the table says so); otherwise it is built now and timed.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np


def _render(cfg_dict: dict, session: str, classes: list[int], views: int) -> tuple[float, float, int]:
    from owdl_mesh.perception.scene_graph import build_scene_graphs
    from owdl_mesh.world import WorldConfig
    from owdl_mesh.world.synthetic import Campus, render_views, sample_poses, session_scene

    cfg = WorldConfig.from_dict(cfg_dict)
    campus = Campus(cfg)
    ground: dict = {}
    t_render = t_graph = 0.0
    n = 0
    for c in classes:
        t0 = time.perf_counter()
        scene = session_scene(campus, session, c, ground)
        pose, pitch, rngs = sample_poses(campus, session, c, np.arange(views))
        maps = render_views(campus, scene, pose, pitch, rngs)
        t1 = time.perf_counter()
        build_scene_graphs(maps, checked=True)
        t_render += t1 - t0
        t_graph += time.perf_counter() - t1
        n += len(maps)
    return t_render, t_graph, n


def main() -> None:
    from owdl_mesh.world import WorldConfig, cached_world, load_world

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=5000, help="views per rate measurement")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()

    cfg = WorldConfig.default()
    per_class = cfg.views_per_class
    n_cls = max(1, min(cfg.n_classes, args.views // per_class))
    session = "2012-08-04"
    tr, tg, n = _render(cfg.to_dict(), session, list(range(n_cls)), per_class)
    one_render, one_graph, one_both = n / tr, n / tg, n / (tr + tg)

    ctx = get_context("spawn")
    chunks = [list(range(i, n_cls, args.workers)) for i in range(args.workers)]
    with ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
        pool.submit(int, 0).result()  # pay the spawn start-up before timing
        list(pool.map(_render, [cfg.to_dict()] * args.workers, [session] * args.workers,
                      [[0]] * args.workers, [1] * args.workers))
        t0 = time.perf_counter()
        res = list(pool.map(_render, [cfg.to_dict()] * args.workers, [session] * args.workers,
                            chunks, [per_class] * args.workers))
        wall = time.perf_counter() - t0
    n_all = sum(r[2] for r in res)
    all_both = n_all / wall
    all_render = n_all / wall * (sum(r[0] + r[1] for r in res) / max(sum(r[0] for r in res), 1e-9))
    all_graph = n_all / wall * (sum(r[0] + r[1] for r in res) / max(sum(r[1] for r in res), 1e-9))

    w = cached_world(cfg, args.cache_dir)
    if w is None:
        t0 = time.perf_counter()
        w = load_world(cfg, cache_dir=args.cache_dir, progress=True, workers=args.workers)
        build_s, build_note = time.perf_counter() - t0, "built now"
    else:
        build_s, build_note = float(w.meta["timings_s"]["total"]), "recorded at build"
    t0 = time.perf_counter()
    w2 = load_world(cfg, cache_dir=args.cache_dir, progress=False)
    for s in w2.sessions:
        w2.features(s)
    load_s = time.perf_counter() - t0

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"owdl_mesh world benchmark — {cfg.resolution[0]}×{cfg.resolution[1]} label maps, "
          f"{os.cpu_count()} cores, {args.workers} workers, load average {load:.1f} at the end")
    print(f"{'measure':<56} {'value':>12}")
    print(f"{'views/s rendered, per core':<56} {one_render:>12.0f}")
    print(f"{'graphs/s built, per core':<56} {one_graph:>12.0f}")
    print(f"{'views/s rendered + graphs built, per core':<56} {one_both:>12.0f}")
    print(f"{'views/s rendered, all cores (share of wall)':<56} {all_render:>12.0f}")
    print(f"{'graphs/s built, all cores (share of wall)':<56} {all_graph:>12.0f}")
    print(f"{'views/s rendered + graphs built, all cores':<56} {all_both:>12.0f}")
    n_views = sum(w.info()["views"].values())
    print(f"{f'default world build, {n_views:,} views (s, {build_note})':<56} {build_s:>12.1f}")
    names = {"render_graphs_train": "render + graphs (GCN trains meanwhile)",
             "train_gcn": "train the GCN (1 thread)", "predict": "P(c|view) + write cache"}
    for k, v in w.meta["timings_s"].items():
        if k in names:
            print(f"{'  ' + names[k] + ' (s)':<56} {v:>12.1f}")
    print(f"{'default world load from cache, all sessions (s)':<56} {load_s:>12.2f}")
    print()
    print(f"{'session':<12} {'role':<10} {'GCN top-1':>9}")
    for s in w.sessions:
        role = ("embedding" if s == w.embedding_session else "test" if s == w.test_session
                else f"train {w.training_sessions.index(s)}")
        print(f"{s:<12} {role:<10} {100 * w.gcn_accuracy[s]:>8.1f}%")
    tr_acc = [w.gcn_accuracy[s] for s in w.training_sessions]
    print(f"{'mean of the 25 training sessions':<23} {100 * float(np.mean(tr_acc)):>8.1f}%")
    print(f"cache: {w.path}")


if __name__ == "__main__":
    main()
