"""``owdl experiment --quick --help`` says what --quick runs (issue 13: it said T in 1,10,50, ~1–2 min)."""

from __future__ import annotations

import re

import pytest

from owdl_mesh.cli.main import main


def test_quick_help_matches_what_quick_runs(capsys):
    from owdl_mesh.experiment import ExperimentConfig
    from owdl_mesh.world import WorldConfig

    with pytest.raises(SystemExit):
        main(["experiment", "--quick", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    quick = ExperimentConfig.quick()
    assert quick.world == WorldConfig.quick()
    assert f"{quick.world.views_per_class} views per class" in text
    assert "students " + " and ".join(str(s) for s in quick.students) in text
    assert ", ".join(quick.schemes[:-1]) + ", " + quick.schemes[-1] in text
    assert "T = " + " and ".join(str(t) for t in quick.t_values) + " " in text
    assert f"T′ = {quick.questions:,}" in text and f"hidden width {quick.learning.hidden}" in text
    assert f"{quick.stages} stages" in text or "three stages" in text and quick.stages == 3
    assert re.search(r"Measured .* \d+ s with the quick world cached", text)


def test_claims_print_no_markdown(monkeypatch):
    """Claims in a terminal are plain text (no **…**); docs/results.md keeps its own markup.

    (Already plain at the commit this test came with; it pins that.)
    """
    from owdl_mesh.experiment import report

    fake = [{"claim": "replay > mixup", "holds": False, "numbers": {"replay": 1.0}, "rule": "r"},
            {"claim": "random fails", "holds": True, "numbers": {}, "rule": "r"},
            {"claim": "forgetting", "holds": None, "numbers": {}, "rule": "r"}]
    monkeypatch.setattr(report, "claims", lambda res: fake)
    text = report.claims_text(object())
    assert "**" not in text and "does not hold" in text and "n/a" in text
