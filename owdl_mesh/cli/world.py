"""``owdl world build`` and ``owdl world info``: the synthetic campus (or NCLT data) as datasets.

Which world: ``--preset`` (default / quick / tiny), optionally a ``--config`` TOML file
(keys of :class:`owdl_mesh.world.WorldConfig`, unknown keys rejected) and overrides
``--seed``, ``--difficulty``, ``--views-per-class``; or ``--nclt ROOT`` for NCLT-format data.

``owdl world info`` with none of those lists what the cache holds and which preset each
world is (``owdl demo`` builds ``quick``; plain ``owdl world build`` builds ``default``);
with one, it describes that world, or says it is not built, naming its preset and the
command that builds it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import TYPE_CHECKING, Any

from owdl_mesh.errors import WorldError

if TYPE_CHECKING:
    from owdl_mesh.world import World, WorldConfig


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``world build``, ``world info`` and ``world export`` to ``sub``."""
    p = sub.add_parser("world", help="build and inspect the world datasets (synthetic campus or NCLT)",
                       description="Build and inspect the per-session datasets the pipeline learns from.")
    wsub = p.add_subparsers(dest="world_command", metavar="VERB")
    b = wsub.add_parser("build", help="render views, build scene graphs, train the embedding GCN, cache",
                        description="Build the world (or load it if it is cached already).")
    _selection(b)
    b.add_argument("--segmenter", metavar="NAME|FILE",
                   help="with --nclt: segment the camera images under ROOT/images/<date>/[lb3/]<camera>/ "
                   "with this segmenter (palette, segformer[:MODEL], a file, module:attr or entry point) "
                   "and cache the label maps, instead of reading ROOT/labels/")
    b.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    b.set_defaults(func=_build)
    i = wsub.add_parser("info", help="what the cache holds (which preset each world is); with a "
                        "selection, one world's sessions, classes, sizes and GCN accuracy",
                        description="Without --preset/--config/--seed/…: list the cached worlds and "
                                    "their presets. With them: describe that world (it must be built).")
    _selection(i, preset_default=None)
    i.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    i.set_defaults(func=_info)
    from owdl_mesh.cli.world_show import add_show

    add_show(wsub)

    e = wsub.add_parser("export", help="write one session's views (x, cls) to an .npz: the --test "
                        "file of `owdl peer student`, or --views/--features",
                        description="Write a session's RRF views and classes to FILE.npz (arrays x, "
                                    "cls), building the world first if it is not cached.")
    _selection(e, preset_default="quick")
    e.add_argument("--session", default="test",
                   help="a session name, or test / embedding (default: test, the world's test session)")
    e.add_argument("--classes", help="only these classes, e.g. 3,7,11 (default: every class the "
                   "session has views of)")
    e.add_argument("--out", required=True, help=".npz file to write (atomically)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar while building")
    e.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    e.set_defaults(func=_export)

    def usage(args: argparse.Namespace) -> int:
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)


def _selection(p: argparse.ArgumentParser, preset_default: str | None = "default") -> None:
    p.add_argument("--preset", choices=("default", "quick", "tiny"), default=preset_default,
                   help="synthetic world preset (`owdl demo` and `owdl experiment --quick` use quick)"
                   + ("" if preset_default else "; without it and the flags below: list the cache"))
    p.add_argument("-c", "--config", metavar="TOML", help="world settings file (WorldConfig keys)")
    p.add_argument("--seed", type=int, help="world seed (default: the preset's, 0)")
    p.add_argument("--difficulty", type=float,
                   help="0..1: viewpoint jitter, segmentation noise, date changes (default: the preset's)")
    p.add_argument("--views-per-class", type=int,
                   help="views rendered per class and session (default: the preset's)")
    p.add_argument("--cache-dir", help="default: $OWDL_CACHE or ~/.cache/owdl_mesh")
    p.add_argument("--nclt", metavar="ROOT", help="read NCLT-format data under ROOT instead")
    p.add_argument("--camera", default="Cam1", help="NCLT camera folder that looks forward")


def _config(args: argparse.Namespace) -> WorldConfig:
    from owdl_mesh.world import WorldConfig

    cfg = (WorldConfig.from_toml(args.config) if args.config
           else getattr(WorldConfig, args.preset or "default")())
    changes = {k: v for k, v in (("seed", args.seed), ("difficulty", args.difficulty),
                                 ("views_per_class", args.views_per_class)) if v is not None}
    return dataclasses.replace(cfg, **changes) if changes else cfg


