"""The teacher's three endpoints against a real Zenoh peer: answers, refusals, bad input."""

from __future__ import annotations

import threading

import msgpack
import numpy as np
import pytest
import zenoh

from owdl_mesh import wire
from owdl_mesh.errors import (
    BudgetExceeded,
    Busy,
    ConfigError,
    KindUnavailable,
    MeshTimeout,
    PeerUnavailable,
)
from owdl_mesh.ledger import Ledger, reconcile
from owdl_mesh.mesh import BudgetPolicy, Discovery, MeshClient, PolicyConfig, TeacherPeer, ZenohTeacher
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service.envelope import decode_frame, encode_request
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from mesh_peers import CAPS, FLEET, endpoint, free_port, prototype_model, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    """One teacher peer ``t1`` and one student session connected to it, shared by the module."""
    tmp = tmp_path_factory.mktemp("mesh")
    port = free_port()
    model = prototype_model()
    with session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss, \
            Ledger(tmp / "t1.db") as tled, Ledger(tmp / "s1.db") as sled:
        policy = BudgetPolicy(PolicyConfig.model_validate(
            {"requesters": {"greedy": {"questions_per_window": 150}}}))
        with TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=model, caps=CAPS,
                         runner=InProcessRunner(), middlewares=[policy], ledger=tled,
                         classes=(3, 7, 11, 19)) as peer, Discovery(ss, FLEET) as disc:
            disc.wait_for(["t1"], timeout=20)
            yield {"teacher_session": ts, "student_session": ss, "peer": peer, "model": model,
                   "teacher_ledger": tled, "student_ledger": sled, "port": port}


def _raw(ss, key: str, payload: bytes):
    """Send raw bytes; return (ok frames, error frames) decoded."""
    oks, errs = [], []
    for r in ss.get(key, payload=payload, timeout=10, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            oks.append(decode_frame(r.ok.payload.to_bytes(), max_bytes=1 << 26))
        else:
            errs.append(decode_frame(r.err.payload.to_bytes(), max_bytes=1 << 26))
    return oks, errs


def test_card(mesh):
    link = ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1", timeout=10)
    card = link.card()
    assert card.robot_id == "t1" and card.replay and card.caps == CAPS
    assert card.kinds == ("probs", "ranks", "label") and card.classes == (3, 7, 11, 19)


@pytest.mark.parametrize("n", [1, 1024])
@pytest.mark.parametrize("kind", ["probs", "ranks", "label"])
def test_localize_matches_the_model(mesh, n, kind):
    link = ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1", timeout=10)
    x = random_rr(np.random.default_rng(n), n, 100, 10)
    got = link.localize(x, kind)
    want = mesh["model"].localizer.answer(x, kind)
    np.testing.assert_array_equal(got, want)


def test_transfer_and_both_ledgers_agree(mesh):
    link = ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1", timeout=10,
                        ledger=mesh["student_ledger"])
    prog = load_questioner("rr")
    res = link.transfer(prog, Budget(max_questions=400, max_per_class=5, kind="label"), seed=3)
    assert res.ok, res.error_message
    assert res.questions_used <= 400 and 0 < len(res.samples) <= 20
    assert max(res.samples.per_class_counts().values()) <= 5
    assert set(res.samples.per_class_counts()) <= {3, 7, 11, 19}
    assert res.budget.max_per_class == 5 and res.layers == ("in-process",)
    # A refusal travels as a result too (a codec the card does not offer).
    bad = link.transfer(load_questioner("rr"), Budget(kind="label"), codec="bogus")
    assert not bad.ok and bad.error_code == "budget.refused"
    r = reconcile(mesh["teacher_ledger"], mesh["student_ledger"])
    assert r.ok, r.to_dict()
    assert r.matched >= 2
    assert mesh["teacher_ledger"].verify() >= 2 and mesh["student_ledger"].verify() >= 2


BAD_PAYLOADS = {
    "empty": b"",
    "not msgpack": b"\xc1\xc1\xc1",
    "truncated": encode_request("card", request_id="r1", requester="s1", body={})[:-3],
    "not a map": msgpack.packb([1, 2, 3]),
    "wrong version": msgpack.packb({"proto": "owdl", "v": 3, "op": "card", "request_id": "r",
                                    "requester": "s1", "body": {}}),
    "unknown field": msgpack.packb({"proto": "owdl", "v": 1, "op": "card", "request_id": "r",
                                    "requester": "s1", "body": {}, "extra": 1}),
    "bad requester": msgpack.packb({"proto": "owdl", "v": 1, "op": "card", "request_id": "r",
                                    "requester": "a/b*", "body": {}}),
}


