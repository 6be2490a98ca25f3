"""examples/monitoring: the Prometheus config and alert rules pass promtool, the Grafana
dashboard loads, and every owdl metric they name is one the peers export."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
HERE = ROOT / "examples" / "monitoring"

pytestmark = pytest.mark.timeout(120)


def _promtool() -> str:
    found = shutil.which("promtool")
    if found is None:
        if os.environ.get("CI"):  # CI installs Debian's prometheus (setup.sh): never skip there
            pytest.fail("promtool is not installed; setup.sh installs Debian's prometheus package")
        pytest.skip("promtool is not installed (Debian package prometheus; setup.sh installs it as root)")
    return found


def test_prometheus_config_and_rules_pass_promtool():
    promtool = _promtool()
    for args in (["check", "config", "prometheus.yml"], ["check", "rules", "rules.yml"]):
        r = subprocess.run([promtool, *args], cwd=HERE, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
    rules = subprocess.run([promtool, "check", "rules", "rules.yml"], cwd=HERE, capture_output=True,
                           text=True, timeout=60)
    assert "5 rules found" in rules.stdout


def _exported(tmp_path) -> set[str]:
    """Every metric family name a teacher (with ledger and pool) and a student export."""
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from owdl_mesh.ledger import Ledger
    from owdl_mesh.localizers import PrototypeLocalizer
    from owdl_mesh.mesh import TeacherPeer
    from owdl_mesh.mesh.metrics import StudentMetrics, TeacherMetrics
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.service.policy import BudgetPolicy
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.record import TeacherModel

    names: set[str] = set()
    runner = SandboxRunner(pool_size=0)
    with Ledger(tmp_path / "t.db") as ledger:
        tm = TeacherMetrics(robot="t", fleet="f")
        peer = TeacherPeer(None, fleet="f", robot_id="t", caps=Budget(), runner=runner,
                           model=TeacherModel(PrototypeLocalizer.random(np.arange(4))),
                           middlewares=[BudgetPolicy()], ledger=ledger, observer=tm)
        tm.watch(peer)
        for reg in (tm.registry, StudentMetrics(robot="s", fleet="f").registry):
            for fam in text_string_to_metric_families(generate_latest(reg).decode()):
                names |= {s.name for s in fam.samples}
    runner.close()
    return names


def test_dashboard_and_rules_name_only_metrics_the_peers_export(tmp_path):
    dash = json.loads((HERE / "grafana-dashboard.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    assert dash["uid"] and len(dash["panels"]) >= 10 and all(exprs)
    exprs += re.findall(r"expr: (.+(?:\n {12}.+)*)", (HERE / "rules.yml").read_text())
    named = {m for e in exprs for m in re.findall(r"\b(owdl_[a-z0-9_]+)", e)}
    exported = _exported(tmp_path)
    assert named and named <= exported, sorted(named - exported)
    # the conventions: counters end _total, durations are _seconds histograms
    ours = {n for n in exported if n.startswith("owdl_")}
    assert all(n.endswith(("_bucket", "_count", "_sum")) for n in ours if "_seconds" in n)
    assert {"owdl_teacher_transfers_total", "owdl_teacher_localize_seconds_bucket",
            "owdl_teacher_queue_depth", "owdl_student_stages_total"} <= ours
