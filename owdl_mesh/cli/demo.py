"""``owdl demo``: the paper's recursive scenario over a real mesh, on one machine.

What it does (each step prints progress on stderr)::

    1. world     load (or build, cached) the synthetic campus world       (WorldConfig.quick())
    2. robots    student s=0 and teachers i=1..3 (session (6i+s) mod 25), each with its
                 classes-in-charge; train their MLPs on their own sessions; write the test set
                 (test session, union of everyone's classes)
    3. mesh      spawn 3 `owdl peer teacher` processes (fresh interpreters, listen on free
                 loopback ports, multicast scouting off), wait for each one's ready line
    4. learn     spawn `owdl peer student`: connects to the three endpoints, discovers the
                 teachers by liveliness, meets them in order with the sandboxed entropy
                 questioner, distils, evaluates, checkpoints
    5. audit     stop the teachers, verify every ledger's chain and reconcile each teacher's
                 ledger against the student's; print accuracy per stage and budget per teacher

Everything lands in ``--workdir`` (default ``./runs/demo``, git-ignored): models, ledgers, checkpoints.

Its figures are meant to be the README's on any machine: the demo and every peer it starts
compute with pinned numerics (:data:`PINNED_NUMERICS`: one intra-op thread, MKL's
conditional numerical reproducibility, ATen's baseline CPU kernels), because the thread
count alone changed the trained weights' bits here (1 and 2 threads differ), and so the
figures, between machines.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from owdl_mesh.errors import ConfigError, OwdlError, PeerUnavailable, SandboxUnavailable
from owdl_mesh.transfer.budget import DEFAULT_QUESTIONS

FLEET = "demo"
#: The sample-set codecs (``owdl_mesh.transfer.samples.CODECS``; a unit test keeps them equal),
#: spelled out so ``owdl --help`` does not import numpy.
CODEC_CHOICES = ("plain", "compact", "compact8")
#: The integer flags and the least value each may take.
_AT_LEAST = {"T": 1, "questions": 1, "teachers": 1, "classes": 1, "student_session": 0,
             "hidden": 1, "epochs": 1, "kd_epochs": 1}


def check_args(args: argparse.Namespace) -> None:
    """Every flag's value, before a world is built or a model trained (raises OwdlError)."""
    from owdl_mesh.cli.questioner import load_named

    for name, least in _AT_LEAST.items():
        if getattr(args, name) < least:
            flag = "--T" if name == "T" else "--" + name.replace("_", "-")
            raise ConfigError(f"{flag} must be >= {least} (got {getattr(args, name)})")
    load_named(args.questioner)
    work = Path(args.workdir)
    if work.exists() and not work.is_dir():
        raise ConfigError(f"--workdir {args.workdir} exists and is not a directory")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``demo`` to ``sub``."""
    from owdl_mesh.transfer.questioner import builtin_questioners

    p = sub.add_parser("demo", help="3 teacher peers + 1 student peer on loopback: the paper's "
                       "recursive scenario over the mesh, then the budget audit",
                       description="Build (or load) a world, train a student and its teachers, run "
                       "them as real peers on 127.0.0.1, learn stage by stage, audit the ledgers. "
                       "Every flag is checked before any work starts.")
    p.add_argument("--world", choices=("quick", "tiny", "default"), default="quick",
                   help="synthetic world preset (tiny: 16 classes, for a fast first look)")
    p.add_argument("--questioner", default="lookalike", metavar="NAME|FILE",
                   help="questioner the student sends: one of "
                        f"{', '.join(builtin_questioners())}, a file, module:attr or an installed "
                        "entry point (`owdl questioner list`)")
    p.add_argument("--codec", default="plain", choices=CODEC_CHOICES,
                   help="sample-set codec the student asks for (compact: fewer bytes on the wire)")
    p.add_argument("--T", type=int, default=10, dest="T", help="samples per class bought (KT cost)")
    p.add_argument("--questions", type=int, default=DEFAULT_QUESTIONS, help="T′: questions per transfer")
    p.add_argument("--teachers", type=int, default=3,
                   help="teacher peers (teacher i trains on session (6i+s) mod 25, docs/design.md §5)")
    p.add_argument("--classes", type=int, default=10, help="classes-in-charge per robot")
    p.add_argument("--student-session", type=int, default=0, help="s, the student's session index")
    p.add_argument("--hidden", type=int, default=1024,
                   help="MLP hidden width (the paper's 4096 works too, slower on CPUs)")
    p.add_argument("--epochs", type=int, default=30, help="supervised epochs of each robot's own model")
    p.add_argument("--kd-epochs", type=int, default=10, help="distillation epochs per stage")
    p.add_argument("--workdir", default="runs/demo",
                   help="where models, ledgers, checkpoints and logs go")
    p.add_argument("--unsandboxed", action="store_true",
                   help="teachers run questioners in-process (trusted code only; without this "
                        "flag the demo refuses to run when the sandbox is unavailable)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the robots' classes-in-charge, view samples and model weights "
                        "(the world has its own seed)")
    p.add_argument("--format", choices=("text", "json"), default="text",
                   help="text for people, json for scripts")
    p.set_defaults(func=cmd_demo)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


#: The environment ``owdl demo`` runs itself and its peers under: results that do not depend
#: on the machine's core count or vector unit. MKL_CBWR=COMPATIBLE makes MKL take the same
#: code path on every x86-64 CPU; ATEN_CPU_CAPABILITY=default does the same for PyTorch's own
#: kernels; one thread fixes the order of every reduction. (Measured: with them the weights
#: of a trained robot model are bit-identical at 1 and 2 threads; without them, not.)
PINNED_NUMERICS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                   "MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"}


def pin_numerics() -> None:
    """Set :data:`PINNED_NUMERICS` for this process (before torch computes) and its children."""
    os.environ.update(PINNED_NUMERICS)
    if "torch" in sys.modules:  # imported already: its thread pool has read the old value
        import torch

        torch.set_num_threads(1)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def prepare(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """Steps 1–2: the world, the robots' models and the test set, written under ``work``."""
    import numpy as np

    from owdl_mesh.cli.model import robot_views, train_robot
    from owdl_mesh.world import WorldConfig, load_world

    cfg = {"quick": WorldConfig.quick, "tiny": WorldConfig.tiny, "default": WorldConfig.default}[args.world]()
    t0 = time.monotonic()
    _log(f"[1/5] world: synthetic campus ({args.world}); built once, then cached")
    world = load_world(cfg)
    _log(f"      {world!r} ready in {time.monotonic() - t0:.1f} s")
    sessions = world.training_sessions
    s = args.student_session
    robots = [("student", sessions[s % len(sessions)])]
    robots += [(f"teacher-{i}", sessions[(6 * i + s) % len(sessions)]) for i in range(1, args.teachers + 1)]
    _log(f"[2/5] robots: training {len(robots)} models on their own sessions "
         f"({args.classes} classes-in-charge each, hidden {args.hidden})")
    out: dict[str, Any] = {"robots": {}}
    union: set[int] = set()
    for j, (name, session) in enumerate(robots):
        x, cls, classes = robot_views(world, session, None, args.classes, args.seed + j,
                                      np.random.SeedSequence([args.seed, j]))
        model = train_robot(x, cls, world.n_classes, hidden=args.hidden, epochs=args.epochs,
                            seed=args.seed + j, session=session,
                            feature_space=world.feature_space)
        path = work / f"{name}.pt"
        model.save(path)
        if j == 0:  # the student's own views: its view prior for questioners that take one
            np.savez(work / "student-views.npz", x=x, cls=cls)
        union |= {int(c) for c in classes}
        out["robots"][name] = {"session": session, "classes": classes, "model": str(path),
                               "train": len(cls)}
        _log(f"      {name:<10} session {session}  classes {classes}  ({len(cls)} samples)")
    test = world.features(world.test_session).of_classes(sorted(union))
    np.savez(work / "test.npz", x=test.x, cls=test.cls)
    out["test"] = {"session": world.test_session, "n": len(test), "classes": len(union)}
    return out