@pytest.mark.parametrize("op", ["card", "localize", "transfer"])
@pytest.mark.parametrize("what", sorted(BAD_PAYLOADS))
def test_bad_payloads_get_error_replies_and_service_goes_on(mesh, op, what):
    payload = BAD_PAYLOADS[what]
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/{op}", payload)
    assert not oks and len(errs) == 1
    want = "wire.version" if what == "wrong version" else "wire.decode"
    assert errs[0].code == want, errs[0].message
    # still serving
    assert ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1").card().robot_id == "t1"


def _localize_payload(x: np.ndarray) -> bytes:
    return msgpack.packb({"proto": "owdl", "v": 1, "op": "localize", "request_id": "r1",
                          "requester": "s1", "body": {"x": wire.pack_array(x), "kind": "probs"}})


@pytest.mark.parametrize("case,code", [
    ("nan", "wire.decode"), ("inf", "wire.decode"), ("width", "wire.decode"),
    ("float64", "wire.decode"), ("lying shape", "wire.decode"), ("oversize", "wire.oversize"),
    ("too many rows", "budget.refused"),
])
def test_bad_localize_vectors(mesh, case, code):
    x = np.zeros((4, 100), np.float32)
    if case == "nan":
        x[1, 3] = np.nan
        payload = _localize_payload(x)
    elif case == "inf":
        x[0, 0] = np.inf
        payload = _localize_payload(x)
    elif case == "width":
        payload = _localize_payload(np.zeros((4, 99), np.float32))
    elif case == "float64":
        payload = _localize_payload(np.zeros((4, 100), np.float64))
    elif case == "lying shape":
        arr = wire.pack_array(x)
        arr["shape"] = [400, 100]
        payload = msgpack.packb({"proto": "owdl", "v": 1, "op": "localize", "request_id": "r1",
                                 "requester": "s1", "body": {"x": arr, "kind": "probs"}})
    elif case == "oversize":
        payload = b"\x00" * (9 * 1024 * 1024)
    else:
        payload = _localize_payload(np.zeros((5000, 100), np.float32))
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/localize", payload)
    assert not oks and [e.code for e in errs] == [code], errs
    assert ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1").card()


@pytest.mark.parametrize("budget,code", [
    ({"max_questions": -1}, "wire.decode"),
    ({"wall_time_s": float("nan")}, "wire.decode"),
    ({"bogus": 1}, "wire.decode"),
])
def test_bad_transfer_requests(mesh, budget, code):
    payload = msgpack.packb({"proto": "owdl", "v": 1, "op": "transfer", "request_id": "r1",
                             "requester": "s1", "body": {"transfer_id": "x1",
                                                         "questioner_source": "x", "budget": budget}})
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/transfer", payload)
    assert not oks and [e.code for e in errs] == [code]


def test_hostile_source_is_refused_as_a_result(mesh):
    from owdl_mesh.transfer.questioner import QuestionerProgram

    prog = QuestionerProgram(name="evil", source="import os\ndef run(teacher, rng):\n    return {}\n",
                             accepts=("label",), uses_replay=False)
    link = ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1")
    res = link.transfer(prog, Budget(kind="label"))
    assert not res.ok and res.error_code == "questioner.check"


def test_requester_in_key_must_match_the_envelope(mesh):
    payload = encode_request("card", request_id="r1", requester="s1", body={})
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/card/someone-else", payload)
    assert not oks and [e.code for e in errs] == ["mesh.denied"]


def test_window_budget_is_exhausted_with_a_stable_code(mesh):
    link = ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="greedy", timeout=10)
    x = random_rr(np.random.default_rng(0), 100, 100, 10)
    link.localize(x)
    with pytest.raises(BudgetExceeded, match="50 of 150 questions left"):
        link.localize(x)
    res = link.transfer(load_questioner("rr"), Budget(max_questions=500, kind="label"))
    assert res.ok and res.questions_used <= 50  # clamped to what is left of the window
    res = link.transfer(load_questioner("rr"), Budget(max_questions=500, kind="label"))
    assert not res.ok and res.error_code == "budget.exceeded"
    # others are unaffected
    ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1").localize(x)


def test_unknown_robot_is_unavailable_not_success(mesh):
    with pytest.raises(PeerUnavailable, match="no reply"):
        MeshClient(mesh["student_session"], FLEET, "s1", timeout=2).request("nobody", "card", {})


