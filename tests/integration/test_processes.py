"""Teachers as separate processes: killed mid-transfer, restarted and rediscovered, two students."""

from __future__ import annotations

import threading

import pytest

from owdl_mesh.ledger import Ledger, reconcile
from owdl_mesh.mesh import Discovery, ZenohTeacher
from owdl_mesh.service.client import NO_RETRY
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner

from mesh_peers import FLEET, SLOW_QUESTIONER, TeacherProcess, endpoint, free_port, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


@pytest.mark.slow
def test_teacher_killed_mid_transfer_then_restarted_and_rediscovered(tmp_path):
    pa, pb = free_port(), free_port()
    slow = QuestionerProgram.from_source(SLOW_QUESTIONER, origin="slow.py")
    a = TeacherProcess("ta", pa, tmp_path / "ta.db", extra=("--max-questions", "10000000"))
    b = TeacherProcess("tb", pb, tmp_path / "tb.db", model="prototype:1:5,9")
    with a, b, session(connect=[endpoint(pa), endpoint(pb)]) as ss, \
            Ledger(tmp_path / "s.db") as sled, Discovery(ss, FLEET) as disc:
        disc.wait_for(["ta", "tb"], timeout=30)
        # one attempt: this test is about what a kill leaves behind (retries: test_service.py)
        link_a = ZenohTeacher(ss, FLEET, "ta", requester="s", timeout=5, ledger=sled, retry=NO_RETRY)
        link_a.card()
        out = {}
        t = threading.Thread(target=lambda: out.setdefault(
            "r", link_a.transfer(slow, Budget(max_questions=5_000_000, kind="label", wall_time_s=60))))
        t.start()
        a.wait_log("transfer")  # the teacher has begun serving it
        a.kill()
        t.join(timeout=120)
        res = out["r"]
        assert not res.ok and res.error_code in ("mesh.unavailable", "mesh.timeout"), res.error_message
        disc.wait_for(["ta"], gone=True, timeout=30)
        # the student's ledger is intact and records the failure; it moves on to another teacher
        assert sled.verify() == 1 and sled.entries()[-1].error_code == res.error_code
        ok_b = ZenohTeacher(ss, FLEET, "tb", requester="s", timeout=10, ledger=sled).transfer(
            load_questioner("rr"), Budget(max_questions=300, kind="label"))
        assert ok_b.ok and set(ok_b.samples.per_class_counts()) <= {5, 9}
        # the killed teacher's ledger never saw a finished row, and still verifies
        with Ledger(tmp_path / "ta.db", readonly=True) as tl:
            assert tl.verify() == 0
        # restarted on the same endpoint: rediscovered by liveliness and serving again
        with TeacherProcess("ta", pa, tmp_path / "ta.db"):
            disc.wait_for(["ta"], timeout=30)
            again = ZenohTeacher(ss, FLEET, "ta", requester="s", timeout=10, ledger=sled).transfer(
                load_questioner("rr"), Budget(max_questions=300, kind="label"))
            assert again.ok
        assert sled.verify() == 3
    with Ledger(tmp_path / "tb.db", readonly=True) as tl, Ledger(tmp_path / "s.db", readonly=True) as sl:
        assert reconcile(tl, sl).ok


def test_two_students_at_once_are_both_served(tmp_path):
    port = free_port()
    with TeacherProcess("tc", port, tmp_path / "tc.db") as tc, \
            session(connect=[endpoint(port)]) as s1, session(connect=[endpoint(port)]) as s2, \
            Ledger(tmp_path / "s1.db") as l1, Ledger(tmp_path / "s2.db") as l2:
        for s in (s1, s2):
            with Discovery(s, FLEET) as d:
                d.wait_for(["tc"], timeout=30)
        results = {}

        def go(name, s, led):
            link = ZenohTeacher(s, FLEET, "tc", requester=name, timeout=20, ledger=led)
            results[name] = [link.transfer(load_questioner("rr"), Budget(max_questions=500, kind="label"),
                                           seed=i) for i in range(3)]

        ts = [threading.Thread(target=go, args=a) for a in (("s1", s1, l1), ("s2", s2, l2))]
        for t in ts:
            t.start()
        for t in ts:
            t.join(timeout=120)
        assert all(r.ok for rs in results.values() for r in rs), \
            [(r.error_code, r.error_message) for rs in results.values() for r in rs]
        assert tc.stop() == 0  # clean shutdown on SIGTERM
    with Ledger(tmp_path / "tc.db", readonly=True) as tl:
        assert tl.totals()["per_peer"].keys() == {"s1", "s2"}
        for sp in ("s1.db", "s2.db"):
            with Ledger(tmp_path / sp, readonly=True) as sl:
                r = reconcile(tl, sl)
                assert r.ok and r.matched == 3


def test_through_a_router(tmp_path):
    """Robots that cannot reach each other directly meet through `owdl router`."""
    import json
    import subprocess
    import sys

    rport, tport = free_port(), free_port()
    router = subprocess.Popen([sys.executable, "-m", "owdl_mesh.cli.main", "router", "-l",
                               endpoint(rport), "--no-multicast-scouting"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert json.loads(router.stdout.readline())["role"] == "router"
        # Both dial the router as Zenoh *clients*: two peers behind a router in its default
        # peer_to_peer routing expect to reach each other directly, and do not hear of each
        # other's declarations through it (docs/deployment.md).
        with TeacherProcess("tr", tport, tmp_path / "tr.db", listen=False,
                            extra=("-m", "client", "-e", endpoint(rport))), \
                session(connect=[endpoint(rport)], mode="client") as ss, Discovery(ss, FLEET) as disc:
            disc.wait_for(["tr"], timeout=30)
            res = ZenohTeacher(ss, FLEET, "tr", requester="s", timeout=10).transfer(
                load_questioner("rr"), Budget(max_questions=200, kind="label"))
            assert res.ok, res.error_message
    finally:
        router.terminate()
        assert router.wait(timeout=30) == 0
        router.stdout.close()


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_teacher_memory_stays_flat_over_hundreds_of_client_sessions(tmp_path):
    """Issue 12.1: with Zenoh's shared memory on (its default), every same-host session that
    sent a few KB left a 16 MiB segment mapped in the teacher (+80 MB per 60 sessions)."""
    import numpy as np

    from owdl_mesh.mesh import ZenohOptions, open_session

    port = free_port()
    x = np.zeros((16, 100), np.float32)  # 6.4 KB requests, twice per session

    def one_session() -> None:
        s = open_session(ZenohOptions.loopback(connect=[endpoint(port)], mode="client"))
        try:
            link = ZenohTeacher(s, FLEET, "t", requester="s", timeout=10)
            link.card()
            link.localize(x)
            link.localize(x)
        finally:
            s.close()

    with TeacherProcess("t", port, tmp_path / "t.db") as t:
        for _ in range(10):  # warm up: the first sessions size the teacher's pools
            one_session()
        before = _rss_mb(t.proc.pid)
        for _ in range(200):
            one_session()
        grown = _rss_mb(t.proc.pid) - before
    assert grown < 25, f"teacher RSS grew {grown:.0f} MB over 200 client sessions"