def _open(args: argparse.Namespace, build: bool, workers: int | None = None, progress: bool = True) -> World:
    if args.nclt:
        from owdl_mesh.world.nclt import NCLTConfig, load_nclt

        labels = _segment_nclt(args, progress) if getattr(args, "segmenter", None) else None
        return load_nclt(args.nclt, NCLTConfig(camera=args.camera), cache_dir=args.cache_dir,
                         progress=progress, labels_dir=labels)
    if getattr(args, "segmenter", None):
        from owdl_mesh.errors import ConfigError

        raise ConfigError("--segmenter goes with --nclt ROOT (the synthetic world draws its own label maps)")
    from owdl_mesh.world import cached_world, load_world

    cfg = _config(args)
    if build:
        return load_world(cfg, cache_dir=args.cache_dir, progress=progress, workers=workers)
    w = cached_world(cfg, cache_dir=args.cache_dir)
    if w is None:
        raise WorldError(_not_built(args, cfg))
    return w


def _segment_nclt(args: argparse.Namespace, progress: bool) -> Any:
    """Segment the NCLT camera images into the label-map cache; the folder load_nclt reads."""
    from pathlib import Path

    from owdl_mesh.errors import NCLTError
    from owdl_mesh.perception.segment import load_segmenter
    from owdl_mesh.world.cache import cache_root
    from owdl_mesh.world.nclt import discover_sessions
    from owdl_mesh.world.nclt_images import segment_nclt_images

    root = Path(args.nclt).expanduser()
    if not root.is_dir():
        raise NCLTError(f"NCLT root {root} is not a directory")
    sessions = discover_sessions(root)
    if not sessions:
        raise NCLTError(f"no groundtruth_<date>.csv under {root} or {root / 'ground_truth'}")
    segmenter = load_segmenter(args.segmenter)
    report = segment_nclt_images(root, segmenter, sessions, camera=args.camera,
                                 cache_dir=cache_root(args.cache_dir), progress=progress)
    print(f"owdl: {report.summary()}", file=sys.stderr, flush=True)
    return report.labels_dir


def _build_command(args: argparse.Namespace) -> str:
    """The ``owdl world build`` command line for the selection in ``args``."""
    parts = ["owdl world build"]
    if args.config:
        parts.append(f"--config {args.config}")
    else:
        parts.append(f"--preset {args.preset or 'default'}")
    for flag, value in (("--seed", args.seed), ("--difficulty", args.difficulty),
                        ("--views-per-class", args.views_per_class), ("--cache-dir", args.cache_dir)):
        if value is not None:
            parts.append(f"{flag} {value}")
    return " ".join(parts)


def _not_built(args: argparse.Namespace, cfg: WorldConfig) -> str:
    from owdl_mesh.world.cache import cache_root, cached_worlds, preset_of

    preset = preset_of(cfg.cache_key())
    what = f"preset {preset!r}" if preset else "this custom world"
    have = [e.get("preset") or f"custom {e['cache_key']}" for e in cached_worlds(args.cache_dir)]
    cached = (f"cached: {', '.join(have)} (`owdl world info` lists them)" if have
              else "nothing is cached there yet")
    return (f"world {cfg.cache_key()} ({what}) is not built yet in {cache_root(args.cache_dir)}; "
            f"build it with `{_build_command(args)}`; {cached}")


def _selected(args: argparse.Namespace) -> bool:
    return any(v is not None for v in (args.preset, args.config, args.seed, args.difficulty,
                                       args.views_per_class, args.nclt))


def _list_cache(args: argparse.Namespace) -> int:
    """``owdl world info`` without a selection: what is cached, and which preset each is."""
    from owdl_mesh.world.cache import cache_root, cached_worlds

    root = cache_root(args.cache_dir)
    worlds = cached_worlds(args.cache_dir)
    if args.format == "json":
        print(json.dumps({"cache": str(root), "worlds": worlds}, indent=1))
        return 0
    print(f"cache {root}" + ("" if args.cache_dir else "  ($OWDL_CACHE, else ~/.cache/owdl_mesh)"))
    if not worlds:
        print("no worlds built yet: `owdl world build --preset quick` builds the one `owdl demo` "
              "uses (`--preset tiny` for a fast first look)")
        return 0
    print(f"{'preset':<9} {'classes':>7} {'sessions':>8} {'views':>7} {'views/class':>11} "
          f"{'seed':>4} {'built in':>8}  key")
    for e in worlds:
        if "error" in e:
            print(f"{'?':<9} {e['path']}: {e['error']}")
            continue
        name = e["preset"] or ("nclt" if e["source"] == "nclt" else "custom")
        built = "-" if e["built_s"] is None else f"{e['built_s']:.0f} s"
        vpc = "-" if e["views_per_class"] is None else str(e["views_per_class"])
        seed = "-" if e["seed"] is None else str(e["seed"])
        print(f"{name:<9} {e['n_classes']:>7} {e['sessions']:>8} {e['views']:>7} {vpc:>11} "
              f"{seed:>4} {built:>8}  {e['cache_key']}")
    first = next((e["preset"] for e in worlds if e.get("preset")), "quick")
    print(f"\none world's sessions and GCN accuracy: owdl world info --preset {first}")
    return 0


