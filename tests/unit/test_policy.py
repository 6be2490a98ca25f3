"""The per-requester budget middleware, driven with a hand-moved clock (no network)."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import wire
from owdl_mesh.errors import AccessDenied, ConfigError
from owdl_mesh.mesh.admission import FairQueue
from owdl_mesh.service.envelope import decode_request, encode_request
from owdl_mesh.service.policy import (
    BudgetPolicy,
    Context,
    PolicyConfig,
    Reply,
    Usage,
    compose,
    load_policy,
)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _loc(rows: int):
    return decode_request(encode_request("localize", request_id="r", requester="s",
                                         body={"x": wire.pack_array(np.zeros((rows, 100), np.float32)),
                                               "kind": "probs"}))


def _tr(**budget):
    return decode_request(encode_request("transfer", request_id="r", requester="s",
                                         body={"transfer_id": "t", "questioner_source": "x",
                                               "budget": budget}))


CTX = Context(teacher_id="t1", requester="s", bound=False)


def _echo(req, ctx):
    if req.op == "localize":
        return Reply(doc="ok", usage=Usage(questions=int(req.body.x["shape"][0])))
    b = req.body.budget
    return Reply(doc=b, usage=Usage(questions=b.max_questions // 2, samples=3, bytes=100))


def test_window_counts_localize_rows_and_slides():
    clock = Clock()
    pol = BudgetPolicy(PolicyConfig.model_validate(
        {"default": {"questions_per_window": 100, "window_s": 60}}), clock=clock)
    h = compose(_echo, [pol])
    assert h(_loc(60), CTX).ok
    r = h(_loc(60), CTX)
    assert not r.ok and r.error.code == "budget.exceeded" and "40 of 100" in str(r.error)
    assert h(_loc(40), CTX).ok
    clock.t += 61  # the window slides past the first requests
    assert h(_loc(100), CTX).ok


def test_transfer_is_clamped_to_per_transfer_caps_and_what_is_left():
    clock = Clock()
    pol = BudgetPolicy(PolicyConfig.model_validate({"default": {
        "questions_per_window": 1000, "samples_per_window": 50,
        "per_transfer": {"max_per_class": 4, "max_questions": 800}}}), clock=clock)
    h = compose(_echo, [pol])
    granted = h(_tr(max_questions=5000, max_per_class=10, max_total=500), CTX).doc
    assert (granted.max_questions, granted.max_per_class, granted.max_total) == (800, 4, 50)
    # actual usage was charged (400 questions, 3 samples), not the reservation
    assert pol.used("s")[0] == Usage(questions=400, samples=3, bytes=100)
    granted = h(_tr(max_questions=5000), CTX).doc
    assert granted.max_questions == 600 and granted.max_total == 47


def test_allow_list_bound_identity_and_rate():
    pol = BudgetPolicy(PolicyConfig.model_validate(
        {"allow": ["s"], "require_bound": True, "default": {"requests_per_window": 2}}), clock=Clock())
    h = compose(_echo, [pol])
    r = h(_loc(1), Context(teacher_id="t1", requester="s", bound=False))
    assert isinstance(r.error, AccessDenied) and "requires the requester id in the key" in str(r.error)
    r = h(_loc(1), Context(teacher_id="t1", requester="x", bound=True))
    assert isinstance(r.error, AccessDenied) and "not allowed" in str(r.error)
    bound = Context(teacher_id="t1", requester="s", bound=True)
    assert h(_loc(1), bound).ok and h(_loc(1), bound).ok
    assert h(_loc(1), bound).error.code == "budget.exceeded"


def test_per_requester_overrides_and_batch_cap():
    pol = BudgetPolicy(PolicyConfig.model_validate(
        {"requesters": {"s": {"max_localize_rows": 10}}}), clock=Clock())
    h = compose(_echo, [pol])
    assert h(_loc(11), CTX).error.code == "budget.refused"
    assert h(_loc(11), Context(teacher_id="t1", requester="other", bound=False)).ok


def test_compose_order_is_outermost_first():
    calls = []

    def mw(name):
        def m(req, ctx, nxt):
            calls.append(name)
            return nxt(req, ctx)
        return m

    compose(_echo, [mw("a"), mw("b")])(_loc(1), CTX)
    assert calls == ["a", "b"]


def test_load_policy_rejects_unknown_keys(tmp_path):
    good = tmp_path / "p.toml"
    good.write_text('[policy]\nallow = ["s"]\n[policy.default]\nquestions_per_window = 5\n'
                    '[policy.default.per_transfer]\nmax_per_class = 2\n')
    assert load_policy(good).default.transfer_caps().max_per_class == 2
    bad = tmp_path / "b.toml"
    bad.write_text("[policy.default]\nquestion_per_window = 5\n")
    with pytest.raises(ConfigError, match="question_per_window"):
        load_policy(bad)
    bad.write_text("[policy.default.per_transfer]\nmax_per_klass = 2\n")
    with pytest.raises(ConfigError, match="max_per_klass"):
        load_policy(bad)


def test_fair_queue_round_robin_and_bounds():
    q = FairQueue(capacity=5, per_requester=3)
    for i in range(3):
        assert q.put("greedy", f"g{i}")
    assert not q.put("greedy", "g3")  # its share is full, others still get in
    assert q.put("polite", "p0") and q.put("late", "l0")
    assert not q.put("x", "x0")  # total capacity
    assert [q.get() for _ in range(5)] == ["g0", "p0", "l0", "g1", "g2"]
    q.put("a", 1)
    assert q.close() == [1] and q.get() is None and not q.put("a", 2)


def test_fair_queue_line_serves_refused_requesters_in_their_turn_and_stays_bounded():
    """Issue 19.6: room that frees up goes to the head of the waiting line, whoever asks."""
    q = FairQueue(capacity=1, per_requester=1, tickets=2)
    hold = lambda position: 1.0  # noqa: E731
    assert q.offer("a", "a0", hold_s=hold, now=0.0) == (True, None)
    assert q.offer("b", "b0", hold_s=hold, now=0.0) == (False, 0)
    assert q.offer("c", "c0", hold_s=hold, now=0.1) == (False, 1)
    assert q.offer("d", "d0", hold_s=hold, now=0.1) == (False, None)  # the line is full
    assert q.offer("a", "a1", hold_s=hold, now=0.2) == (False, None)  # its own share is full
    assert q.get() == "a0"
    assert q.offer("c", "c0", hold_s=hold, now=0.3) == (False, 1)  # the room is b's
    assert q.offer("b", "b0", hold_s=hold, now=0.4) == (True, None) and q.waiting == 1
    assert q.get() == "b0"
    # c's place lapses unrenewed (its student gave up): the room goes to whoever asks
    assert q.offer("d", "d0", hold_s=hold, now=1.5) == (True, None) and q.waiting == 0
    assert not FairQueue(capacity=1, per_requester=1).offer("x", 1)[1]  # no line: no place


def test_window_running_totals_match_the_charges_and_untracked_requesters_cost_nothing():
    clock = Clock()
    pol = BudgetPolicy(PolicyConfig.model_validate(
        {"default": {"questions_per_window": 10**9, "window_s": 10},
         "requesters": {"free": {}}}), clock=clock)
    h = compose(_echo, [pol])
    rng = np.random.default_rng(0)
    sent = []  # (time, rows) of every admitted request
    for _ in range(300):
        clock.t += float(rng.uniform(0, 0.2))
        rows = int(rng.integers(1, 50))
        assert h(_loc(rows), CTX).ok
        sent.append((clock.t, rows))
        assert h(_loc(rows), Context(teacher_id="t1", requester="free", bound=False)).ok
    horizon = clock.t - 10
    alive = [r for t, r in sent if t >= horizon]
    assert pol.used("s") == (Usage(questions=sum(alive)), len(alive))
    assert pol.used("free") == (Usage(), 0) and "free" not in pol.window._accounts
