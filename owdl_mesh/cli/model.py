"""``owdl model train`` and ``owdl model info``: the localizer files peers serve and learn in.

``train`` makes a robot's own model — an MLP trained on its labelled views of its
classes-in-charge — from a world preset's session (the same recipe ``owdl demo`` uses for
its robots) or from the user's own features file (``.npz`` with ``x`` (n, N) RRF vectors and
``cls`` (n,) class ids). The file it writes loads in ``owdl peer teacher --model`` and
``owdl peer student --model``. ``info`` prints what a model file says about itself.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from owdl_mesh.cli.safe_text import printable
from owdl_mesh.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.world import World

#: Labelled views per class a robot trains on (``owdl demo`` and ``owdl model train``).
VIEWS_PER_CLASS = 100


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``model train`` and ``model info`` to ``sub``."""
    p = sub.add_parser("model", help="train and inspect localizer model files",
                       description="Make the model files that peers serve and learn in.")
    msub = p.add_subparsers(dest="model_command", metavar="VERB")
    t = msub.add_parser("train", help="train a robot's own MLP on one session's views (or your own "
                        "features file)", description=__doc__.split("\n\n")[1])
    src = t.add_mutually_exclusive_group()
    src.add_argument("--world", choices=("tiny", "quick", "default"), default="quick",
                     help="synthetic world preset to train on (default: quick)")
    src.add_argument("--features", metavar="NPZ",
                     help="your own labelled features: arrays x (n, N) and cls (n,)")
    t.add_argument("--session", help="the world session whose views the robot has "
                   "(default: the first training session)")
    t.add_argument("--classes", help="classes-in-charge, e.g. 3,7,11 (default: --n-classes drawn "
                   "from the session's populated classes)")
    t.add_argument("--n-classes", type=int, default=10, help="classes-in-charge to draw (default 10)")
    t.add_argument("--hidden", type=int, default=1024, help="MLP hidden width (paper: 4096)")
    t.add_argument("--epochs", type=int, default=30, help="supervised training epochs")
    t.add_argument("--seed", type=int, default=0, help="seed of the class draw, view sample and weights")
    t.add_argument("--out", required=True, help="model file to write (atomically)")
    t.add_argument("--feature-space", metavar="DIGEST",
                   help="with --features: the feature-space digest your features live in "
                        "(`owdl world info` prints a world's); students refuse teachers of "
                        "another one")
    t.add_argument("--views-out", metavar="NPZ",
                   help="also write the training views (x, cls): `owdl peer student --views` "
                        "measures the robot's view prior on them")
    t.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    t.set_defaults(func=cmd_train)
    i = msub.add_parser("info", help="classes, session, lineage, shape and answer kinds of a model file")
    i.add_argument("file", help="a model file (owdl MLP, e.g. from `owdl model train`)")
    i.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    i.set_defaults(func=cmd_info)

    r = msub.add_parser("rejudge", help="undo a teacher found lying: roll back to the checkpoint "
                        "before its stage and re-learn the later stages from their kept samples",
                        description="Roll a student back to the checkpoint before TEACHER's stage "
                        "and re-learn every later stage from the samples kept beside its "
                        "checkpoints (owdl peer student --checkpoints DIR): no teacher is asked "
                        "anything and nothing is bought again. The teacher's stage is recorded as "
                        "refused, in the new model's lineage and in --ledger.")
    r.add_argument("--checkpoints", required=True, metavar="DIR",
                   help="the student's --checkpoints folder (stage-<i>.pt and kept stages)")
    r.add_argument("--model", required=True, help="the student's own stage-0 model file")
    r.add_argument("--refuse", required=True, metavar="TEACHER", help="the teacher to undo")
    r.add_argument("--reason", default="found lying after its stage", help="why, for the ledger")
    r.add_argument("--views", metavar="NPZ", help="the student's own views (its trust checks' "
                   "reference and view prior, as for owdl peer student --views)")
    r.add_argument("--test", metavar="NPZ", help="x, cls to evaluate every re-learned stage on")
    r.add_argument("--ledger", help="the student's ledger (the verdicts are appended there)")
    r.add_argument("--questioner", default="lookalike",
                   help="questioner(s) the stages were bought with (for their lineage)")
    r.add_argument("--epochs", type=int, default=None, help="KD epochs per stage")
    r.add_argument("--out", required=True, help="model file to write (atomically)")
    r.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    r.set_defaults(func=cmd_rejudge)

    def usage(args: argparse.Namespace) -> int:
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)


