"""`owdl questioner check` / `list`, run as the user runs them (a subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(120)


def _owdl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", *args],
                          capture_output=True, text=True, timeout=100)


def test_check_dry_run_reports_budget_time_and_layers():
    p = _owdl("questioner", "check", "rr", "--questions", "500", "--per-class", "3", "--format", "json")
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    d = info["dry_run"]
    assert info["static_check"] == "passed" and d["ok"]
    assert d["questions_used"] == 500 and d["max_questions"] == 500
    assert max(int(v) for v in d["per_class"].values()) <= 3
    assert "seccomp" in d["layers"] and d["wall_s"] > 0


def test_check_rejects_forbidden_import(tmp_path):
    f = tmp_path / "q.py"
    f.write_text('import socket\nNAME = "q"\nACCEPTS = ("probs",)\n\ndef run(teacher, rng):\n    return {}\n')
    p = _owdl("questioner", "check", str(f))
    assert p.returncode == 2
    assert "[questioner.check]" in p.stderr and "'socket'" in p.stderr


def test_check_failing_dry_run_exits_1(tmp_path):
    f = tmp_path / "q.py"
    f.write_text('NAME = "q"\nACCEPTS = ("label",)\n\ndef run(teacher, rng):\n    return {"history": [5]}\n')
    p = _owdl("questioner", "check", str(f))
    assert p.returncode == 1
    assert "FAILED [questioner.selection]" in p.stdout


def test_list_shows_builtins():
    p = _owdl("questioner", "list", "--format", "json")
    assert p.returncode == 0, p.stderr
    names = {r["name"] for r in json.loads(p.stdout)}
    assert {"rr", "entropy"} <= names


def test_worked_example_in_the_docs_passes_the_check(tmp_path):
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "questioners.md").read_text(encoding="utf-8")
    start = doc.index('"""Margin:')
    f = tmp_path / "margin.py"
    f.write_text(doc[start:doc.index("```", start)])
    p = _owdl("questioner", "check", str(f), "--questions", "2000", "--per-class", "5", "--format", "json")
    assert p.returncode == 0, p.stdout + p.stderr
    d = json.loads(p.stdout)["dry_run"]
    assert d["samples"] == 50 and d["questions_used"] == 2000
