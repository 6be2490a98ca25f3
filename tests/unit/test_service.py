"""The transport-neutral teacher service: typed replies, the ledger it writes, its mods."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from owdl_mesh.errors import DecodeError
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.localizers import PrototypeLocalizer, ReplayBuffer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import (
    BudgetPolicy,
    Context,
    LocalTeacher,
    PolicyConfig,
    Reply,
    TeacherService,
    TransferReply,
    compose,
)
from owdl_mesh.service.envelope import decode_request, encode_request
from owdl_mesh.service.policy import AllowList, PerTransfer, TransferCaps, Window
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner

CLASSES = np.arange(5, 9)
CAPS = Budget(max_questions=500, max_per_class=5, max_total=100, max_replay_per_class=3)


def _model() -> TeacherModel:
    loc = PrototypeLocalizer.random(CLASSES, seed=2)
    rb = ReplayBuffer.from_samples(random_rr(np.random.default_rng(0), 40), np.repeat(CLASSES, 10), 3)
    return TeacherModel(loc, rb)


def _result(**over):
    link = LocalTeacher("t1", _model(), CAPS)
    r = link.transfer(load_questioner("rr"), Budget(max_questions=200, max_per_class=3, max_total=50))
    assert r.ok
    return dataclasses.replace(r, **over) if over else r


def test_transfer_reply_carries_every_field_both_ways():
    program = load_questioner("rr")
    requested = Budget(max_questions=200, max_per_class=3, max_total=50)
    r = _result()
    reply = TransferReply.from_result(r, transfer_id="tid", teacher="t1", requested=requested, codec="plain")
    doc = reply.to_doc()
    assert set(doc) == set(TransferReply.model_fields)  # one definition of the document's keys
    back = TransferReply.from_doc(doc, teacher="t1")
    assert back == reply
    got = back.to_result(program, requested, transfer_id="tid", teacher="t1", n_inputs=100)
    for f in ("ok", "questioner", "questioner_sha256", "budget", "granted", "error_code",
              "error_message", "questions_used", "reply_bytes", "layers"):
        assert getattr(got, f) == getattr(r, f), f
    assert got.samples.encode("plain") == r.samples.encode("plain")


@pytest.mark.parametrize("change,match", [
    (lambda d: d.pop("codec"), "codec"),
    (lambda d: d.update(extra=1), "extra"),
    (lambda d: d.update(questions_used=-1), "questions_used"),
    (lambda d: d.update(ok="yes"), "ok"),
])
def test_transfer_reply_rejects_bad_documents(change, match):
    reply = TransferReply.from_result(_result(), transfer_id="tid", teacher="t1",
                                      requested=CAPS, codec="plain")
    doc = reply.to_doc()
    change(doc)
    with pytest.raises(DecodeError, match=match):
        TransferReply.from_doc(doc, teacher="t1")


def test_to_result_checks_the_reply_against_the_request():
    program, requested = load_questioner("rr"), Budget(max_questions=200, max_per_class=3, max_total=50)
    reply = TransferReply.from_result(_result(), transfer_id="tid", teacher="t1",
                                      requested=requested, codec="plain")
    with pytest.raises(DecodeError, match="expected 'other'"):
        reply.to_result(program, requested, transfer_id="other", teacher="t1", n_inputs=100)
    with pytest.raises(DecodeError, match="not the one sent"):
        reply.to_result(load_questioner("entropy"), requested, transfer_id="tid", teacher="t1", n_inputs=100)
    forged = reply.model_copy(update={"per_class": {"5": 99}})
    with pytest.raises(DecodeError, match="per-class counts"):
        forged.to_result(program, requested, transfer_id="tid", teacher="t1", n_inputs=100)


def test_every_transfer_request_leaves_one_teacher_row(tmp_path):
    """Served, refused by a mod, refused by the handler, or a bug: one row each, no more."""
    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led,
                             mods=[AllowList(PolicyConfig(allow=["s1"]))])

        def send(requester, source, tid):
            req = decode_request(encode_request("transfer", request_id="r", requester=requester, body={
                "transfer_id": tid, "questioner_source": source, "budget": {"max_per_class": 2}}))
            return svc.handle(req, Context(teacher_id="t1", requester=requester, bound=True))

        rr = load_questioner("rr").source
        assert send("s1", rr, "a").ok
        assert send("s2", rr, "b").error.code == "mesh.denied"
        assert send("s1", rr, "a").error.code == "wire.decode"  # reused id: refused, not re-recorded
        assert send("s1", "not python (", "c").ok  # ok on the wire, a failed transfer in the doc

        def broken(*a, **k):
            raise RuntimeError("boom")

        svc.runner.run = broken  # a bug below the service
        r = send("s1", rr, "d")
        assert r.error.code == "error" and "RuntimeError: boom" in str(r.error)
        rows = {e.transfer_id: e for e in led.entries()}
    assert sorted(rows) == ["a", "b", "c", "d"]
    # served and recorded; no receipt came (this test sends none), so not "delivered"
    assert rows["a"].outcome == "served" and rows["a"].granted["max_per_class"] == 2
    assert rows["a"].reply_sha256 is not None
    assert rows["b"].error_code == "mesh.denied" and rows["b"].granted == {}
    assert rows["c"].error_code == "questioner.check" and rows["c"].granted == {}
    assert rows["d"].error_code == "error"


def test_ledger_entry_from_result_is_the_same_for_both_roles():
    r = _result()
    kw = dict(transfer_id="x", robot_id="t1", teacher_id="t1", student_id="s1", requested=CAPS)
    t, s = LedgerEntry.from_result(r, role="teacher", **kw), LedgerEntry.from_result(r, role="student", **kw)
    # the same fields; the teacher's row is "served" until a receipt, the student's "delivered"
    assert (t.outcome, s.outcome) == ("served", "delivered")
    assert dataclasses.replace(t, role="student", outcome="delivered", time=s.time) == s
    assert t.samples == len(r.samples) and t.per_class == r.samples.per_class_counts()


def test_per_transfer_caps_only_the_fields_set():
    b = Budget(max_questions=9000, max_per_class=10, max_total=900, max_replay_per_class=4)
    got = TransferCaps(max_per_class=4).apply(b)
    assert got == b.replace(max_per_class=4)  # replay, total, times untouched
    seen = []
    h = compose(lambda req, ctx: (seen.append(req.body.budget), Reply())[1],
                [PerTransfer(PolicyConfig.model_validate({"default": {"per_transfer": {"max_total": 7}}}))])
    req = decode_request(encode_request("transfer", request_id="r", requester="s", body={
        "transfer_id": "t", "questioner_source": "x", "budget": b.to_dict()}))
    h(req, Context(teacher_id="t1", requester="s", bound=False))
    assert seen[0] == b.replace(max_total=7)


def test_budget_policy_is_its_mods_in_order():
    pol = BudgetPolicy()
    assert [type(m).__name__ for m in pol.mods] == [
        "AllowList", "RequireBound", "LocalizeRows", "PerTransfer", "Window"]
    assert isinstance(pol.window, Window)


def test_local_teacher_runs_the_policy_and_both_ledgers(tmp_path):
    pol = BudgetPolicy(PolicyConfig.model_validate({"default": {"samples_per_window": 6}}))
    with Ledger(tmp_path / "t.db") as tl, Ledger(tmp_path / "s.db") as sl:
        link = LocalTeacher("t1", _model(), CAPS, mods=[pol], ledger=tl, student_ledger=sl,
                            requester="s1")
        first = link.transfer(load_questioner("rr"), Budget(max_questions=200, max_per_class=3, max_total=50))
        assert first.ok and first.budget.max_total == 6 and len(first.samples) <= 6
        second = link.transfer(load_questioner("rr"), Budget(max_questions=200, max_per_class=3,
                                                             max_total=50))
        if len(first.samples) == 6:
            assert second.error_code == "budget.exceeded"
        assert [e.role for e in sl.entries()] == ["student", "student"]
        # the teacher's rows: each transfer once, plus "delivered" when its receipt came
        assert list(tl.states("teacher")) == [e.transfer_id for e in sl.entries()]
        assert tl.states("teacher")[first.transfer_id].outcome == "delivered"
        assert first.receipt == "acknowledged"


def test_localize_refuses_questions_that_overflow_the_model():
    """Issue 12.5: finite inputs around 2e19 made a prototype teacher answer NaN and garbage."""
    from owdl_mesh.errors import DataError

    link = LocalTeacher("t1", _model(), CAPS, round_trip=True)
    x = np.full((4, 100), 2e19, np.float32)
    x[::2] *= -1
    with pytest.raises(DataError, match=r"beyond ±1e\+06"):
        link.localize(x, "probs")
    ok = link.localize(random_rr(np.random.default_rng(1), 4), "probs")
    assert np.isfinite(ok).all() and np.allclose(ok.sum(axis=1), 1, atol=1e-5)


def test_localize_never_sends_invalid_answers():
    """A model that answers NaN for in-range questions is refused, not relayed."""
    from owdl_mesh.errors import DataError

    class Broken(PrototypeLocalizer):
        def answer(self, x, kind):
            y = super().answer(x, kind)
            return np.full_like(y, np.nan) if kind == "probs" else y

    base = PrototypeLocalizer.random(CLASSES, seed=2)
    broken = Broken(base.prototypes, base.classes, base.n_classes)
    link = LocalTeacher("t1", TeacherModel(broken), CAPS)
    with pytest.raises(DataError, match="returned invalid probs"):
        link.localize(random_rr(np.random.default_rng(1), 3), "probs")
    assert link.localize(random_rr(np.random.default_rng(1), 3), "label").shape == (3,)


def _readonly(led: Ledger, on: bool = True) -> Ledger:
    """``led`` as a read-only file or a dead disk leaves it: SQLite refuses every write."""
    led._db.execute(f"PRAGMA query_only = {'ON' if on else 'OFF'}")
    return led


def test_a_ledger_that_cannot_be_written_is_loud_on_both_sides(tmp_path):
    budget = Budget(max_questions=200, max_per_class=3, max_total=50)
    rr = load_questioner("rr")
    with Ledger(tmp_path / "t.db") as tl, Ledger(tmp_path / "s.db") as sl:
        # the teacher cannot record a served transfer: no samples leave, the refusal says why
        r = LocalTeacher("t1", _model(), CAPS, ledger=_readonly(tl), student_ledger=sl,
                         requester="s1").transfer(rr, budget)
        assert not r.ok and r.samples is None
        assert r.error_code == "ledger" and "readonly database" in r.error_message
        assert tl.entries() == []
        # the student cannot record what it received: the samples stay, the result says so
        _readonly(tl, False)
        r = LocalTeacher.serving(TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=tl),
                                 student_ledger=_readonly(sl), requester="s1").transfer(rr, budget)
        assert r.ok and len(r.samples) > 0
        assert "readonly database" in r.ledger_error
        # a delivery the student could not record is not acknowledged
        assert r.receipt.startswith("not sent")
        assert [e.outcome for e in tl.entries()] == ["served"]


@pytest.mark.parametrize("field", ["wall_time_s", "think_time_s"])
def test_a_budget_time_that_is_not_finite_is_refused_at_decode_and_leaves_the_id_unused(tmp_path, field):
    """``msgpack`` carries inf; the request never becomes a transfer (protocol.md §4.3), no row."""
    rr = load_questioner("rr").source

    def request(budget):
        return encode_request("transfer", request_id="r", requester="s1", body={
            "transfer_id": "tid-1", "questioner_source": rr, "budget": budget})

    with pytest.raises(DecodeError, match=f"{field} must be a finite number > 0 \\(got inf\\)"):
        decode_request(request({"max_per_class": 2, field: float("inf")}))
    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led)
        ok = svc.handle(decode_request(request({"max_per_class": 2, field: 1e300})),
                        Context(teacher_id="t1", requester="s1", bound=True))
        assert ok.ok  # the same id, now with a finite budget, is a fresh transfer
        assert [e.transfer_id for e in led.entries()] == ["tid-1"]


def test_transfers_the_teacher_could_not_take_are_retried_with_backoff(tmp_path):
    """Issue 11.6: one busy refusal used to lose the stage. Each attempt is its own row."""
    from owdl_mesh.errors import Busy
    from owdl_mesh.service.client import RetryPolicy, run_transfer

    link = LocalTeacher("t1", _model(), CAPS)
    waits, calls = [], []

    def send(body):
        calls.append(body["transfer_id"])
        if len(calls) <= 2:
            raise Busy("t1: no room for another transfer request; retry later")
        return link.transport.request("transfer", body, timeout=30, max_bytes=1 << 26)

    budget = Budget(max_questions=200, max_per_class=3, max_total=50)
    with Ledger(tmp_path / "s.db") as led:
        r = run_transfer(send, load_questioner("rr"), budget, teacher="t1", n_inputs=lambda: 100,
                         ledger=led, student="s1", retry=RetryPolicy(attempts=4, base_s=1, jitter=0.5),
                         sleep=waits.append)
        rows = led.entries()
    assert r.ok and r.attempts == 3 and len(set(calls)) == 3  # a fresh id per attempt
    assert 0.5 <= waits[0] <= 1.5 and 1.0 <= waits[1] <= 3.0  # doubling, with jitter
    assert [e.error_code for e in rows] == ["mesh.busy", "mesh.busy", None]
    # what the teacher itself refused (a policy, a bad program) is never retried
    waits.clear()
    r = run_transfer(lambda body: (_ for _ in ()).throw(DecodeError("bad")), load_questioner("rr"),
                     budget, teacher="t1", n_inputs=lambda: 100, ledger=None, student="s1",
                     retry=RetryPolicy(), sleep=waits.append)
    assert not r.ok and r.attempts == 1 and waits == []


def test_a_busy_teachers_drain_hint_sets_the_wait():
    """A refused request keeps no place in line: waiting less than the queue takes to drain
    only buys another refusal, so the teacher's retry_after_s hint wins when it is longer."""
    from owdl_mesh.errors import Busy
    from owdl_mesh.service.client import RetryPolicy, run_transfer

    waits = []

    def send(body):
        raise Busy("t1: full", detail={"retry_after_s": 3.0})

    r = run_transfer(send, load_questioner("rr"), Budget(), teacher="t1", n_inputs=lambda: 100,
                     ledger=None, student="s1",
                     retry=RetryPolicy(attempts=3, base_s=0.1, jitter=0.5, max_busy_wait_s=8),
                     sleep=waits.append)
    assert not r.ok and r.attempts == 3 and r.retry_after_s == 3.0
    assert len(waits) == 2 and all(3.0 <= w <= 4.5 for w in waits)
    # busy refusals do not use up the attempts: the student keeps coming back as told,
    # until it has waited max_busy_wait_s in all (32 students on one teacher: issue 11)
    waits.clear()
    r = run_transfer(send, load_questioner("rr"), Budget(), teacher="t1", n_inputs=lambda: 100,
                     ledger=None, student="s1",
                     retry=RetryPolicy(attempts=3, base_s=0.1, jitter=0.5, max_busy_wait_s=60),
                     sleep=waits.append)
    assert not r.ok and r.attempts > 3 and sum(waits) <= 60
    assert r.attempts == len(waits) + 1


