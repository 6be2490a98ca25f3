"""The examples and `owdl demo`, run as subprocesses exactly as their READMEs say."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
OWDL = [sys.executable, "-m", "owdl_mesh.cli.main"]

pytestmark = pytest.mark.timeout(300)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Teacher:
    def __init__(self, tmp: Path, port: int, env: dict | None = None) -> None:
        self.proc = subprocess.Popen(
            [*OWDL, "peer", "teacher", "--robot", "t1", "--fleet", "lab", "--model",
             "prototype:0:3,7,11,19", "--ledger", str(tmp / "t1.db"), "-l", f"tcp/127.0.0.1:{port}",
             "--no-multicast-scouting"],  # sandboxed always: a broken sandbox fails these tests
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)

    def __enter__(self):
        line = self.proc.stdout.readline()
        assert json.loads(line)["event"] == "ready", line
        return self

    def __exit__(self, *exc):
        self.proc.terminate()
        self.proc.wait(timeout=30)
        self.proc.stdout.close()


def _run(args, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*OWDL, *args], capture_output=True, text=True, timeout=timeout, **kw)


def test_two_terminals(tmp_path):
    port = _port()
    ep = ["-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]
    with _Teacher(tmp_path, port):
        peers = _run(["peers", "--fleet", "lab", "--format", "json", *ep])
        assert peers.returncode == 0, peers.stderr
        (row,) = json.loads(peers.stdout)["peers"]
        assert row["robot"] == "t1" and row["card"]["classes"] == [3, 7, 11, 19]
        tr = _run(["transfer", "--from", "t1", "--fleet", "lab", "--robot", "s1", "--questioner", "rr",
                   "--max-per-class", "5", "--ledger", str(tmp_path / "s1.db"), "--out",
                   str(tmp_path / "samples.owdl"), "--format", "json", *ep])
        assert tr.returncode == 0, tr.stderr
        summary = json.loads(tr.stdout)
        assert summary["ok"] and 0 < summary["samples"] <= 20
        assert "seccomp" in summary["layers"]  # the teacher ran the questioner in the sandbox
    from owdl_mesh.transfer.samples import SampleSet

    s = SampleSet.decode((tmp_path / "samples.owdl").read_bytes())
    assert len(s) == summary["samples"]
    audit = _run(["audit", str(tmp_path / "t1.db"), "--against", str(tmp_path / "s1.db"),
                  "--format", "json"])
    assert audit.returncode == 0, audit.stderr
    rep = json.loads(audit.stdout)
    assert rep["verified"] and rep["reconciliation"]["ok"] and rep["reconciliation"]["matched"] == 1
    assert rep["per_peer"]["s1"]["samples"] == summary["samples"]


def test_audit_detects_tampering(tmp_path):
    import sqlite3

    from owdl_mesh.ledger import Ledger, LedgerEntry

    with Ledger(tmp_path / "l.db") as led:
        led.append(LedgerEntry(transfer_id="a", role="teacher", robot_id="t", teacher_id="t",
                               student_id="s", questioner="rr", questioner_sha256="0" * 64,
                               outcome="ok", samples=3, per_class={1: 3}))
    db = sqlite3.connect(tmp_path / "l.db")
    db.execute("UPDATE transfers SET samples = 1")
    db.commit()
    db.close()
    r = _run(["audit", str(tmp_path / "l.db")])
    assert r.returncode == 2 and "[ledger.tampered]" in r.stderr


@pytest.mark.slow
def test_questioner_plugin_by_entry_point(tmp_path):
    site = tmp_path / "site"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                          "--no-build-isolation", "--target", str(site),
                          str(ROOT / "examples" / "questioner_plugin")],
                         capture_output=True, text=True, timeout=240)
    assert pip.returncode == 0, pip.stderr
    env = {**os.environ, "PYTHONPATH": str(site)}
    port = _port()
    with _Teacher(tmp_path, port):
        tr = _run(["transfer", "--from", "t1", "--fleet", "lab", "--robot", "s1", "--questioner",
                   "farthest", "--max-per-class", "3", "--max-questions", "2000", "--format", "json",
                   "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"], env=env)
    assert tr.returncode == 0, tr.stderr
    out = json.loads(tr.stdout)
    assert out["ok"] and out["questioner"] == "farthest" and out["questions_used"] == 2000
    assert max(out["per_class"].values()) <= 3


#: How far a figure the README quotes may be from a fresh run's. The demo pins its numerics
#: (owdl_mesh.cli.demo.PINNED_NUMERICS), so on this machine a rerun is bit-identical; the
#: tolerance is for other CPUs and torch builds, where that is designed but not measured.
README_TOLERANCE = 0.02


def readme_tiny_figures() -> tuple[float, int]:
    """(final top-1, bytes per transfer) the README's table quotes for `owdl demo --world tiny`."""
    readme = (ROOT / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| `owdl demo --world tiny` |"))
    top1 = re.search(r"final top-1 (0\.\d+)", row)
    compact = next(line for line in readme.splitlines()
                   if line.startswith("| `owdl demo --world tiny --codec compact` |"))
    plain = re.search(r"instead of ([\d,]+) B", compact)
    assert top1 and plain, (row, compact)
    return float(top1[1]), int(plain[1].replace(",", ""))


@pytest.mark.slow
@pytest.mark.parametrize("codec", ["plain", "compact"])
def test_demo_on_the_tiny_world(tmp_path, codec):
    """plain: the README's own command, `owdl demo --world tiny`, from an empty cache as on a
    fresh clone; its figures must be the README's (issue 25: they had drifted silently).
    compact: small knobs, the codec's bytes."""
    small = ["--hidden", "64", "--epochs", "5", "--kd-epochs", "2", "--classes", "4",
             "--questions", "2000", "--T", "5"] if codec == "compact" else []
    r = _run(["demo", "--world", "tiny", *small, "--workdir", str(tmp_path / "d"),
              "--codec", codec, "--format", "json"],
             env={**os.environ, "OWDL_CACHE": str(tmp_path / "cache")}, timeout=280)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(r.stdout)
    assert rep["sandboxed"]  # the demo never falls back to in-process questioners
    stages = rep["student"]["stages"]
    assert [s["teacher"] for s in stages] == ["teacher-1", "teacher-2", "teacher-3"]
    assert all(s["ok"] for s in stages), stages
    t = 5 if codec == "compact" else 10
    assert all(0 < s["bought"] <= t * 16 for s in stages), stages  # T per predicted class
    if codec == "plain":
        top1, per_transfer = readme_tiny_figures()
        assert abs(stages[-1]["top1"] - top1) <= README_TOLERANCE, (
            f"README says `owdl demo --world tiny` ends at {top1}; this run: {stages[-1]['top1']:.3f}; "
            f"update the README's figures (and say the machine) if the change is meant")
        assert {a["bytes"] for a in rep["audit"].values()} == {per_transfer}, rep["audit"]
    for name, a in rep["audit"].items():
        assert a["verified"] and a["reconciled"] and a["transfers"] == 1, (name, a)
    assert rep["student_ledger_rows"] == 6  # each delivery, then the student's verdict on it
    assert [s["verdict"]["verdict"] for s in stages] != ["refuse"] * 3
    assert rep["codec"] == codec and rep["student"]["codecs"] == [codec] * 3
    # the tiny world has 16 classes: float32 x + float32 probs is 128 B a sample; compact
    # sends k-hot questions as class ids and the top probabilities as float16
    per_sample = [a["bytes"] / a["samples"] for a in rep["audit"].values()]
    ref = 2 * 4 * 16
    assert all((b < ref / 2) if codec == "compact" else (b > ref) for b in per_sample), per_sample
    assert "[4/5] learn" in r.stderr and "top-1 accuracy" in r.stderr
    # no silent gaps (issue 13): the wait for the teachers and the shutdown say what happens
    assert "waiting for 3 teachers to import torch" in r.stderr
    assert re.search(r"teacher-3 ready after \d+\.\d s", r.stderr)
    assert re.search(r"student peer done after \d+\.\d s \(exit 0\)", r.stderr)
    assert re.search(r"stopping 4 peer\(s\).*\n.*peers stopped after \d+\.\d s", r.stderr)