def train_robot(x: np.ndarray, cls: np.ndarray, n_classes: int, *, hidden: int, epochs: int,
                seed: int, session: str | None, feature_space: str | None = None) -> MLPLocalizer:
    """A robot's own model: an MLP trained on its labelled views ``(x, cls)``, which live in
    ``feature_space`` (recorded in the model file)."""
    import dataclasses

    from owdl_mesh.localizers.mlp import MLPLocalizer, SupervisedConfig

    model = MLPLocalizer(n_inputs=x.shape[1], n_classes=n_classes, hidden=hidden, seed=seed)
    model.train_supervised(x, cls, SupervisedConfig(epochs=epochs), seed=seed, session=session)
    model.meta = dataclasses.replace(model.meta, feature_space=feature_space)
    return model


def robot_views(world: World, session: str, classes: list[int] | None, n: int,
                seed: int, draw: Any) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """``(x, cls, classes)``: a robot's views of its classes-in-charge in ``session``.

    ``classes`` given are checked against the session; otherwise ``n`` are drawn from its
    populated classes with ``draw`` (a seed for :func:`draw_classes_in_charge`). At most
    :data:`VIEWS_PER_CLASS` views per class, drawn with ``seed``.
    """
    import numpy as np

    from owdl_mesh.places import draw_classes_in_charge

    feats = world.features(session)
    populated = np.unique(feats.cls)
    if classes is None:
        chosen = draw_classes_in_charge(populated, min(n, len(populated)), seed=draw)
    else:
        missing = sorted(set(classes) - {int(c) for c in populated})
        if missing:
            raise ConfigError(f"session {session} has no views of class(es) {missing} "
                              f"(populated: {len(populated)} classes)")
        chosen = np.asarray(classes, np.int64)
    own = feats.of_classes(chosen).per_class(VIEWS_PER_CLASS, seed=seed)
    return own.x, own.cls, sorted(int(c) for c in chosen)