def test_unreachable_teachers_still_use_up_the_attempts():
    from owdl_mesh.errors import PeerUnavailable
    from owdl_mesh.service.client import RetryPolicy, run_transfer

    waits = []

    def send(body):
        raise PeerUnavailable("t1: gone")

    r = run_transfer(send, load_questioner("rr"), Budget(), teacher="t1", n_inputs=lambda: 100,
                     ledger=None, student="s1", retry=RetryPolicy(attempts=3, base_s=0.5, jitter=0),
                     sleep=waits.append)
    assert not r.ok and r.attempts == 3 and waits == [0.5, 1.0]


# -- delivery receipts and deadlines (issue 11.1) -----------------------------------------

def _send(svc, op, body, requester="s1", **ctx):
    req = decode_request(encode_request(op, request_id="r", requester=requester, body=body))
    return svc.handle(req, Context(teacher_id="t1", requester=requester, bound=True, **ctx))


def _served(svc, tid):
    rr = load_questioner("rr").source
    reply = _send(svc, "transfer", {"transfer_id": tid, "questioner_source": rr,
                                    "budget": {"max_per_class": 2}})
    assert reply.ok
    import hashlib
    return hashlib.sha256(reply.doc.samples).hexdigest()


def test_a_receipt_turns_served_into_delivered_once_and_checks_requester_and_hash(tmp_path):
    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led)
        assert set(svc.card.features) == {"receipt", "deadline", "token", "wire2", "params-bin"}
        sha = _served(svc, "a")
        assert svc.awaiting_receipt == 1 and led.states()["a"].reply_sha256 == sha
        bad = _send(svc, "receipt", {"transfer_id": "a", "reply_sha256": "0" * 64})
        assert bad.error.code == "receipt.mismatch"
        other = _send(svc, "receipt", {"transfer_id": "a", "reply_sha256": sha}, requester="s2")
        assert other.error.code == "receipt.unknown"  # another student cannot confirm it
        unknown = _send(svc, "receipt", {"transfer_id": "zz", "reply_sha256": sha})
        assert unknown.error.code == "receipt.unknown"
        for _ in range(2):  # a repeated receipt is answered, not recorded twice
            ok = _send(svc, "receipt", {"transfer_id": "a", "reply_sha256": sha})
            assert ok.ok and ok.doc == {"transfer_id": "a", "state": "delivered"}
        assert [e.outcome for e in led.entries()] == ["served", "delivered"]
        assert svc.awaiting_receipt == 0 and led.verify() == 2