class _Child:
    """A peer process; its stderr is forwarded (prefixed) so progress shows as it happens."""

    def __init__(self, name: str, cmd: list[str], log: Path) -> None:
        self.name = name
        self.log = log.open("w")
        # cmd is our own interpreter running `owdl peer ...` with arguments we built (no shell).
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,  # noqa: S603
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._fwd = threading.Thread(target=self._forward, daemon=True)
        self._fwd.start()

    def _forward(self) -> None:
        assert self.proc.stderr is not None  # noqa: S101 - narrows for mypy; Popen(stderr=PIPE)
        with self.proc.stderr:
            for line in self.proc.stderr:
                self.log.write(line)
                self.log.flush()
                if self.name == "student" or " WARNING" in line or "error" in line:
                    print(f"      {line.rstrip()}", file=sys.stderr, flush=True)

    def ready(self) -> dict[str, Any]:
        assert self.proc.stdout is not None  # noqa: S101 - narrows for mypy; Popen(stdout=PIPE)
        line = self.proc.stdout.readline()
        if not line.startswith("{"):
            self.proc.wait(timeout=30)
            self._fwd.join(timeout=5)
            raise PeerUnavailable(f"{self.name} exited before it was ready (code "
                                  f"{self.proc.returncode}); see {self.log.name}")
        info: dict[str, Any] = json.loads(line)
        return info

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        self._fwd.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log.close()


