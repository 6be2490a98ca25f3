"""``owdl experiment``: the paper's recursive teacher-to-student scenario (docs/design.md §5).

Prints the table (mean ± std over students), writes ``results.json``, ``results.csv`` and
the plots under ``--out``; ``--format json`` prints the JSON document instead of the table.
Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from owdl_mesh.experiment import ExperimentConfig


#: What ``--quick`` runs (ExperimentConfig.quick(); tests/unit/test_experiment_cli.py keeps the
#: two equal) and how long it took here.
QUICK_HELP = ("a smoke run, not the paper's numbers: the quick world (100 classes, 20 views per class), "
              "students 0 and 1, the six schemes random, rr, entropy, mixup, replay, lookalike at "
              "T = 2 and 20 (T′ = 5,000), three stages, hidden width 1024, plus the upper bound. "
              "Measured on the 2-core development box while other jobs ran (load ≈ 4): 81 s with "
              "the quick world cached; building that world first adds ≈ 50 s")


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers (got {text!r})") from None


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``owdl experiment``."""
    p = sub.add_parser("experiment", help="run the paper's experiment (accuracy vs KT cost)",
                       description="Students on sessions s, teachers on (6i+s) mod 25, schemes × T sweep, "
                                   "three stages; prints mean ± std over students.")
    p.add_argument("--quick", action="store_true", help=QUICK_HELP)
    p.add_argument("--world", choices=("default", "quick", "tiny"), default=None,
                   help="world preset (default: 'quick' with --quick, else 'default')")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML file with an [experiment] table (flags override it)")
    p.add_argument("--schemes", type=_names, default=None,
                   help="comma-separated questioner references: built-in names, files, module:attr, entry points")
    p.add_argument("--t", "--T", dest="t_values", type=_ints, default=None, help="T sweep, e.g. 1,2,5,10")
    p.add_argument("--students", type=_ints, default=None, help="student session indices, e.g. 0,1,2")
    p.add_argument("--stages", type=int, default=None, help="teachers per student (default 3)")
    p.add_argument("--questions", type=int, default=None, help="T′: questions per transfer")
    p.add_argument("--teacher-type", choices=("mlp", "retrieval", "label"), default=None,
                   help="mlp (probs), retrieval (ranks only) or label (label only)")
    p.add_argument("--codec", default=None, help="sample-set codec of the replies (default plain)")
    p.add_argument("--init-route", choices=("supervised", "gcn"), default=None,
                   help="initial models: supervised MLP, or per-robot GCN distilled into the MLP")
    p.add_argument("--compare-routes", action="store_true", help="also report the other route's stage-0 accuracy")
    p.add_argument("--no-upper-bound", action="store_true", help="skip the supervised upper bound")
    p.add_argument("--eval-session", default=None,
                   help="views scored: test (default; for reported results), validation (a training "
                        "session no robot uses; tune here) or a session name")
    p.add_argument("--world-seed", type=int, default=None,
                   help="seed of the synthetic world (a different campus; built and cached on first use)")
    p.add_argument("--paper-protocol", action="store_true",
                   help="self-replay through random RR questions, Adam at lr 3e-3, batch 256, no "
                        "self-replay budget (LearningConfig.paper) and T′ = 10,000: the run of "
                        "docs/results.md's \"The run (paper's protocol)\"")
    p.add_argument("--liar", metavar="MODE@STAGE", default=None,
                   help="teacher STAGE of every student lies: shuffle, noise, poison, partial, "
                        "adaptive, lazy (trained on one view per class) or absent (never met, the "
                        "reference); adds top-1 on the honest robots' classes")
    p.add_argument("--no-trust", action="store_true",
                   help="turn the students' trust checks off (every transfer is learned)")
    p.add_argument("--seed", type=int, default=None, help="seed of the robots' class draws and training (default 0)")
    p.add_argument("--workers", type=int, default=None, help="processes (default 2)")
    p.add_argument("--executor", metavar="local|ray[=ADDRESS]", default=None,
                   help="where the work units run: local (a process pool of --workers, the default), "
                        "ray (a Ray instance here with --workers CPUs, or the cluster $RAY_ADDRESS "
                        "names) or ray=ADDRESS (join that cluster: HOST:PORT of its head, auto, or "
                        "ray://HOST:PORT); needs pip install 'owdl_mesh[cluster]'")
    p.add_argument("--out", type=Path, default=Path("results/experiment"),
                   help="directory for results.json, results.csv and the plots")
    p.add_argument("--no-plots", action="store_true", help="write results.json and results.csv only")
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help="text: the table; json: the results document")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace) -> ExperimentConfig:
    """The run's config: ``--config`` TOML, else ``--quick`` or the default, with each flag
    that was given applied on top (a flag left out keeps the base's value).

    Raises
    ------
    ConfigError
        The TOML is unreadable or a resulting setting is out of range.
    """
    from owdl_mesh.experiment import ExperimentConfig
    from owdl_mesh.world import WorldConfig

    if args.config is not None:
        cfg = ExperimentConfig.from_toml(args.config)
    elif args.quick:
        cfg = ExperimentConfig.quick()
    else:
        cfg = ExperimentConfig()
    changes: dict[str, Any] = {}
    if args.world is not None:
        changes["world"] = getattr(WorldConfig, args.world)()
    if args.world_seed is not None:
        changes["world"] = dataclasses.replace(changes.get("world") or cfg.world, seed=args.world_seed)
    if args.paper_protocol:
        base = changes.get("learning") or cfg.learning
        changes["learning"] = type(base).paper(hidden=base.hidden, epochs=base.epochs,
                                               seed=base.seed)
        changes["questions"] = 10_000  # the paper's run asked 10,000 (--questions overrides)
    if args.eval_session is not None:
        changes["eval_session"] = args.eval_session
    for name in ("schemes", "t_values", "students", "stages", "questions", "codec", "seed", "workers",
                 "executor"):
        v = getattr(args, name)
        if v is not None:
            changes[name] = v
    if args.teacher_type is not None:
        changes["teacher_type"] = args.teacher_type
    if args.init_route is not None:
        changes["init_route"] = args.init_route
    if args.compare_routes:
        changes["compare_routes"] = True
    if args.no_upper_bound:
        changes["upper_bound"] = False
    if args.liar is not None:
        changes["liar"] = args.liar
    if args.no_trust:
        changes["trust"] = cfg.trust.replace(enabled=False)
    return cfg.replace(**changes) if changes else cfg