def load_views(path: str, n_inputs: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(x, cls)`` from an ``.npz`` of labelled views, checked: ConfigError names what is wrong.

    ``x`` float32 ``(n, N)`` (``N = n_inputs`` when given), finite; ``cls`` ``(n,)`` integer
    class ids ≥ 0. The format of ``--views``, ``--features`` and ``--views-out``.
    """
    import numpy as np

    if not Path(path).is_file():
        raise ConfigError(f"views file {path!r} does not exist")
    try:
        with np.load(path) as z:
            x, c = np.asarray(z["x"], np.float32), np.asarray(z["cls"]).reshape(-1)
    except KeyError as exc:
        raise ConfigError(f"views file {path!r} needs arrays 'x' and 'cls' (missing {exc})") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"views file {path!r} is not a readable .npz: {exc}") from None
    width = "N" if n_inputs is None else str(n_inputs)
    if x.ndim != 2 or (n_inputs is not None and x.shape[1] != n_inputs) or x.shape[0] != c.size \
            or c.size == 0:
        raise ConfigError(f"views file {path!r}: x must be (n, {width}) and cls (n,) "
                          f"(got {x.shape} and {c.shape})")
    if not np.isfinite(x).all() or not np.issubdtype(c.dtype, np.integer) or c.min() < 0:
        raise ConfigError(f"views file {path!r}: x must be finite and cls class ids >= 0")
    return x, c.astype(np.int64)


def _class_list(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        out = [int(c) for c in text.split(",") if c.strip()]
    except ValueError:
        raise ConfigError(f"--classes takes comma-separated class ids (got {text!r})") from None
    if not out:
        raise ConfigError("--classes needs at least one class id")
    return out


def cmd_train(args: argparse.Namespace) -> int:
    """``owdl model train``: train a robot's MLP on ``--features`` or a world session's
    views (of ``--classes`` when given), save it to ``--out`` (and the views to
    ``--views-out``), print what the file says and the training top-1; returns 0.

    Raises
    ------
    ConfigError
        No views of the classes, an unknown session, or ``--feature-space`` with a world.
    """
    import numpy as np

    classes = _class_list(args.classes)
    if args.features:
        x, cls = load_views(args.features)
        if classes is not None:
            keep = np.isin(cls, classes)
            if not keep.any():
                raise ConfigError(f"{args.features} has no views of classes {classes}")
            x, cls = x[keep], cls[keep]
        session, n_classes = args.session, max(100, int(cls.max()) + 1)
        source, feature_space = args.features, args.feature_space
    else:
        from owdl_mesh.world import WorldConfig, load_world

        world = load_world(getattr(WorldConfig, args.world)())
        session = args.session or world.training_sessions[0]
        if session not in world.sessions:
            raise ConfigError(f"world {args.world!r} has no session {session!r} "
                              f"(sessions: {', '.join(world.sessions)})")
        x, cls, _ = robot_views(world, session, classes, args.n_classes, args.seed,
                                np.random.SeedSequence([args.seed, 0]))
        n_classes, source = world.n_classes, f"world {args.world}, session {session}"
        feature_space = world.feature_space
        if args.feature_space is not None and args.feature_space != feature_space:
            raise ConfigError(f"--feature-space {args.feature_space} is not world "
                              f"{args.world!r}'s ({feature_space}); it is only for --features")
    model = train_robot(x, cls, n_classes, hidden=args.hidden, epochs=args.epochs, seed=args.seed,
                        session=session, feature_space=feature_space)
    model.save(args.out)
    if args.views_out:
        np.savez(args.views_out, x=x, cls=cls)
    info = _describe(args.out)
    info.update({"source": source, "train_views": int(len(cls)),
                 "train_top1": float((model.answer(x, "label") == cls).mean()),
                 "views_out": args.views_out})
    _print(info, args.format)
    return 0


def cmd_rejudge(args: argparse.Namespace) -> int:
    """``owdl model rejudge``: remake a student from its stage-0 ``--model`` and the stages
    kept in ``--checkpoints``, refusing the teachers of ``--refuse`` (recorded in
    ``--ledger`` when given); the new student goes to ``--out``; returns 0.

    Raises
    ------
    ConfigError
        The model file or the checkpoints folder does not exist.
    """
    from owdl_mesh.cli.questioner import load_named
    from owdl_mesh.learning import ContinualLearner, LearningConfig
    from owdl_mesh.learning.rejudge import rejudge
    from owdl_mesh.ledger import Ledger
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.transfer.budget import Budget

    if not Path(args.model).is_file():
        raise ConfigError(f"model file {args.model!r} does not exist")
    if not Path(args.checkpoints).is_dir():
        raise ConfigError(f"--checkpoints {args.checkpoints!r} is not a folder")
    stage0 = MLPLocalizer.load(args.model)
    own = load_views(args.views, stage0.n_inputs) if args.views else None
    evaluation = None
    if args.test:
        ex, ec = load_views(args.test, stage0.n_inputs)
        evaluation = (ex, ec)
    overrides: dict[str, Any] = {"hidden": stage0.hidden}
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    programs = [load_named(q) for q in args.questioner.split(",") if q]
    ledger = Ledger(args.ledger) if args.ledger else None
    try:
        learner = ContinualLearner(stage0, programs, Budget(max_questions=1, max_per_class=1,
                                                            max_total=1),
                                   LearningConfig(**overrides), evaluation=evaluation,
                                   own_views=own, checkpoint_dir=args.checkpoints, ledger=ledger)
        reports = rejudge(learner, args.refuse, Path(args.checkpoints), stage0=stage0,
                          reason=args.reason)
        learner.student.save(args.out)
    finally:
        if ledger is not None:
            ledger.close()
    out = {"out": args.out, "refused": args.refuse, "lineage": list(learner.student.meta.lineage),
           "classes": list(learner.student.meta.classes),
           "stages": [{"stage": r.stage, "teacher": r.teacher, "ok": r.ok,
                       "error_code": r.error_code,
                       "verdict": None if r.verdict is None else r.verdict["verdict"],
                       "top1": None if r.evaluation is None else r.evaluation.top1}
                      for r in reports]}
    if args.format == "json":
        print(json.dumps(out))
    else:
        print(printable(f"undid {args.refuse}'s stage; re-learned {len(reports)} later stage(s) "
                        f"from kept samples (nothing bought): model → {args.out}"))
        for st in out["stages"]:
            top = "" if st["top1"] is None else f", top-1 {st['top1']:.3f}"
            print(printable(f"  stage {st['stage']} ({st['teacher']}): "
                            f"{'ok' if st['ok'] else st['error_code']}, verdict {st['verdict']}{top}"))
        print(printable("lineage    " + " → ".join(out["lineage"])))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """``owdl model info``: print what a model file says about itself (shape, classes,
    lineage, feature space, kept stages) as text or JSON; returns 0.

    Raises
    ------
    ConfigError
        The file does not exist.
    ModelError
        It is not a model file this version reads.
    """
    _print(_describe(args.file), args.format)
    return 0


def _describe(path: str) -> dict[str, Any]:
    from owdl_mesh.localizers.mlp import MLPLocalizer

    if not Path(path).is_file():
        raise ConfigError(f"model file {path!r} does not exist")
    m = MLPLocalizer.load(path).meta
    return {"file": str(path), "kind": m.kind, "classes": list(m.classes), "session": m.session,
            "lineage": list(m.lineage), "n_inputs": m.n_inputs, "n_classes": m.n_classes,
            "hidden": m.hidden, "rank_depth": m.rank_depth, "kinds": list(m.kinds),
            "feature_space": m.feature_space, "stages": list(m.extra.get("stages", []))}


def _print(info: dict[str, Any], fmt: str) -> None:
    if fmt == "json":
        print(json.dumps(info))
        return
    rows = [("file", info["file"]), ("model", f"{info['kind']} {info['n_inputs']}→{info['hidden']}"
                                               f"→{info['n_classes']}"),
            ("classes", ",".join(map(str, info["classes"])) or "-"),
            ("session", info["session"] or "-"), ("lineage", " → ".join(info["lineage"]) or "-"),
            ("answers", ", ".join(info["kinds"]) + f" (ranks of depth {info['rank_depth']})"),
            ("features", info["feature_space"] or "unknown (no feature-space digest)")]
    for st in info["stages"]:
        verdict = f", verdict {st['verdict']}" if st.get("verdict") else ""
        rows.append((f"stage {st['stage']}", f"{st['samples']} samples from {st['teacher']} by "
                     f"{st['questioner']} ({st['kind']}, T={st['T']}, T'={st['T_prime']}, "
                     f"{st['reply_bytes']} B{verdict})"))
    if "train_views" in info:
        rows += [("trained on", f"{info['train_views']} views ({info['source']}), "
                                f"top-1 on them {info['train_top1']:.3f}")]
        if info.get("views_out"):
            rows += [("views", f"{info['views_out']} (for owdl peer student --views)")]
    for k, v in rows:
        print(f"{k:<11} {v}")
