"""``owdl questioner check FILE`` and ``owdl questioner list``.

``check`` is what a questioner's author runs before sending it anywhere: the static check
(syntax, imports from the allow-list, ``def run(teacher, rng)``, literal metadata), then a
dry run **under the sandbox** against a local stand-in teacher (a
:class:`~owdl_mesh.localizers.prototype.PrototypeLocalizer` over 10 classes, with a replay
buffer when the questioner uses one), and prints budget use, times and the layers that
were active. Exit status: 0 when the dry run succeeded, 1 when it failed (the error code is
printed), 2 when the file does not load or pass the static check.

``list`` shows the built-in questioners (``protocols/``) and those installed as entry
points in the ``owdl_mesh.questioners`` group.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from owdl_mesh.cli.safe_text import printable
from owdl_mesh.spec import KINDS

if TYPE_CHECKING:
    from owdl_mesh.transfer.record import TeacherModel


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``questioner check`` and ``questioner list`` to ``sub``."""
    p = sub.add_parser("questioner", help="check and list questioner programs",
                       description="Check a questioner before it travels; list the known ones.")
    qsub = p.add_subparsers(dest="questioner_command", metavar="VERB")
    c = qsub.add_parser("check", help="static check + sandboxed dry run against a local teacher",
                        description="Static check, then a dry run under the sandbox against a "
                                    "local 10-class prototype teacher.")
    c.add_argument("file", metavar="FILE", help="questioner file, built-in name, module:attr or entry point")
    c.add_argument("--kind", choices=KINDS,
                   help="answer kind of the dry run (default: the questioner's first ACCEPTS)")
    c.add_argument("--questions", type=int, default=1000, metavar="N", help="T′, max questions")
    c.add_argument("--per-class", type=int, default=10, metavar="T", help="T, samples per class")
    c.add_argument("--replay", type=int, default=1, metavar="R",
                   help="replay samples per class offered when the questioner uses replay")
    c.add_argument("--seed", type=int, default=0, help="seed of the dry run's rng and stand-in teacher")
    c.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a questioner parameter (repeatable; int/float/bool/str by its default)")
    c.add_argument("--wall-time", type=float, default=60.0, metavar="S", help="wall-clock seconds of the dry run")
    c.add_argument("--think-time", type=float, default=30.0, metavar="S",
                   help="questioner CPU seconds (model time excluded)")
    c.add_argument("--memory-mb", type=int, default=1024, help="memory cap of the sandbox child, MiB")
    c.add_argument("--no-dry-run", action="store_true", help="static check only")
    c.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    c.set_defaults(func=_check)
    ls = qsub.add_parser("list", help="built-in and installed questioners",
                         description="Built-in questioners and entry points in owdl_mesh.questioners.")
    ls.add_argument("--format", choices=("text", "json"), default="text",
                    help="text for people, json for scripts")
    ls.set_defaults(func=_list)

    def usage(args: argparse.Namespace) -> int:
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)


def _params(program: Any, pairs: list[str]) -> dict[str, Any]:
    from owdl_mesh.errors import ConfigError

    out: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or name not in program.params:
            raise ConfigError(f"--param must be NAME=VALUE with NAME one of "
                              f"{', '.join(sorted(program.params)) or '(none)'} (got {pair!r})")
        default = program.params[name]
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                out[name] = text.lower() in ("true", "1")
            elif isinstance(default, (int, float)):
                out[name] = type(default)(float(text)) if isinstance(default, float) else int(text)
            else:
                out[name] = text
        except ValueError:
            raise ConfigError(f"--param {name} must be a {type(default).__name__} (got {text!r})") from None
    return out


def _stand_in_teacher(uses_replay: bool, replay: int, seed: int) -> tuple[TeacherModel, list[int]]:
    import numpy as np

    from owdl_mesh.localizers.base import ReplayBuffer
    from owdl_mesh.localizers.prototype import PrototypeLocalizer
    from owdl_mesh.perception.rrf import random_rr
    from owdl_mesh.transfer.record import TeacherModel

    classes = np.sort(np.random.default_rng(seed).choice(100, size=10, replace=False))
    loc = PrototypeLocalizer.random(classes, n_classes=100, n_inputs=100, k=10, seed=seed)
    rb = None
    if uses_replay:
        x = random_rr(np.random.default_rng(seed + 1), 400, 100, 10)
        rb = ReplayBuffer.from_samples(x, loc.answer(x, "label"), max(replay, 1), seed=seed)
    return TeacherModel(loc, rb), [int(c) for c in classes]


