"""The student's inbox (issue 11): a delivered but not yet learned transfer is not bought again.

Real Zenoh peers on loopback; the inbox is a real folder.
"""

from __future__ import annotations

import pytest

from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import Discovery, TeacherPeer, ZenohTeacher
from owdl_mesh.service import Inbox
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from mesh_peers import CAPS, FLEET, endpoint, free_port, prototype_model, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_a_delivery_kept_in_the_inbox_is_used_instead_of_buying_again(tmp_path):
    port = free_port()
    rr = load_questioner("rr")
    budget = Budget(max_questions=400, max_per_class=3, kind="label")
    with session(listen=[endpoint(port)]) as ts, Ledger(tmp_path / "t.db") as tled, \
            Ledger(tmp_path / "s.db") as sled, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), ledger=tled), \
            session(connect=[endpoint(port)]) as ss:
        with Discovery(ss, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        inbox = Inbox(tmp_path / "s1.inbox", sled)

        def link():  # a fresh link each time, as after a restart
            return ZenohTeacher(ss, FLEET, "t1", requester="s1", timeout=10, ledger=sled,
                                inbox=inbox)

        first = link().transfer(rr, budget, seed=1)
        assert first.ok and first.receipt == "acknowledged"
        tid = first.transfer_id
        assert [e["transfer_id"] for e in inbox.entries()] == [tid]
        # the student "restarted" before learning: the same purchase comes from the inbox
        again = link().transfer(rr, budget, seed=2)  # the seed is not part of the purchase
        assert again.ok and again.from_inbox and again.transfer_id == tid
        assert again.samples.encode("plain") == first.samples.encode("plain")
        assert len(tled.states("teacher")) == 1 and len(sled.states()) == 1  # nothing bought
        # another purchase (another T) is bought
        other = link().transfer(rr, budget.replace(max_per_class=2))
        assert other.ok and not other.from_inbox
        # learned (the model is saved): forgotten, so the next run buys afresh
        assert inbox.forget([tid]) == 1 and inbox.forget([tid]) == 0
        fresh = link().transfer(rr, budget)
        assert fresh.ok and not fresh.from_inbox and fresh.transfer_id != tid
        # a kept sample set that does not match its record is never learned from
        bad = fresh.transfer_id
        (inbox.path / f"{bad}.owdl").write_bytes(b"\x00" * 10)
        rebought = link().transfer(rr, budget)
        assert rebought.ok and not rebought.from_inbox
        assert len(tled.states("teacher")) == 4
        assert (inbox.path / "rejected" / f"{bad}.owdl").is_file()  # moved aside, kept as evidence
