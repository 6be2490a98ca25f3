"""Orphaned transfers (issue 11): work for a student that is gone is stopped, not finished.

Real Zenoh peers on loopback. A student whose session closes mid-transfer takes its
``…/student`` liveliness token with it; the teacher then stops that transfer (its sandbox
child, or the in-process questioner at its next ask), ledgers ``mesh.cancelled`` and frees
the worker, so the next student is served at once instead of after the orphan's wall time.
"""

from __future__ import annotations

import threading
import time

import pytest

from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import Discovery, TeacherPeer, ZenohTeacher
from owdl_mesh.service.client import NO_RETRY
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from mesh_peers import FLEET, SLOW_QUESTIONER, endpoint, free_port, prototype_model, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

CAPS = Budget(max_questions=10_000_000, max_per_class=10, max_total=200, wall_time_s=60.0)


def _runner(which: str):
    if which == "in-process":
        return InProcessRunner()
    from owdl_mesh.sandbox import SandboxRunner

    return SandboxRunner(pool_size=1)


@pytest.mark.parametrize("which", ["in-process", "sandbox"])
def test_a_student_that_leaves_mid_transfer_frees_the_worker_and_is_ledgered_cancelled(tmp_path, which):
    runner = _runner(which)
    port = free_port()
    slow = QuestionerProgram.from_source(SLOW_QUESTIONER, origin="slow.py")
    with session(listen=[endpoint(port)]) as ts, Ledger(tmp_path / "t.db") as tled, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=runner, ledger=tled, transfer_workers=1) as peer:
        leaving = session(connect=[endpoint(port)])
        sa = leaving.__enter__()
        with Discovery(sa, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        link = ZenohTeacher(sa, FLEET, "t1", requester="leaver", timeout=5, retry=NO_RETRY)
        link.card()
        threading.Thread(target=lambda: link.transfer(
            slow, Budget(max_questions=5_000_000, kind="label", wall_time_s=60)), daemon=True).start()
        deadline = time.monotonic() + 30
        while not _running(peer):
            assert time.monotonic() < deadline, "the slow transfer never started"
            time.sleep(0.05)
        t_leave = time.monotonic()
        leaving.__exit__(None, None, None)  # the student's session closes: its token goes
        while "leaver" not in {e.student_id for e in tled.entries()}:
            assert time.monotonic() - t_leave < 20, "the orphan was not stopped"
            time.sleep(0.05)
        stopped_after = time.monotonic() - t_leave
        row = tled.entries()[-1]
        assert row.outcome == "error" and row.error_code == "mesh.cancelled", row
        # the single worker is free: another student is served now, not after 60 s
        with session(connect=[endpoint(port)]) as sb:
            with Discovery(sb, FLEET) as d:
                d.wait_for(["t1"], timeout=20)
            t0 = time.monotonic()
            r = ZenohTeacher(sb, FLEET, "t1", requester="next", timeout=10).transfer(
                load_questioner("rr"), Budget(max_questions=300, kind="label"))
            assert r.ok, r.error_message
            assert time.monotonic() - t0 < 15
    if hasattr(runner, "close"):
        runner.close()
    assert stopped_after < 15  # Zenoh's liveliness reports a closed session at once


def _running(peer) -> bool:
    return peer.tokens.tracking()