def run(args: argparse.Namespace) -> int:
    """``owdl experiment``: run the config of :func:`build_config`, write results.json,
    results.csv (and the plots unless ``--no-plots``) under ``--out``, print the table or
    the JSON document; returns 0.

    Raises
    ------
    QuestionerLoadError
        A scheme names no questioner that loads (checked before any work).
    ConfigError
        The codec is unknown (checked before any work), or a setting is bad.
    """
    from owdl_mesh.cli.questioner import load_named
    from owdl_mesh.errors import ConfigError
    from owdl_mesh.experiment import run_experiment
    from owdl_mesh.transfer.samples import CODECS

    cfg = build_config(args)
    for ref in cfg.schemes:  # fail before hours of work, with the loader's message
        load_named(ref, "--schemes")
    if cfg.codec not in CODECS:
        raise ConfigError(f"unknown codec {cfg.codec!r} (known: {', '.join(sorted(CODECS))})")
    res = run_experiment(cfg, progress=not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    written = [res.write_json(args.out / "results.json"), res.write_csv(args.out / "results.csv")]
    if not args.no_plots:
        written += res.plot(args.out)
    if args.format == "json":
        json.dump(res.to_dict(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(res.table())
        print("wrote " + ", ".join(str(p) for p in written))
    return 0
