"""Front-end benchmark: images/s of each stage (segmenter, scene graph, GCN, RRF) at 640×480.

Prints one table. Run::

    .venv/bin/python benchmarks/bench_frontend.py                 # 2 torch threads, 8 images
    .venv/bin/python benchmarks/bench_frontend.py --threads 1 --images 16

The images are synthetic camera images (the quick world's campus drawn at 640×480,
textured). The segmenter is SegFormer-B0's exact architecture (3.7 M parameters, what
``--segmenter segformer`` loads) with random weights: its arithmetic and so its speed are
the real network's, and nothing is downloaded. Variants: the network at 640×480 with the
logits resized to the image (its own post-processing), the same with the labels resized
instead (``upsample="labels"``), and the network at 320×240 (``segformer@320x240``). The
GCN is the quick world's if it is cached, else a fresh one of the same shape (100 places,
width 256, 2 layers), run on one thread as :class:`FrontEnd` runs it. The reference row is
the target: 1 s per image for the whole front end; ``ratio`` is our time over it (below 1
meets it). ``CPU ms`` is this process's CPU time per image (all its threads together):
on a busy box the wall time includes waiting for a core, the CPU time hardly does, so with
one thread (``--threads 1``) it is what one free core would take.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import numpy as np


def _images(n: int) -> np.ndarray:
    from owdl_mesh.world import WorldConfig
    from owdl_mesh.world.images import image_rng, render_images
    from owdl_mesh.world.synthetic import Campus, render_view

    cfg = dataclasses.replace(WorldConfig.quick(), resolution=(640, 480))
    campus = Campus(cfg)
    out = []
    for i in range(n):
        s, c = "2012-08-04", (7 * i) % cfg.n_classes
        lm, _ = render_view(cfg, s, c, i, campus)
        out.append(render_images(lm[None], seed=cfg.seed, session=s, rngs=[image_rng(cfg.seed, s, c, i)])[0])
    return np.stack(out)


def _gcn():
    from owdl_mesh.perception.gcn import GCN
    from owdl_mesh.world import WorldConfig, cached_world

    w = cached_world(WorldConfig.quick())
    if w is not None:
        return w.gcn(), w.k, "quick world's"
    import torch

    torch.manual_seed(0)
    return GCN(100, width=256, layers=2).eval(), 10, "fresh, quick-world shape"


def _timed(fn, reps: int, cpu: list[float] | None = None) -> float:
    """Wall seconds per call; appends this process's CPU seconds per call to ``cpu``."""
    fn()  # warm-up: first calls pay allocations and kernel selection
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(reps):
        fn()
    if cpu is not None:
        cpu.append((time.process_time() - c0) / reps)
    return (time.perf_counter() - t0) / reps


def main() -> None:
    import torch

    from owdl_mesh.perception.frontend import FrontEnd
    from owdl_mesh.perception.gcn import predict_probs
    from owdl_mesh.perception.rrf import khot_rrf
    from owdl_mesh.perception.scene_graph import build_scene_graphs
    from owdl_mesh.perception.segment import PaletteSegmenter, SegFormerSegmenter, segment

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=8, help="images per measurement")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (2 cores: 2)")
    ap.add_argument("--reps", type=int, default=2, help="timed repetitions (after one warm-up)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    imgs = _images(args.images)
    n = len(imgs)
    gcn, k, gcn_note = _gcn()
    segmenters = [
        ("SegFormer-B0 640x480, logits upsampled", SegFormerSegmenter.random(0)),
        ("SegFormer-B0 640x480, labels upsampled", SegFormerSegmenter.random(0, upsample="labels")),
        ("SegFormer-B0 at 320x240 (segformer@320x240)", SegFormerSegmenter.random(0, input_size=(320, 240))),
        ("palette (nearest colour, no network)", PaletteSegmenter()),
    ]
    maps = segment(PaletteSegmenter(), imgs)
    t_graph = _timed(lambda: build_scene_graphs(maps), args.reps) / n
    graphs = build_scene_graphs(maps)
    one = [graphs.select(np.array([i])) for i in range(n)]
    torch.set_num_threads(1)   # as FrontEnd runs the GCN (tiny ops: a pool costs more than it gives)
    t_gcn_batch = _timed(lambda: predict_probs(gcn, graphs), args.reps) / n
    t_gcn_one = _timed(lambda: [predict_probs(gcn, g) for g in one], args.reps) / n
    torch.set_num_threads(args.threads)
    t_gcn_pool = _timed(lambda: [predict_probs(gcn, g) for g in one], args.reps) / n
    probs = predict_probs(gcn, graphs)
    t_rrf = _timed(lambda: khot_rrf(probs, k), args.reps) / n

    rows = []
    for name, seg in segmenters:
        cpu: list[float] = []
        t_seg = _timed(lambda seg=seg: segment(seg, imgs), args.reps, cpu) / n
        rows.append((name, t_seg, cpu[0] / n))
    # whole front end, one image at a time (what `owdl localize` does), with the default network
    whole = []
    for seg in (segmenters[0][1], segmenters[2][1]):
        fe = FrontEnd(seg, gcn, k)
        cpu = []
        whole.append((_timed(lambda fe=fe: [fe(img) for img in imgs], args.reps, cpu) / n, cpu[0] / n))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# bench_frontend: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"torch {torch.__version__}, {args.threads} torch threads, load avg {load:.1f}; "
          f"{n} images 640x480, mean of {args.reps} after a warm-up; GCN {gcn_note}")
    print(f"{'stage':<48} {'images/s':>9} {'ms/image':>9} {'CPU ms':>8}")
    for name, t, c in rows:
        print(f"{'segment: ' + name:<48} {1 / t:>9.2f} {1000 * t:>9.1f} {1000 * c:>8.1f}")
    print(f"{'scene graph (640x480 label map)':<48} {1 / t_graph:>9.1f} {1000 * t_graph:>9.2f}")
    print(f"{'GCN, batch of ' + str(n):<48} {1 / t_gcn_batch:>9.1f} {1000 * t_gcn_batch:>9.2f}")
    print(f"{'GCN, one image per call':<48} {1 / t_gcn_one:>9.1f} {1000 * t_gcn_one:>9.2f}")
    print(f"{'GCN, one image per call, ' + str(args.threads) + ' threads (not used)':<48} "
          f"{1 / t_gcn_pool:>9.1f} {1000 * t_gcn_pool:>9.2f}")
    print(f"{'k-hot RRF':<48} {1 / t_rrf:>9.0f} {1000 * t_rrf:>9.3f}")
    print()
    print(f"{'whole front end, one image per call':<48} {'ours ms':>9} {'target ms':>9} {'ratio':>6} "
          f"{'CPU ms':>8}")
    for name, (t, c) in zip(("SegFormer-B0 at 640x480", "SegFormer-B0 at 320x240"), whole):
        print(f"{name:<48} {1000 * t:>9.1f} {1000.0:>9.1f} {t / 1.0:>6.2f} {1000 * c:>8.1f}")


if __name__ == "__main__":
    main()