def test_an_unacknowledged_reply_is_abandoned_after_the_window_and_a_late_receipt_still_counts(tmp_path):
    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led,
                             receipt_window_s=30)
        sha = _served(svc, "a")
        _served(svc, "b")
        assert svc.sweep() == 0  # not due yet
        import time
        assert svc.sweep(now=time.monotonic() + 31) == 2
        assert {k: e.outcome for k, e in led.states().items()} == {"a": "abandoned", "b": "abandoned"}
        assert led.states()["a"].error_code == "receipt.missing"
        assert _send(svc, "receipt", {"transfer_id": "a", "reply_sha256": sha}).ok
        assert led.states()["a"].outcome == "delivered"
        assert svc.abandon("b", "gone") is False  # nothing waits any more


def test_a_restarted_teacher_still_takes_the_receipts_of_replies_it_served_before(tmp_path):
    with Ledger(tmp_path / "t.db") as led:
        sha = _served(TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led), "a")
    with Ledger(tmp_path / "t.db") as led:  # the teacher process restarted
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led)
        assert svc.awaiting_receipt == 1
        assert _send(svc, "receipt", {"transfer_id": "a", "reply_sha256": sha}).ok
        assert led.states()["a"].outcome == "delivered"


def test_a_request_that_waited_past_its_deadline_is_dropped_and_a_late_one_runs_shorter(tmp_path):
    import time
    rr = load_questioner("rr").source
    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led)
        late = _send(svc, "transfer", {"transfer_id": "late", "questioner_source": rr,
                                       "budget": {"max_per_class": 2}, "deadline_s": 5.0},
                     received=time.monotonic() - 10)
        assert late.error.code == "mesh.timeout" and "deadline" in str(late.error)
        assert led.states()["late"].outcome == "error"  # ledgered like every refusal
        short = _send(svc, "transfer", {"transfer_id": "short", "questioner_source": rr,
                                        "budget": {"max_per_class": 2}, "deadline_s": 5.0},
                      received=time.monotonic() - 2)
        assert short.ok and short.doc.granted["wall_time_s"] <= 2.0  # 5 − 2 waited − margin