def _print(info: dict[str, Any], fmt: str) -> None:
    if fmt == "json":
        print(json.dumps(info, indent=1))
        return
    g = info["grid"]
    preset = f"preset {info['preset']}, " if info.get("preset") else ""
    print(f"world      {info['path']}  ({info['source']}, {preset}key {info['cache_key']})")
    print(f"classes    {info['n_classes']} ({g['rows']}×{g['cols']} grid over "
          f"x {g['x_min']:.1f}..{g['x_max']:.1f} m, y {g['y_min']:.1f}..{g['y_max']:.1f} m); "
          f"k-hot RRF k={info['k']}")
    print(f"features   {info['feature_space']}  (feature space: embedding GCN, RRF N/k, grid)")
    print(f"embedding  {info['embedding_session']}    test {info['test_session']}    "
          f"training sessions {len(info['training_sessions'])}")
    t = info.get("timings_s") or {}
    if t:
        print("build      " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
    print()
    print(f"{'session':<12} {'role':<10} {'views':>7} {'classes':>7} {'GCN top-1':>9}")
    for s in info["sessions"]:
        role = ("embedding" if s == info["embedding_session"] else "test"
                if s == info["test_session"] else f"train {info['training_sessions'].index(s)}"
                if s in info["training_sessions"] else "")
        acc = info["gcn_accuracy"].get(s, float("nan"))
        print(f"{s:<12} {role:<10} {info['views'][s]:>7} "
              f"{info['populated_classes'].get(s, 0):>7} {100 * acc:>8.1f}%")
    for s, sk in (info.get("skipped") or {}).items():
        if any(sk.values()):
            print(f"skipped    {s}: " + ", ".join(f"{k} {v}" for k, v in sk.items()), file=sys.stderr)


def _emit(info: dict[str, Any], fmt: str) -> int:
    try:
        _print(info, fmt)
        sys.stdout.flush()
    except BrokenPipeError:  # `owdl world info | head`: the reader left, that is fine
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _build(args: argparse.Namespace) -> int:
    w = _open(args, build=True, workers=args.workers, progress=not args.no_progress)
    return _emit(_with_preset(w.info()), args.format)


def _info(args: argparse.Namespace) -> int:
    if not _selected(args):
        return _list_cache(args)
    return _emit(_with_preset(_open(args, build=False).info()), args.format)


def _export(args: argparse.Namespace) -> int:
    """``owdl world export``: a session's views as ``x`` (n, N) float32 and ``cls`` (n,) int64."""
    import os
    from pathlib import Path

    import numpy as np

    from owdl_mesh.errors import ConfigError

    w = _open(args, build=True, progress=not args.no_progress)
    session = {"test": w.test_session, "embedding": w.embedding_session}.get(args.session, args.session)
    feats = w.features(session)  # an unknown name: WorldError listing the sessions
    populated = sorted(int(c) for c in np.unique(feats.cls))
    if args.classes:
        try:
            wanted = sorted({int(c) for c in args.classes.split(",") if c.strip()})
        except ValueError:
            raise ConfigError(f"--classes takes class ids like 3,7,11 (got {args.classes!r})") from None
        missing = sorted(set(wanted) - set(populated))
        if not wanted or missing:
            raise ConfigError(f"session {session} has no views of class(es) {missing or wanted} "
                              f"(it has {len(populated)} classes: {_ranges(populated)})")
        feats = feats.of_classes(np.asarray(wanted, np.int64))
    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out must end in .npz (got {args.out!r})")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.npz")
    np.savez(tmp, x=np.asarray(feats.x, np.float32), cls=np.asarray(feats.cls, np.int64))
    os.replace(tmp, out)
    classes = sorted(int(c) for c in np.unique(feats.cls))
    info = {"out": str(out), "session": session, "views": len(feats.cls), "classes": classes,
            "n_inputs": int(feats.x.shape[1]), "cache_key": w.info().get("cache_key")}
    if args.format == "json":
        print(json.dumps(info))
    else:
        print(f"wrote {out}: {info['views']} views of {len(classes)} classes ({_ranges(classes)}) "
              f"of session {session}; evaluate a student on it with `owdl peer student … --test {out}`")
    return 0


def _ranges(classes: list[int]) -> str:
    """``0-3,7,9-10`` for ``[0, 1, 2, 3, 7, 9, 10]``."""
    out: list[str] = []
    for c in classes:
        if out and out[-1].split("-")[-1] == str(c - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{c}"
        else:
            out.append(str(c))
    return ",".join(out)


def _with_preset(info: dict[str, Any]) -> dict[str, Any]:
    from owdl_mesh.world.cache import preset_of

    return {**info, "preset": preset_of(info.get("cache_key")) if info["source"] == "synthetic" else None}