def _require_sandbox() -> None:
    """Fail closed: raise SandboxUnavailable unless the sandboxed runner can be imported.

    The teachers run the student's questioner, foreign code to them; without the sandbox
    it would run in their own processes, which only ``--unsandboxed`` (trusted code) asks for.
    """
    try:
        from owdl_mesh.sandbox import SandboxRunner  # noqa: F401
    except ImportError as exc:
        raise SandboxUnavailable(
            "the questioner sandbox is not available here (cannot import "
            f"owdl_mesh.sandbox.SandboxRunner: {exc}); refusing to run questioners in-process. "
            "Pass --unsandboxed to run trusted questioner code without the sandbox") from None


def cmd_demo(args: argparse.Namespace) -> int:
    """``owdl demo``: the five steps of the module docstring in ``--workdir`` (its old
    ledgers removed first), the report printed as text or JSON; returns 0.

    Raises
    ------
    ConfigError
        Bad flags, or a teacher's ledger does not reconcile with the student's (after the
        report is printed).
    SandboxUnavailable
        The sandbox cannot run here and ``--unsandboxed`` was not given (checked before
        anything is written or trained).
    OwdlError
        A peer failed to start or the student peer failed; its log in ``--workdir`` says why.
    """
    unsandboxed = args.unsandboxed
    check_args(args)
    pin_numerics()  # the same figures on every machine (the README's); children inherit it
    if not unsandboxed:
        _require_sandbox()  # before anything is written or trained
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    for old in work.glob("*.db*"):
        old.unlink()  # a rerun starts fresh ledgers (chains are per run)
    t_start = time.monotonic()
    plan = prepare(args, work)
    py = [sys.executable, "-m", "owdl_mesh.cli.main"]
    teachers = [n for n in plan["robots"] if n != "student"]
    ports = {n: _free_port() for n in teachers}
    _log(f"[3/5] mesh: starting {len(teachers)} teacher peers on 127.0.0.1 "
         f"(ports {', '.join(str(p) for p in ports.values())}, multicast scouting off)")
    children: list[_Child] = []
    student_out: dict[str, Any] | None = None
    try:
        for n in teachers:
            children.append(_Child(n, _teacher_cmd(py, n, args, plan, work, ports[n]), work / f"{n}.log"))
        t_mesh = time.monotonic()
        _log(f"      waiting for {len(children)} teachers to import torch, load their models and "
             f"start their sandboxes (a few seconds each on a busy machine)")
        for c in children:
            info = c.ready()
            _log(f"      {c.name} ready after {time.monotonic() - t_mesh:.1f} s (kinds "
                 f"{','.join(info['kinds'])}; questioner runs under {'+'.join(info['layers']) or '?'})")
        _log(f"[4/5] learn: student peer meets {', '.join(teachers)} in turn "
             f"({args.questioner}, T={args.T}, T′={args.questions})")
        student = _Child("student", _student_cmd(py, args, plan, work, ports), work / "student.log")
        children.append(student)
        assert student.proc.stdout is not None  # noqa: S101 - narrows for mypy; Popen(stdout=PIPE)
        _log("      starting the student peer (imports torch, loads its model, dials the teachers)")
        t_learn = time.monotonic()
        text = student.proc.stdout.read()
        student.proc.wait()
        _log(f"      student peer done after {time.monotonic() - t_learn:.1f} s "
             f"(exit {student.proc.returncode})")
        if student.proc.returncode != 0 or not text.strip():
            raise OwdlError(f"the student peer failed (exit {student.proc.returncode}); see "
                            f"{work / 'student.log'}")
        student_out = json.loads(text.strip().splitlines()[-1])
    finally:
        if children:
            t_stop = time.monotonic()
            _log(f"      stopping {len(children)} peer(s): each withdraws its token, answers what "
                 f"waits, closes its sandbox pool and ledger")
            for c in reversed(children):
                c.stop()
            _log(f"      peers stopped after {time.monotonic() - t_stop:.1f} s")
    _log("[5/5] audit: verifying ledger chains and reconciling each teacher with the student")
    report = {"world": args.world, "questioner": args.questioner, "codec": args.codec, "T": args.T,
              "sandboxed": not unsandboxed, "plan": plan, "student": student_out,
              **_audits(work, teachers), "wall_s": round(time.monotonic() - t_start, 1),
              "workdir": str(work)}
    if args.format == "json":
        print(json.dumps(report))
    else:
        _print_report(report)
    bad = [n for n, a in report["audit"].items() if not a["reconciled"]]
    if bad:
        raise ConfigError(f"ledgers of {', '.join(bad)} do not reconcile with the student's")
    return 0