def test_a_local_transfer_is_acknowledged_and_both_ledgers_reconcile(tmp_path):
    from owdl_mesh.ledger import reconcile
    with Ledger(tmp_path / "t.db") as tl, Ledger(tmp_path / "s.db") as sl:
        link = LocalTeacher("t1", _model(), CAPS, ledger=tl, student_ledger=sl, requester="s1",
                            round_trip=True)
        r = link.transfer(load_questioner("rr"), Budget(max_questions=200, max_per_class=3))
        assert r.ok and r.receipt == "acknowledged"
        assert sl.entries()[0].reply_sha256 == tl.entries()[0].reply_sha256 == r.reply_sha256
        rec = reconcile(tl, sl)
    assert rec.ok and rec.matched == 1 and rec.unacknowledged == ()


def test_the_card_publishes_the_localize_row_cap():
    svc = TeacherService("t1", _model(), CAPS, InProcessRunner(),
                         mods=[BudgetPolicy(PolicyConfig.model_validate({"default": {"max_localize_rows": 64}}))])
    assert svc.card.max_localize_rows == 64
    assert TeacherService("t1", _model(), CAPS, InProcessRunner()).card.max_localize_rows == 8 * 1024 * 1024 // 4 // 100


def test_running_out_of_memory_is_an_oversize_refusal_with_a_row_not_an_internal_error(tmp_path):
    """Issue 11.2 / 12: a MemoryError used to come back as the generic `error` code."""
    rr = load_questioner("rr").source
    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led)

        def hungry(*a, **k):
            raise MemoryError  # what a huge grant or batch does to a small teacher

        svc.runner.run = hungry  # isolates the service's handling of the error
        r = _send(svc, "transfer", {"transfer_id": "m", "questioner_source": rr,
                                    "budget": {"max_per_class": 2}})
        assert r.error.code == "wire.oversize" and "out of memory" in str(r.error)
        assert led.states()["m"].error_code == "wire.oversize"  # ledgered like any refusal


