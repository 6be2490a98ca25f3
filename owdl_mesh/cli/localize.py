"""``owdl localize IMAGE…``: camera images to places, through a teacher on the mesh or a model file.

Locally, the paper's front end (:class:`~owdl_mesh.perception.frontend.FrontEnd`): the
segmenter labels each image, the scene graph, the fleet's embedding GCN and the k-hot RRF
make the localizer input ``x``. Then either the teacher ``--from ROBOT`` answers it over
Zenoh (its ``localize`` endpoint, one request for all images) or the robot's own model
``--model FILE`` does, here. The top ``--top`` places are printed with their scores
(``probs``: probability; ``ranks``: 1/rank; ``label``: 1 for the one place) and the
centre of each place's cell.

The fleet's feature space is the world the models were trained on (``--world`` preset, or
``--embedding DIR`` for any built world's cache directory, an NCLT world included): its GCN
and its ``k`` (its :attr:`~owdl_mesh.world.World.feature_space` digest). A teacher whose card
declares another digest, or none, is refused before any question is asked
(``trust.feature_space``): its answers to our ``x`` would be noise. So is a model file that
records another one (a model file made before digests records none and is not checked).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from owdl_mesh.cli.safe_text import printable
from owdl_mesh.errors import ConfigError, ImageError

if TYPE_CHECKING:
    import numpy as np

    from owdl_mesh.world import World


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``localize`` to ``sub``."""
    from owdl_mesh.mesh.config import add_zenoh_arguments

    p = sub.add_parser("localize", help="camera images → top-k places, by a teacher on the mesh or a model file",
                       description="Segment each image, build its scene graph, embed it with the fleet's GCN "
                                   "into a k-hot RRF, and ask a teacher (--from) or a model file (--model) "
                                   "where it was taken.")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="camera images (PNG, JPEG, TIFF, …)")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--from", dest="teacher", metavar="ROBOT", help="ask this teacher's localize over Zenoh")
    who.add_argument("--model", metavar="FILE", help="answer with this model file here (the robot's own)")
    p.add_argument("--segmenter", default="segformer", metavar="NAME|FILE",
                   help="palette, segformer[:MODEL], a file, module:attr or entry point")
    feat = p.add_mutually_exclusive_group()
    feat.add_argument("--world", choices=("tiny", "quick", "default"), default="quick",
                      help="the world preset whose GCN and k are the fleet's feature space (it must be built)")
    feat.add_argument("--embedding", metavar="DIR",
                      help="a built world's cache directory instead (e.g. an NCLT world from `owdl world info`)")
    p.add_argument("--cache-dir", help="world cache (default: $OWDL_CACHE or ~/.cache/owdl_mesh)")
    p.add_argument("--top", type=int, default=5, metavar="K", help="places to print per image")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="torch threads for the front end (on a shared 2-core box one thread was "
                   "2.7x faster than two: docs/performance.md)")
    p.add_argument("--kind", choices=("probs", "ranks", "label"),
                   help="answer kind to ask for (default: the richest the teacher offers)")
    p.add_argument("--fleet", default="default", help="fleet namespace (owdl/<fleet>/…)")
    p.add_argument("--robot", default="owdl-cli", help="this (requesting) robot's id")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds for the card and the localize request")
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the teacher")
    p.add_argument("--format", choices=("text", "json"), default="text", help="text for people, json for scripts")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_localize)