def test_kind_not_offered(tmp_path):
    port = free_port()
    model = prototype_model()
    model.localizer.kinds = frozenset({"label"})
    with (session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss,
          TeacherPeer(ts, fleet=FLEET, robot_id="lab", model=model, caps=CAPS.replace(kind="label"),
                      runner=InProcessRunner()),
          Discovery(ss, FLEET) as d):
        d.wait_for(["lab"])
        link = ZenohTeacher(ss, FLEET, "lab", requester="s1")
        assert link.card().kinds == ("label",)
        with pytest.raises(KindUnavailable):
            link.localize(np.zeros((1, 100), np.float32), "probs")


class _GatedLocalizer:
    """A real localizer that answers only once ``gate`` is set (a slow or hung teacher)."""

    def __init__(self, inner, gate: threading.Event, entered: threading.Event) -> None:
        self.inner, self.gate, self.entered = inner, gate, entered
        self.n_inputs, self.n_classes = inner.n_inputs, inner.n_classes
        self.kinds, self.rank_depth = inner.kinds, inner.rank_depth

    def answer(self, x, kind):
        self.entered.set()
        self.gate.wait(60)
        return self.inner.answer(x, kind)


def test_hung_teacher_times_out_and_full_pool_answers_busy():
    from owdl_mesh.transfer.record import TeacherModel

    gate, entered = threading.Event(), threading.Event()
    base = prototype_model(replay=False)
    model = TeacherModel(_GatedLocalizer(base.localizer, gate, entered))
    port = free_port()
    with session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss:
        peer = TeacherPeer(ts, fleet=FLEET, robot_id="slow", model=model, caps=CAPS,
                           runner=InProcessRunner(), localize_workers=1, queue_size=1,
                           per_requester=1)
        try:
            peer.start()
            with Discovery(ss, FLEET) as d:
                d.wait_for(["slow"])
            x = np.zeros((1, 100), np.float32)
            link = ZenohTeacher(ss, FLEET, "slow", requester="a", timeout=1.0)
            link.card()
            with pytest.raises(MeshTimeout):
                link.localize(x)  # the worker is now stuck in answer()
            assert entered.wait(10)
            # one more waits in the queue (and times out); the one after is refused at once.
            # Which of the two arrives first is up to the network, so record both outcomes.
            outcomes: list[str] = []

            def other(name: str) -> None:
                try:
                    ZenohTeacher(ss, FLEET, "slow", requester=name, timeout=1.0).localize(x)
                    outcomes.append("answered")
                except (MeshTimeout, Busy) as exc:
                    outcomes.append(type(exc).__name__)
                    if isinstance(exc, Busy):  # the refusal says what was full and when to retry
                        assert exc.detail == {"op": "localize", "queue": 1, "per_requester": 1,
                                              "retry_after_s": 0.5}

            waiting = threading.Thread(target=other, args=("b",))
            waiting.start()
            for i in range(50):  # until one request is refused busy
                other(f"c{i}")
                if "Busy" in outcomes:
                    break
            waiting.join()
            assert "Busy" in outcomes and "MeshTimeout" in outcomes and "answered" not in outcomes
        finally:
            gate.set()
            peer.close()


def test_sandboxed_transfer_over_the_mesh(tmp_path):
    """The teacher's default runner: the questioner runs in the sandbox, layers are reported."""
    from owdl_mesh.sandbox import SandboxRunner

    port = free_port()
    with (session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss,
          SandboxRunner() as runner, Ledger(tmp_path / "t.db") as tl, Ledger(tmp_path / "s.db") as sl,
          TeacherPeer(ts, fleet=FLEET, robot_id="boxed", model=prototype_model(), caps=CAPS,
                      runner=runner, ledger=tl),
          Discovery(ss, FLEET) as d):
        d.wait_for(["boxed"])
        link = ZenohTeacher(ss, FLEET, "boxed", requester="s1", timeout=30, ledger=sl)
        res = link.transfer(load_questioner("entropy"),
                            Budget(max_questions=2000, max_per_class=5, kind="probs"))
        assert res.ok, res.error_message
        assert "process" in res.layers and res.questions_used == 2000
        assert tl.entries()[0].layers == res.layers
        assert reconcile(tl, sl).ok


def test_a_transfer_id_is_served_once(mesh):
    src = load_questioner("rr").source
    payload = encode_request("transfer", request_id="r1", requester="s1", body={
        "transfer_id": "once-only", "questioner_source": src,
        "budget": {"max_questions": 100, "kind": "label"}})
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/transfer/s1", payload)
    assert oks and not errs
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/transfer/s1", payload)
    assert not oks and errs[0].code == "wire.decode" and "already" in errs[0].message
    rows = [e for e in mesh["teacher_ledger"].entries() if e.transfer_id == "once-only"]
    assert len(rows) == 1 and rows[0].outcome == "served"  # a raw request sends no receipt