def test_unknown_receipts_are_judged_from_memory_and_a_busy_receipt_is_retried(tmp_path):
    """Issue 19.4/19.5: an id the teacher is not waiting on costs no ledger read; a busy
    receipt is sent again after the hint; a mismatch never names the reply's hash."""
    from owdl_mesh.errors import Busy
    from owdl_mesh.service.client import send_receipt

    with Ledger(tmp_path / "t.db") as led:
        svc = TeacherService("t1", _model(), CAPS, InProcessRunner(), ledger=led)
        sha = _served(svc, "a")
        assert svc.awaits_receipt("a", "s1") and not svc.awaits_receipt("a", "s2")
        assert not svc.awaits_receipt("zz", "s1")
        reads = []
        led.state = lambda *a: reads.append(a)  # type: ignore[method-assign]
        unknown = _send(svc, "receipt", {"transfer_id": "zz", "reply_sha256": sha})
        assert unknown.error.code == "receipt.unknown" and reads == []  # memory only
        bad = _send(svc, "receipt", {"transfer_id": "a", "reply_sha256": "0" * 64})
        assert bad.error.code == "receipt.mismatch" and sha[:6] not in str(bad.error)
    answers = [Busy("full", detail={"retry_after_s": 0.5}), Busy("full"),
               {"transfer_id": "a", "state": "delivered"}]
    slept: list[float] = []

    def send(body):
        a = answers.pop(0)
        if isinstance(a, Exception):
            raise a
        return a

    send_receipt(send, "a", sha, teacher="t1", sleep=slept.append)
    assert slept == [0.5, 0.25] and not answers
    answers[:] = [Busy("full", detail={"retry_after_s": 5.0})] * 10
    with pytest.raises(Busy):  # not past its busy wait, well inside the receipt window
        send_receipt(send, "a", sha, teacher="t1", sleep=slept.append, busy_wait_s=12)