def read_image(path: str) -> np.ndarray:
    """An image file as RGB ``(H, W, 3)`` uint8; :class:`ImageError` naming the file otherwise."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except FileNotFoundError:
        raise ImageError(f"image {path} does not exist") from None
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        raise ImageError(f"image {path} is not a readable image: {exc}") from None


def _feature_world(args: argparse.Namespace) -> World:
    from owdl_mesh.errors import WorldError
    from owdl_mesh.world import World, WorldConfig, cached_world

    if args.embedding:
        d = Path(args.embedding).expanduser()
        if not (d / "meta.json").is_file() or not (d / "gcn.pt").is_file():
            raise WorldError(f"--embedding {d} is not a built world (needs meta.json and gcn.pt; "
                             f"`owdl world info` lists the cache)")
        return World(d, None)
    w = cached_world(getattr(WorldConfig, args.world)(), cache_dir=args.cache_dir)
    if w is None:
        raise WorldError(f"world {args.world!r} is not built yet; build it with "
                         f"`owdl world build --preset {args.world}`")
    return w


def check_feature_space(mine: str, theirs: str | None, who: str) -> None:
    """Refuse answers from a feature space other than this front end's.

    ``mine`` is the front end's digest (its world's
    :attr:`~owdl_mesh.world.World.feature_space`), ``theirs`` what the teacher's card or the
    model file declares. A card that declares none is refused (its vectors could mean
    anything); the rule is the student's (:meth:`~owdl_mesh.learning.Learner.check_feature_space`)
    seen from the other side, where this robot's own space is always known.

    Raises
    ------
    FeatureSpaceMismatch
        ``trust.feature_space``, naming both digests.
    """
    from owdl_mesh.errors import FeatureSpaceMismatch

    if theirs == mine:
        return
    raise FeatureSpaceMismatch(
        f"{who} answers in feature space {theirs or 'none declared'}, this front end makes "
        f"{mine}: its places for these images would be noise; refused before asking (pick the "
        f"world the fleet trained on with --world or --embedding)",
        detail={"theirs": theirs, "mine": mine})


def _answers(args: argparse.Namespace, x: np.ndarray, n_inputs: int,
             feature_space: str) -> tuple[str, np.ndarray, str]:
    """(kind, answers, who answered) for features ``x`` of ``feature_space``."""
    if args.model:
        from owdl_mesh.localizers.mlp import MLPLocalizer

        if not Path(args.model).is_file():
            raise ConfigError(f"model file {args.model!r} does not exist")
        mlp = MLPLocalizer.load(args.model)
        if mlp.meta.feature_space is not None:  # a model file made before digests cannot say
            check_feature_space(feature_space, mlp.meta.feature_space, f"model {args.model}")
        if mlp.n_inputs != n_inputs:
            raise ConfigError(f"model {args.model} reads {mlp.n_inputs} inputs, but this front end "
                              f"makes {n_inputs} (pick its world with --world or --embedding)")
        kind = args.kind or "probs"
        return kind, mlp.answer(x, kind), f"model {args.model}"
    from owdl_mesh.cli.peering import close_session, open_cli_session
    from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher

    session = open_cli_session(ZenohOptions.from_args(args))
    try:
        with Discovery(session, args.fleet) as disc:
            disc.wait_for([args.teacher], timeout=args.wait)
        link = ZenohTeacher(session, args.fleet, args.teacher, requester=args.robot, timeout=args.timeout)
        card = link.card()
        check_feature_space(feature_space, card.feature_space, f"teacher {args.teacher}")
        kind = args.kind or next((kd for kd in ("probs", "ranks", "label") if kd in card.kinds), card.kinds[0])
        return kind, link.localize(x, kind), f"teacher {args.teacher}"
    finally:
        close_session(session)


def _top_places(kind: str, answers: np.ndarray, top: int) -> list[list[tuple[int, float]]]:
    import numpy as np

    out: list[list[tuple[int, float]]] = []
    for row in answers:
        if kind == "probs":
            order = np.argsort(-row, kind="stable")[:top]
            out.append([(int(c), float(row[c])) for c in order])
        elif kind == "ranks":
            out.append([(int(c), 1.0 / (i + 1)) for i, c in enumerate(np.asarray(row).reshape(-1)[:top])])
        else:
            out.append([(int(row), 1.0)])
    return out


def cmd_localize(args: argparse.Namespace) -> int:
    import numpy as np

    from owdl_mesh.perception.frontend import FrontEnd
    from owdl_mesh.perception.segment import load_segmenter

    if args.top < 1:
        raise ConfigError(f"--top must be >= 1 (got {args.top})")
    if args.threads < 1:
        raise ConfigError(f"--threads must be >= 1 (got {args.threads})")
    images = [read_image(p) for p in args.images]      # every file is checked before any work
    world = _feature_world(args)
    import torch

    front = FrontEnd.of_world(world, load_segmenter(args.segmenter))
    before = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        t0 = time.perf_counter()
        outs = [front(img) for img in images]         # images may differ in size: one at a time
    finally:
        torch.set_num_threads(before)                 # in-process callers (tests) keep theirs
    seconds = {stage: sum(o.seconds.get(stage, 0.0) for o in outs) for stage in outs[0].seconds}
    seconds["front_end"] = time.perf_counter() - t0
    x = np.concatenate([o.x for o in outs])
    t1 = time.perf_counter()
    kind, answers, who = _answers(args, x, front.n_classes, world.feature_space)
    seconds["localize"] = time.perf_counter() - t1
    places = _top_places(kind, answers, args.top)
    grid = world.grid

    def centre(c: int) -> tuple[float | None, float | None]:
        # a model may know more classes than this world has cells: no place on its ground
        if not 0 <= c < grid.n_classes:
            return None, None
        x_c, y_c = grid.cell_center(c)
        return round(float(x_c), 2), round(float(y_c), 2)

    rows = []
    for path, out, top in zip(args.images, outs, places):
        rows.append({"image": path, "nodes": int(out.graphs.node_ptr[-1]),
                     "places": [{"place": c, "score": round(s, 6), "x": centre(c)[0], "y": centre(c)[1]}
                                for c, s in top]})
    if args.format == "json":
        print(json.dumps({"answered_by": who, "kind": kind, "segmenter": front.segmenter.name,
                          "world": str(world.path), "feature_space": world.feature_space, "images": rows,
                          "seconds": {k: round(v, 4) for k, v in seconds.items()}}))
        return 0
    print(printable(f"{who} answered {len(rows)} image(s) ({kind}; segmenter {front.segmenter.name}; "
                    f"front end {seconds['front_end']:.2f} s, localize {seconds['localize']:.2f} s)"))
    print(f"{'image':<28} {'rank':>4} {'place':>5} {'score':>7} {'x (m)':>8} {'y (m)':>8}")
    for row in rows:
        name = printable(row["image"])[-28:]
        for i, pl in enumerate(row["places"]):
            where = "       -        -" if pl["x"] is None else f"{pl['x']:>8.1f} {pl['y']:>8.1f}"
            print(f"{name if i == 0 else '':<28} {i + 1:>4} {pl['place']:>5} {pl['score']:>7.3f} {where}")
    sys.stdout.flush()
    return 0