def test_a_second_teacher_with_a_live_robot_id_refuses_to_start():
    """Two teachers as one id split every reply stream and bill twice (issue 11.8)."""
    port = free_port()

    def teacher(s, fleet=FLEET):
        return TeacherPeer(s, fleet=fleet, robot_id="dup", model=prototype_model(), caps=CAPS,
                           runner=InProcessRunner())

    with session(listen=[endpoint(port)]) as a, session(connect=[endpoint(port)]) as b, \
            Discovery(b, FLEET) as disc:
        first = teacher(a).start()
        try:
            disc.wait_for(["dup"], timeout=20)
            second = teacher(b)
            with pytest.raises(ConfigError, match=r"'dup' is already served in fleet 'itest' "
                               r"\(its liveliness token owdl/itest/dup/alive"):
                second.start()
            # the first serves alone: one reply stream per request
            assert ZenohTeacher(b, FLEET, "dup", requester="s", timeout=10).card().robot_id == "dup"
            teacher(b, fleet="other").start().close()  # the same id in another fleet is another robot
        finally:
            first.close()
        disc.wait_for(["dup"], gone=True, timeout=30)
        with teacher(b), Discovery(a, FLEET) as seen_from_a:  # once its token is gone the id is free again
            # the token is declared after the queryables: once a sees it, a reaches them
            seen_from_a.wait_for(["dup"], timeout=20)
            assert ZenohTeacher(a, FLEET, "dup", requester="s", timeout=10).card().robot_id == "dup"


def test_a_hung_teacher_holds_a_student_for_its_card_wall_time_not_the_asked_one():
    """Issue 11.7: a student asking wall_time_s=600 waited 630 s on a hung teacher whose card
    grants 2 s; it now gives up after the card's wall time plus its own slack."""
    import time

    from owdl_mesh.service.client import NO_RETRY
    from owdl_mesh.transfer.record import TeacherModel

    gate, entered = threading.Event(), threading.Event()
    model = TeacherModel(_GatedLocalizer(prototype_model(replay=False).localizer, gate, entered))
    port = free_port()
    with session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss:
        peer = TeacherPeer(ts, fleet=FLEET, robot_id="hung", model=model,
                           caps=CAPS.replace(wall_time_s=2.0), runner=InProcessRunner())
        try:
            peer.start()
            with Discovery(ss, FLEET) as d:
                d.wait_for(["hung"])
            link = ZenohTeacher(ss, FLEET, "hung", requester="s", timeout=1.0, retry=NO_RETRY)
            link.card()
            t0 = time.monotonic()
            r = link.transfer(load_questioner("rr"), Budget(max_questions=100, wall_time_s=600.0))
            waited = time.monotonic() - t0
            assert not r.ok and r.error_code == "mesh.timeout" and entered.is_set()
            assert waited < 10, f"waited {waited:.1f} s"
        finally:
            gate.set()
            peer.close()


@pytest.mark.parametrize("key,op", [("t1/*", "card"), ("*/card", "card"), ("t1/**", "localize"),
                                    ("t1/card/*", "card"), ("t1/ca$*", "card"), ("t1/lo$*", "localize"),
                                    ("t1/tr$*", "transfer"), ("t1/$*ize", "localize")])
def test_a_wildcard_key_gets_one_clear_refusal(mesh, key, op):
    """Issue 12 (spec): wildcard queries got internal errors, or a card stream mixed with
    error frames from the other queryables. Now: one wire.decode from the op's queryable."""
    body = {"card": {}, "localize": {"x": wire.pack_array(np.zeros((1, 100), np.float32)), "kind": "probs"},
            "transfer": {"transfer_id": "w1", "questioner_source": "x", "budget": {}}}[op]
    payload = encode_request(op, request_id="r1", requester="s1", body=body)
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/{key}", payload)
    assert not oks and [e.code for e in errs] == ["wire.decode"]
    assert "wildcard" in errs[0].message and errs[0].request_id == "r1"