def _check(args: argparse.Namespace) -> int:
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import load_questioner

    program = load_questioner(args.file)  # raises QuestionerLoadError / QuestionerCheckError
    info: dict[str, Any] = {"questioner": program.name, "origin": program.origin,
                            "sha256": program.sha256, "accepts": list(program.accepts),
                            "uses_replay": program.uses_replay, "params": program.params,
                            "static_check": "passed"}
    if args.no_dry_run:
        _emit(info, args.format)
        return 0
    from owdl_mesh.sandbox import SandboxRunner

    params = _params(program, args.param)
    kind = args.kind or program.accepts[0]
    budget = Budget(max_questions=args.questions, max_per_class=args.per_class,
                    max_total=max(args.per_class * 100, 1),
                    max_replay_per_class=args.replay if program.uses_replay else 0,
                    kind=kind, wall_time_s=args.wall_time, think_time_s=args.think_time,
                    memory_mb=args.memory_mb)
    teacher, classes = _stand_in_teacher(program.uses_replay, args.replay, args.seed)
    with SandboxRunner() as runner:
        res = runner.run(program, teacher, budget, seed=args.seed, params=params)
    s = res.summary()
    info["dry_run"] = {
        "ok": res.ok, "error_code": res.error_code, "error_message": res.error_message,
        "kind": kind, "teacher_classes": classes,
        "questions_used": res.questions_used, "max_questions": budget.max_questions,
        "samples": s["samples"], "per_class": s["per_class"], "max_per_class": budget.max_per_class,
        "reply_bytes": res.reply_bytes, "wall_s": s["wall_s"], "think_s": s["think_s"],
        "model_s": s["model_s"], "start_s": res.sandbox.startup_s if res.sandbox else None,
        "layers": list(res.layers), "layer_notes": res.sandbox.layer_notes if res.sandbox else {},
        "stderr_tail": res.stderr[-2000:],
    }
    _emit(info, args.format)
    return 0 if res.ok else 1


def _say(line: str) -> None:
    """Print one line of questioner-controlled text, control characters escaped."""
    sys.stdout.write(printable(line) + "\n")


def _emit(info: dict[str, Any], fmt: str) -> None:
    if fmt == "json":
        print(json.dumps(info, indent=2, sort_keys=True))
        return
    # the questioner wrote much of this (name, params, messages, stderr): shown, never obeyed
    _say(f"questioner   {info['questioner']}  ({info['origin']}, sha256 {info['sha256'][:12]}…)")
    _say(f"accepts      {', '.join(info['accepts'])}; replay: {'yes' if info['uses_replay'] else 'no'}; "
          f"params: {info['params'] or '{}'}")
    _say(f"static check {info['static_check']}")
    d = info.get("dry_run")
    if d is None:
        return
    status = "ok" if d["ok"] else f"FAILED [{d['error_code']}]: {d['error_message']}"
    _say(f"dry run      {status}")
    _say(f"  kind       {d['kind']} (stand-in teacher: 10 prototype classes)")
    _say(f"  questions  {d['questions_used']} / {d['max_questions']}")
    per = d["per_class"]
    _say(f"  samples    {d['samples']} in {len(per)} classes (max {d['max_per_class']} per class"
          f"{', most ' + str(max(per.values())) if per else ''}); reply {d['reply_bytes']} bytes")
    _say(f"  time       wall {d['wall_s']:.3f} s, thinking {d['think_s']:.3f} s CPU, "
          f"model {d['model_s']:.3f} s, child start {d['start_s'] or 0:.3f} s")
    _say(f"  layers     {', '.join(d['layers']) or 'none'}")
    for layer, why in sorted(d["layer_notes"].items()):
        _say(f"    {layer}: {why}")
    if d["stderr_tail"]:
        _say("  stderr (tail):")
        for line in d["stderr_tail"].rstrip("\n").split("\n")[-20:]:  # a CR is shown, not a break
            _say(f"    {line}")


def _list(args: argparse.Namespace) -> int:
    import importlib.metadata

    from owdl_mesh.errors import QuestionerError
    from owdl_mesh.transfer.questioner import ENTRY_POINT_GROUP, builtin_questioners, load_questioner

    rows: list[dict[str, Any]] = []
    refs = [(n, "builtin") for n in builtin_questioners()]
    refs += [(ep.name, f"entry point {ep.value}")
             for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)]
    for ref, where in refs:
        try:
            p = load_questioner(ref)
            rows.append({"name": p.name, "ref": ref, "from": where, "accepts": list(p.accepts),
                         "uses_replay": p.uses_replay, "params": p.params})
        except QuestionerError as exc:
            rows.append({"name": ref, "ref": ref, "from": where, "error": f"[{exc.code}] {exc}"})
    if args.format == "json":
        print(json.dumps(rows, indent=2, sort_keys=True))
        return 0
    for r in rows:
        if "error" in r:
            _say(f"{r['ref']:<12} {r['from']}: {r['error']}")
        else:
            _say(f"{r['ref']:<12} accepts {','.join(r['accepts']):<18} "
                  f"replay {'yes' if r['uses_replay'] else 'no ':<3}  {r['from']}")
    return 0


def load_named(ref: str, flag: str = "--questioner") -> Any:
    """:func:`~owdl_mesh.transfer.questioner.load_questioner`, with a close-match suggestion.

    For the commands that take a questioner reference: a typo (``entrpy``) fails at once,
    before any world is built or any peer is met, naming the valid built-ins (the loader's
    message) and the nearest name ("did you mean 'entropy'?").
    """
    import difflib
    import importlib.metadata

    from owdl_mesh.errors import QuestionerLoadError
    from owdl_mesh.transfer.questioner import ENTRY_POINT_GROUP, builtin_questioners, load_questioner

    try:
        return load_questioner(ref)
    except QuestionerLoadError as exc:
        known = [*builtin_questioners(), *(ep.name for ep in
                                           importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))]
        close = difflib.get_close_matches(ref, known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise QuestionerLoadError(f"{flag}: {exc}{hint}") from None
