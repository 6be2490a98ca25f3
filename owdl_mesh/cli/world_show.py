"""``owdl world show``: one camera image, its label map and its scene graph, drawn side by side.

Either a synthetic view (``--preset``, ``--session``, ``--view``, drawn at ``--resolution``
in ``--style``) or any image file (``--image FILE``), segmented by ``--segmenter``. The
scene graph is drawn over the faded label map: one dot per node at its region's centroid,
coloured by category, a line per edge, each node named ``category/size``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from owdl_mesh.errors import ConfigError


def add_show(wsub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``world show`` to the ``world`` verbs."""
    s = wsub.add_parser("show", help="draw an image, its label map and its scene graph into a PNG",
                        description="Draw a camera image, its label map and its scene graph side by side.")
    s.add_argument("--image", metavar="FILE", help="any camera image (default: a synthetic view)")
    s.add_argument("--segmenter", metavar="NAME|FILE",
                   help="segmenter for the image (default: palette for a synthetic view drawn flat, "
                   "else segformer)")
    s.add_argument("--preset", choices=("default", "quick", "tiny"), default="quick",
                   help="synthetic world whose campus is drawn")
    s.add_argument("--session", default="2012-08-04", help="synthetic session (date)")
    s.add_argument("--place", type=int, default=5, help="synthetic view's place class")
    s.add_argument("--view", type=int, default=3, help="synthetic view's index within its place")
    s.add_argument("--resolution", default="640x480", metavar="WxH", help="synthetic image size")
    s.add_argument("--style", choices=("textured", "flat"), default="textured", help="synthetic image style")
    s.add_argument("--out", required=True, metavar="PNG", help="where the picture goes")
    s.set_defaults(func=cmd_show)


def _synthetic(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, str]:
    from owdl_mesh.world import ALL_SESSIONS, WorldConfig
    from owdl_mesh.world.images import image_rng, render_images
    from owdl_mesh.world.synthetic import Campus, render_view

    try:
        w, h = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--resolution is WIDTHxHEIGHT, e.g. 640x480 (got {args.resolution!r})") from None
    if args.session not in ALL_SESSIONS:
        raise ConfigError(f"--session must be one of the 27 dates (got {args.session!r})")
    cfg = dataclasses.replace(getattr(WorldConfig, args.preset)(), resolution=(w, h))
    if not 0 <= args.place < cfg.n_classes:
        raise ConfigError(f"--place must be in 0..{cfg.n_classes - 1} (got {args.place})")
    lm, _ = render_view(cfg, args.session, args.place, args.view, Campus(cfg))
    img = render_images(lm[None], seed=cfg.seed, session=args.session,
                        rngs=[image_rng(cfg.seed, args.session, args.place, args.view)], style=args.style)[0]
    title = f"{args.preset} world, {args.session}, place {args.place}, view {args.view} ({args.style})"
    return img, lm, title


def _centroids(label_map: np.ndarray) -> list[tuple[float, float]]:
    """Centroids (row, col) of the scene graph's nodes, in node order (the same recipe as
    :func:`~owdl_mesh.perception.scene_graph.build_scene_graphs`: per category, 4-connected
    regions in label order, noise dropped)."""
    from scipy import ndimage

    from owdl_mesh.perception.labels import CATEGORIES, category_map
    from owdl_mesh.perception.scene_graph import Thresholds

    cat = category_map(label_map)
    th = Thresholds.for_pixels(label_map.size)
    out: list[tuple[float, float]] = []
    for ci in range(len(CATEGORIES)):
        lab, n = ndimage.label(cat == ci)
        if not n:
            continue
        sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
        keep = [i + 1 for i in range(n) if sizes[i] >= th.noise]
        out += [(float(r) + 0.5, float(c) + 0.5) for r, c in ndimage.center_of_mass(np.ones_like(lab), lab, keep)]
    return out


def cmd_show(args: argparse.Namespace) -> int:
    """``owdl world show``: draw the view, its label map and its scene graph into ``--out``
    (PNG) and print the graph's nodes and edges in one line; returns 0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from owdl_mesh.perception.labels import CATEGORIES
    from owdl_mesh.perception.scene_graph import build_scene_graph
    from owdl_mesh.perception.segment import PALETTE, TRAIN_ID_OF_CATEGORY, load_segmenter, segment

    if args.image:
        from owdl_mesh.cli.localize import read_image

        img, truth, title = read_image(args.image), None, Path(args.image).name
        seg_name = args.segmenter or "segformer"
    else:
        img, truth, title = _synthetic(args)
        seg_name = args.segmenter or ("palette" if args.style == "flat" else "")
    lm = segment(load_segmenter(seg_name), img[None])[0] if seg_name else truth
    assert lm is not None  # noqa: S101 - narrows for mypy; no segmenter only for a synthetic view, which has its truth
    source = f"segmented by {seg_name}" if seg_name else "the view's own label map"
    graph = build_scene_graph(lm)
    where = _centroids(lm)
    lut = np.zeros((256, 3), np.uint8)
    lut[: len(PALETTE)] = PALETTE
    colour = lut[lm]
    h, w = lm.shape
    fig, axes = plt.subplots(1, 3, figsize=(15, 15 * h / w / 3 + 0.9), dpi=100)
    axes[0].imshow(img)
    axes[0].set_title(f"camera image: {title}", fontsize=9)
    axes[1].imshow(colour)
    axes[1].set_title(f"label map (Cityscapes colours), {source}", fontsize=9)
    axes[2].imshow((255 - (255 - colour.astype(np.float64)) * 0.35).astype(np.uint8))
    names = graph.describe()
    for i, j in graph.edges.tolist():
        (r0, c0), (r1, c1) = where[i], where[j]
        axes[2].plot([c0, c1], [r0, r1], color="black", linewidth=1.0, alpha=0.7)
    for (r, c), code, name in zip(where, graph.node_codes.tolist(), names):
        cat = CATEGORIES[code // 27]
        rgb: Any = PALETTE[TRAIN_ID_OF_CATEGORY[cat]] / 255.0
        axes[2].scatter([c], [r], s=120, color=rgb, edgecolors="black", linewidths=1.2, zorder=3)
        axes[2].annotate(f"{cat}/{name.rsplit('/', 1)[1][0]}", (c, r), textcoords="offset points",
                         xytext=(6, 4), fontsize=7, zorder=4)
    axes[2].set_title(f"scene graph: {graph.n_nodes} nodes, {len(graph.edges)} edges "
                      f"(name: category/size s, m, l)", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    print(f"{out}: {graph.n_nodes} nodes, {len(graph.edges)} edges: " + ", ".join(names))
    return 0