def test_a_request_that_runs_the_teacher_out_of_memory_while_decoding_is_oversize(mesh, monkeypatch):
    """Issue 12: a MemoryError while decoding answered the generic `error` code."""
    import owdl_mesh.mesh.teacher as teacher_mod

    def hungry(*a, **k):
        raise MemoryError  # what a payload that decodes into too much does here

    monkeypatch.setattr(teacher_mod, "decode_request", hungry)
    payload = encode_request("card", request_id="r1", requester="s1", body={})
    oks, errs = _raw(mesh["student_session"], f"owdl/{FLEET}/t1/card/s1", payload)
    assert not oks and errs[0].code == "wire.oversize" and "out of memory" in errs[0].message
    monkeypatch.undo()
    assert ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1", timeout=10).card(refresh=True)


def test_two_teachers_serving_one_id_are_reported_as_such_to_the_student(tmp_path):
    """Issue 11.8: two teachers that could not see each other at start-up both serve `t1`;
    a student reaching both used to get 'frame after the end of the stream' (wire.decode)."""
    from owdl_mesh.errors import DuplicateRobot

    pa, pb = free_port(), free_port()
    with session(listen=[endpoint(pa)]) as a, session(listen=[endpoint(pb)]) as b, \
            TeacherPeer(a, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), alive_check_s=0.2), \
            TeacherPeer(b, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=CAPS,
                        runner=InProcessRunner(), alive_check_s=0.2), \
            session(connect=[endpoint(pa), endpoint(pb)]) as ss:
        link = ZenohTeacher(ss, FLEET, "t1", requester="s1", timeout=5)
        deadline = __import__("time").monotonic() + 20
        while True:  # until the student's session has links to both
            try:
                link.card(refresh=True)
            except DuplicateRobot as exc:
                assert "two processes serve that robot id" in str(exc) and exc.code == "mesh.duplicate"
                break
            assert __import__("time").monotonic() < deadline, "never saw both teachers"


def test_a_student_asks_wire_v2_of_a_wire2_teacher_and_v1_of_an_older_one(mesh):
    """Issue 24: v2 once the card lists wire2 (answers unchanged); v1 to a teacher without it."""
    from owdl_mesh.errors import VersionError
    from owdl_mesh.service.envelope import encode_result, error_frame

    link = ZenohTeacher(mesh["student_session"], FLEET, "t1", requester="s1", timeout=10,
                        ledger=mesh["student_ledger"])
    assert "t1" not in link.client.wire  # its first card is asked in v1
    assert "wire2" in link.card().features and link.client.wire["t1"] == 2
    for n in (1, 1024):
        x = random_rr(np.random.default_rng(n), n, 100, 10)
        np.testing.assert_array_equal(link.localize(x, "probs"), mesh["model"].localizer.answer(x, "probs"))
    res = link.transfer(load_questioner("rr"), Budget(max_questions=300, max_per_class=3, kind="label"), seed=4)
    assert res.ok, res.error_message
    assert reconcile(mesh["teacher_ledger"], mesh["student_ledger"]).ok

    # a teacher from before wire2: its card lists no wire2, and it refuses v = 2 as such
    # teachers did (wire.version); the student must talk v1 to it
    card = {**link.card().to_dict(), "robot_id": "old"}
    card["features"] = [f for f in card["features"] if f != "wire2"]
    model = mesh["model"].localizer
    seen_v = []

    def older_teacher(query) -> None:
        with query:
            req = msgpack.unpackb(query.payload.to_bytes())
            seen_v.append(req["v"])
            if req["v"] != 1:
                query.reply_err(error_frame(req["request_id"], VersionError("protocol version 2 is not supported")))
                return
            doc = card if req["op"] == "card" else {"kind": "probs", "y": wire.pack_array(
                model.answer(wire.unpack_array(req["body"]["x"], "x"), "probs"))}
            for frame in encode_result(req["request_id"], doc):
                query.reply(query.key_expr, frame)

    q = mesh["teacher_session"].declare_queryable(f"owdl/{FLEET}/old/**", older_teacher)
    # its token after its queryable, as a teacher does: once the student sees the token, the
    # queryable has reached it too (never sleep)
    token = mesh["teacher_session"].liveliness().declare_token(f"owdl/{FLEET}/old/alive")
    try:
        with Discovery(mesh["student_session"], FLEET) as disc:
            disc.wait_for(["old"], timeout=20)
        old = ZenohTeacher(mesh["student_session"], FLEET, "old", requester="s1", timeout=10)
        assert "wire2" not in old.card().features and old.client.wire["old"] == 1
        x = random_rr(np.random.default_rng(5), 3, 100, 10)
        np.testing.assert_array_equal(old.localize(x, "probs"), model.answer(x, "probs"))
        assert seen_v == [1, 1]
    finally:
        token.undeclare()
        q.undeclare()
