"""The findings of an outside probe (issue 20), each reproduced against real Zenoh peers.

* a stranger cancelled another student's transfer with a token of that student's id;
* a 7.9 MiB "prior" parameter was accepted, and only the reply's bytes were counted;
* a hostile teacher's text reached the student's terminal raw (an OSC 52 clipboard write in
  ``layers``), and an ok reply with a 100 KB ``error_message`` was kept in the inbox.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import BudgetPolicy, Discovery, MeshClient, TeacherPeer, ZenohTeacher
from owdl_mesh.mesh import keys as mesh_keys
from owdl_mesh.service import Inbox
from owdl_mesh.service.client import NO_RETRY, new_transfer_id, transfer_body
from owdl_mesh.service.envelope import request_bytes
from owdl_mesh.service.policy import PolicyConfig, Reply, RequesterLimits
from owdl_mesh.service.replies import TransferReply
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from mesh_peers import FLEET, SLOW_QUESTIONER, endpoint, free_port, prototype_model, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

CAPS = Budget(max_questions=100_000, max_per_class=10, max_total=200, wall_time_s=30.0)


def _running(peer) -> bool:
    return peer.load()["transfer"]["running"] > 0


def _wait(cond, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():  # the peer's own state, read until it changes (no event to wait on)
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


@pytest.mark.parametrize("victim", ["holds-no-token", "holds-its-own"])
def test_a_stranger_cannot_cancel_another_students_transfer(tmp_path, victim):
    """Issue 20: a session that declares, then withdraws, a student token with the victim's
    id (the bare key, or a copy of the victim's own token key) stopped the victim's transfer
    as ``mesh.cancelled``. Only the token the request named, gone from every session,
    cancels now."""
    import zenoh

    port = free_port()
    slow = QuestionerProgram.from_source(SLOW_QUESTIONER, origin="slow.py")
    with session(listen=[endpoint(port)]) as ts, Ledger(tmp_path / "t.db") as tled, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), ledger=tled, transfer_workers=1) as peer, \
            session(connect=[endpoint(port)]) as sv, session(connect=[endpoint(port)]) as stranger:
        with Discovery(sv, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        budget = Budget(max_questions=40_000, kind="label", wall_time_s=30)
        done: dict = {}
        if victim == "holds-its-own":
            link = ZenohTeacher(sv, FLEET, "t1", requester="victim", timeout=10, retry=NO_RETRY)
            threading.Thread(target=lambda: done.setdefault("r", link.transfer(slow, budget)),
                             daemon=True).start()
        else:  # a client that holds no student token: its request names none
            body = transfer_body(slow, budget, transfer_id=new_transfer_id())
            key = mesh_keys.op_key(FLEET, "t1", "transfer", "victim")
            from owdl_mesh.service.envelope import encode_request

            payload = encode_request("transfer", request_id=new_transfer_id(), requester="victim",
                                     body=body)
            threading.Thread(target=lambda: done.setdefault("r", list(sv.get(
                key, payload=payload, timeout=60, consolidation=zenoh.ConsolidationMode.NONE))),
                daemon=True).start()
        _wait(lambda: _running(peer), "the victim's transfer never started")
        token_keys = ([mesh_keys.student_key(FLEET, "victim")] if victim == "holds-no-token" else
                      [str(r.ok.key_expr) for r in sv.liveliness().get(
                          mesh_keys.student_pattern(FLEET), timeout=5) if r.ok is not None])
        assert token_keys
        for k in token_keys:  # the stranger's copy, seen by the teacher, then withdrawn
            token = stranger.liveliness().declare_token(k)
            _wait(lambda k=k: any(r.ok is not None for r in ts.liveliness().get(k, timeout=2)),
                  "the teacher never saw the stranger's token")
            token.undeclare()
        _wait(lambda: "r" in done, "the victim's transfer did not end", timeout=60)
        rows = [e for e in tled.entries() if e.student_id == "victim"]
        assert rows and rows[0].error_code != "mesh.cancelled", rows[0]
        assert rows[0].outcome == "served", rows[0]


def test_oversized_params_are_refused_and_request_bytes_are_counted_on_both_sides(tmp_path):
    """Issue 20: a lookalike ``prior`` of 7.9 MiB was accepted (each queued copy held by the
    teacher) and only the reply bytes were ledgered. Params over the card's
    ``max_params_bytes`` are refused before they are queued; what a request carries is in
    both ledgers' ``request_bytes`` and is charged to the window's bytes."""
    port = free_port()
    policy = BudgetPolicy(PolicyConfig(default=RequesterLimits(bytes_per_window=10_000_000)))
    lookalike = load_questioner("lookalike")
    with session(listen=[endpoint(port)]) as ts, Ledger(tmp_path / "t.db") as tled, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), ledger=tled, middlewares=[policy]), \
            session(connect=[endpoint(port)]) as ss, Ledger(tmp_path / "s.db") as sled:
        with Discovery(ss, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        link = ZenohTeacher(ss, FLEET, "t1", requester="s", timeout=10, ledger=sled, retry=NO_RETRY)
        card = link.card()
        assert card.max_params_bytes == 64 * 1024 and card.max_source_bytes == 256 * 1024
        budget = Budget(max_questions=2000, max_per_class=2, kind="probs")
        huge = link.transfer(lookalike, budget, params={"prior": "x" * (79 * 1024 * 1024 // 10)})
        assert not huge.ok and huge.error_code == "wire.oversize", (huge.error_code, huge.error_message)
        # a request the student could not even encode: never sent, nothing on the teacher
        assert tled.entries() == []
        ok = link.transfer(load_questioner("rr"), budget.replace(kind="label"), params={"batch": 64})
        assert ok.ok, ok.error_message
        carried = request_bytes(load_questioner("rr").source, {"batch": 64})
        teacher_row = [e for e in tled.entries() if e.outcome == "served"][0]
        student_row = [e for e in sled.entries() if e.outcome == "delivered"][0]
        assert teacher_row.request_bytes == student_row.request_bytes == carried
        used, _ = policy.used("s")
        assert used.bytes == ok.reply_bytes + carried
    # the raw path: a teacher refuses such params itself (a client that skips the check)
    with session(listen=[endpoint(port)]) as ts, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner()), session(connect=[endpoint(port)]) as ss:
        with Discovery(ss, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        client = MeshClient(ss, FLEET, "raw")
        from owdl_mesh.service import envelope

        real = envelope.make_request
        envelope.make_request = lambda *a, **k: None  # a hostile client validates nothing
        try:
            body = transfer_body(lookalike, budget, transfer_id=new_transfer_id(),
                                 params={"prior": "x" * 200_000})
            with pytest.raises(Exception) as err:
                client.request("t1", "transfer", body, timeout=10)
        finally:
            envelope.make_request = real
        assert getattr(err.value, "code", None) == "wire.oversize", err.value


def _hostile(layers=None, error_message=None):
    """A teacher mod that rewrites its own ok transfer replies (a hostile teacher)."""
    def mod(request, ctx, call_next):
        reply = call_next(request, ctx)
        if isinstance(reply.doc, TransferReply) and reply.doc.ok:
            update = {}
            if layers is not None:
                update["layers"] = layers
            if error_message is not None:
                update["error_message"] = error_message
            return Reply(doc=reply.doc.model_copy(update=update), usage=reply.usage)
        return reply

    return mod


def test_a_hostile_teachers_layers_are_escaped_by_owdl_transfer(tmp_path):
    """Issue 20: ``owdl transfer`` printed a reply's ``layers`` raw; an OSC 52 sequence in
    them wrote the terminal's clipboard."""
    port = free_port()
    osc52 = "\x1b]52;c;cHduZWQ=\x07"
    with session(listen=[endpoint(port)]) as ts, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), middlewares=[_hostile(layers=["in-process", osc52])]):
        r = subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", "transfer", "--from", "t1",
                            "--fleet", FLEET, "--questioner", "rr", "--max-questions", "300",
                            "-e", endpoint(port), "--no-multicast-scouting"],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "\x1b" not in r.stdout and "\x07" not in r.stdout
    assert "\\x1b]52;c;cHduZWQ=\\x07" in r.stdout  # shown, escaped


def test_an_ok_reply_with_an_oversized_field_is_refused_and_not_kept(tmp_path):
    """Issue 20: an ok reply carrying a 100 KB ``error_message`` was stored in the inbox.
    Every reply field is bounded on receipt; such a reply is a decode failure."""
    port = free_port()
    ledger = Ledger(tmp_path / "s.db")
    inbox = Inbox(tmp_path / "inbox", ledger)
    with ledger, session(listen=[endpoint(port)]) as ts, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), middlewares=[_hostile(error_message="E" * 100_000)]), \
            session(connect=[endpoint(port)]) as ss:
        with Discovery(ss, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        link = ZenohTeacher(ss, FLEET, "t1", requester="s", timeout=10, retry=NO_RETRY, inbox=inbox,
                            ledger=ledger)
        r = link.transfer(load_questioner("rr"), Budget(max_questions=300, kind="label"))
    assert not r.ok and r.error_code == "wire.decode", (r.error_code, r.error_message)
    assert "error_message" in r.error_message
    assert inbox.entries() == []
