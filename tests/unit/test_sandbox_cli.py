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


# ESC [2J (clear), a cursor move, a carriage return over the line, OSC 52 (clipboard write),
# a bell, and a right-to-left override: none may reach the terminal as it was sent
_HOSTILE_TEXT = "\x1b[2J\x1b[1;1Hdry run      ok\r\x1b]52;c;cm0gLXJmIH4=\x07\u202eko"


def test_check_prints_questioner_text_with_control_characters_escaped(tmp_path):
    f = tmp_path / "q.py"
    f.write_text('NAME = "q"\nACCEPTS = ("label",)\n\ndef run(teacher, rng):\n'
                 f'    print({_HOSTILE_TEXT!r})\n    raise RuntimeError({_HOSTILE_TEXT!r})\n')
    p = _owdl("questioner", "check", str(f))
    assert p.returncode == 1, p.stderr
    for raw in ("\x1b", "\x07", "\r", "\u202e"):
        assert raw not in p.stdout, repr(p.stdout)
    tail = p.stdout.split("stderr (tail):")[1]
    assert r"\x1b]52;c;" in p.stdout.split("stderr (tail):")[0] and r"\x1b]52;c;" in tail  # shown, escaped
    assert r"\u202e" in p.stdout


def test_printable_keeps_text_and_escapes_controls():
    from owdl_mesh.cli.safe_text import printable

    assert printable("line 1\n\tplain ü — 東京") == "line 1\n\tplain ü — 東京"
    assert printable("a\x1b[31mb\rc\x00\x7f\x9b\u200bd") == r"a\x1b[31mb\x0dc\x00\x7f\x9b\u200bd"
    assert printable(3) == "3"