def _teacher_cmd(py: list[str], name: str, args: argparse.Namespace, plan: dict[str, Any],
                 work: Path, port: int) -> list[str]:
    """The ``owdl peer teacher`` command of teacher ``name``, listening on ``port``."""
    return [*py, "peer", "teacher", "--robot", name, "--fleet", FLEET,
            "--model", plan["robots"][name]["model"], "--ledger", str(work / f"{name}.db"),
            "--max-questions", str(max(args.questions, 1)), "--max-per-class", str(args.T),
            "--max-total", str(args.T * 100), "-l", f"tcp/127.0.0.1:{port}",
            "--no-multicast-scouting"] + (["--unsandboxed"] if args.unsandboxed else [])


def _student_cmd(py: list[str], args: argparse.Namespace, plan: dict[str, Any], work: Path,
                 ports: dict[str, int]) -> list[str]:
    """The ``owdl peer student`` command that meets the teachers of ``ports`` in turn."""
    cmd = [*py, "peer", "student", "--robot", "student", "--fleet", FLEET,
           "--model", plan["robots"]["student"]["model"], "--teachers", ",".join(ports),
           "--questioner", args.questioner, "--codec", args.codec,
           "--max-per-class", str(args.T),
           "--max-questions", str(args.questions), "--test", str(work / "test.npz"),
           "--views", str(work / "student-views.npz"),
           "--checkpoints", str(work / "checkpoints"), "--out", str(work / "student.latest.pt"),
           "--ledger", str(work / "student.db"),
           "--epochs", str(args.kd_epochs), "--hidden", str(args.hidden), "--format", "json",
           "--no-multicast-scouting"]
    for port in ports.values():
        cmd += ["-e", f"tcp/127.0.0.1:{port}"]
    return cmd


def _audits(work: Path, teachers: list[str]) -> dict[str, Any]:
    """The report's ``audit`` (each teacher's chain, reconciled with the student's) and
    ``student_ledger_rows``."""
    from owdl_mesh.cli.audit import audit

    audits = {n: audit(str(work / f"{n}.db"), str(work / "student.db")) for n in teachers}
    return {"audit": {n: {"verified": a["verified"], "rows": a["rows"],
                          "reconciled": a["reconciliation"]["ok"],
                          **a["per_peer"].get("student", {"transfers": 0, "failed": 0, "samples": 0,
                                                           "bytes": 0, "questions": 0})}
                      for n, a in audits.items()},
            "student_ledger_rows": audit(str(work / "student.db"))["rows"]}


def _print_report(r: dict[str, Any]) -> None:
    st = r["student"]
    test = r["plan"]["test"]
    print(f"\nowdl demo — {r['questioner']} questioner, {r['codec']} codec, T={r['T']} samples/class, "
          f"{'sandboxed' if r['sandboxed'] else 'UNSANDBOXED'} on the teachers; "
          f"test: {test['n']} views of {test['classes']} classes ({test['session']})")
    print(f"{'stage':<6} {'teacher':<11} {'top-1':>6} {'bought':>7} {'self-replay':>11}  outcome")
    acc0 = st["stage0"]
    print(f"{0:<6} {'(own data)':<11} {acc0 if acc0 is None else format(acc0, '.3f'):>6} "
          f"{'-':>7} {'-':>11}  own classes only")
    for s in st["stages"]:
        acc = "-" if s["top1"] is None else f"{s['top1']:.3f}"
        print(f"{s['stage']:<6} {s['teacher']:<11} {acc:>6} {s['bought']:>7} {s['self_replay']:>11}  "
              f"{'ok' if s['ok'] else s['error_code']}")
    print("\nbudget audit (teachers' ledgers, hash chains verified, reconciled with the student's):")
    print(f"{'teacher':<11} {'transfers':>9} {'samples':>8} {'questions':>10} {'bytes':>9}  ledger")
    for n, a in r["audit"].items():
        print(f"{n:<11} {a['transfers']:>9} {a['samples']:>8} {a['questions']:>10} {a['bytes']:>9}  "
              f"{a['rows']} rows, {'verified+reconciled' if a['reconciled'] else 'MISMATCH'}")
    print(f"\ndone in {r['wall_s']:.0f} s; models, ledgers and logs in {r['workdir']}")
