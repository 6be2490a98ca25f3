"""A student's trust over the mesh: real peers on loopback, models of two worlds, a liar."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from owdl_mesh.ledger import Ledger
from owdl_mesh.localizers.mlp import MLPLocalizer

from mesh_peers import TeacherProcess, endpoint, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def robots(tmp_path_factory):
    """Models of two tiny worlds (seeds 0 and 1): a student and two teachers of world 0, one
    teacher of world 1; the student's views and a test set of world 0."""
    from owdl_mesh.cli.model import robot_views, train_robot
    from owdl_mesh.world import WorldConfig, load_world

    d = tmp_path_factory.mktemp("trust")
    w0 = load_world(WorldConfig.tiny(), progress=False, workers=1)
    w1 = load_world(dataclasses.replace(WorldConfig.tiny(), seed=1), progress=False, workers=1)
    assert w0.feature_space != w1.feature_space
    out = {"dir": d, "fs0": w0.feature_space, "fs1": w1.feature_space}
    plan = [("student", w0, 0, [0, 1, 2, 3]), ("honest", w0, 6, [4, 5, 6, 7]),
            ("liar", w0, 12, [8, 9, 10, 11]), ("other", w1, 6, [4, 5, 6, 7])]
    for name, w, s, classes in plan:
        session = w.training_sessions[s]
        x, c, _ = robot_views(w, session, classes, 4, 0, None)
        m = train_robot(x, c, w.n_classes, hidden=64, epochs=20, seed=s, session=session,
                        feature_space=w.feature_space)
        m.save(d / f"{name}.pt")
        if name == "student":
            np.savez(d / "views.npz", x=x, cls=c)
    f = w0.features(w0.test_session).of_classes(np.arange(12))
    np.savez(d / "test.npz", x=f.x, cls=f.cls)
    return out


def _student(d, teachers, ports, *extra, robot="s"):
    return subprocess.run(
        [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "student", "--robot", robot,
         "--fleet", "itest", "--model", str(d / "student.pt"), "--teachers", ",".join(teachers),
         "--questioner", "lookalike", "--max-per-class", "5", "--max-questions", "2000",
         "--views", str(d / "views.npz"), "--test", str(d / "test.npz"), "--epochs", "3",
         "--ledger", str(d / f"{robot}.db"), "--out", str(d / f"{robot}.latest.pt"),
         "--format", "json", *extra, *[a for p in ports for a in ("-e", endpoint(p))],
         "--no-multicast-scouting"],
        capture_output=True, text=True, timeout=240, cwd=d)


def test_a_teacher_of_another_world_is_refused_with_no_question_asked(robots):
    d = robots["dir"]
    port = free_port()
    with TeacherProcess("tw1", port, d / "tw1.db", model=str(d / "other.pt")):
        r = _student(d, ["tw1"], [port], robot="s1")
    assert r.returncode == 2, r.stderr[-2000:]
    (st,) = json.loads(r.stdout)["stages"]
    assert (st["ok"], st["error_code"], st["questions"], st["bought"]) == (
        False, "trust.feature_space", 0, 0)
    assert robots["fs0"] in r.stderr and robots["fs1"] in r.stderr  # both digests named
    with Ledger(d / "tw1.db", readonly=True) as t:
        assert t.entries() == []  # the teacher never saw a request
    with Ledger(d / "s1.db", readonly=True) as s:
        (row,) = s.entries()
    assert (row.outcome, row.error_code, row.feature_space) == ("error", "trust.feature_space",
                                                                robots["fs1"])
    info = subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", "model", "info",
                           str(d / "other.pt"), "--format", "json"], capture_output=True, text=True)
    assert json.loads(info.stdout)["feature_space"] == robots["fs1"]


@pytest.mark.slow
def test_a_lying_teacher_is_refused_paid_for_and_never_served(robots):
    d = robots["dir"]
    pl, ph = free_port(), free_port()
    with TeacherProcess("tl", pl, d / "tl.db", model=str(d / "liar.pt"), extra=("--lie", "noise")), \
            TeacherProcess("th", ph, d / "th.db", model=str(d / "honest.pt")):
        r = _student(d, ["tl", "th"], [pl, ph])
        audit = subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", "audit", str(d / "tl.db"),
                                "--against", str(d / "s.db")], capture_output=True, text=True)
        verdicts = subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", "audit",
                                   str(d / "s.db"), "--format", "json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    s1, s2 = json.loads(r.stdout)["stages"]
    assert (s1["teacher"], s1["ok"], s1["error_code"], s1["verdict"]["verdict"]) == (
        "tl", False, "trust.refused", "refuse")
    assert s1["bought"] > 0 and s1["verdict"]["evidence"]["claims"]["outside"] > 0.5
    assert (s2["teacher"], s2["ok"], s2["verdict"]["verdict"]) == ("th", True, "accept")
    assert "verdict on tl: refuse" in r.stderr and "verdict on th: accept" in r.stderr
    # paid for: the liar's ledger and the student's agree it was delivered
    assert audit.returncode == 0, audit.stdout + audit.stderr
    with Ledger(d / "tl.db", readonly=True) as t:
        assert [e.outcome for e in t.entries()] == ["served", "delivered"]
    listed = json.loads(verdicts.stdout)["verdicts"]
    assert [(v["teacher"], v["verdict"]) for v in listed] == [("tl", "refuse"), ("th", "accept")]
    assert listed[0]["reason"] and listed[0]["evidence"]["claims"]
    # never learned, so never served: the saved model knows none of the liar's places, and its
    # lineage (what a serving student's card shows) names each teacher with its verdict
    m = MLPLocalizer.load(d / "s.latest.pt").meta
    assert not {8, 9, 10, 11} & set(m.classes) and {4, 5, 6, 7} <= set(m.classes)
    assert [step.rsplit(":", 1)[-1] for step in m.lineage if step.startswith("stage")] == [
        "refuse", "accept"]
    assert m.feature_space == robots["fs0"]
