"""The in-memory teacher is the mesh's twin: one TeacherService, two transports, same results."""

from __future__ import annotations

import contextlib
import random

import pytest

from owdl_mesh.errors import Busy
from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import Discovery, TeacherPeer, ZenohTeacher
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import BudgetPolicy, Inbox, LocalTeacher, PolicyConfig, Reply, TeacherService
from owdl_mesh.service.client import RetryPolicy
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from mesh_peers import CAPS, FLEET, endpoint, free_port, prototype_model, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

#: Columns that name the occasion, not the transfer (the time and id of each attempt).
_OCCASION = {"transfer_id", "time", "seq", "hash", "prev_hash"}


def _row(ledger: Ledger) -> dict | list[dict]:
    """The ledger's one row, or its rows when a transfer took more (served, delivered)."""
    rows = [{k: v for k, v in e.to_dict().items() if k not in _OCCASION} for e in ledger.entries()]
    return rows[0] if len(rows) == 1 else rows


def _policy() -> BudgetPolicy:
    return BudgetPolicy(PolicyConfig.model_validate(
        {"default": {"per_transfer": {"max_per_class": 3}, "samples_per_window": 10_000}}))


@pytest.mark.parametrize("round_trip", [False, True])
@pytest.mark.parametrize("scheme,codec", [("entropy", "plain"), ("replay", "compact8")])
def test_same_transfer_same_samples_and_rows_in_memory_and_over_zenoh(tmp_path, round_trip, scheme, codec):
    program = load_questioner(scheme)
    budget = Budget(max_questions=400, max_per_class=5, max_total=200,
                    max_replay_per_class=4 if program.uses_replay else 0)
    model = prototype_model()
    results, rows = {}, {}
    # the in-memory twin: the same service class, the same policy, ledgers on disk
    with Ledger(tmp_path / "mt.db") as tled, Ledger(tmp_path / "ms.db") as sled:
        service = TeacherService("t1", model, CAPS, InProcessRunner(), mods=[_policy()], ledger=tled)
        link = LocalTeacher.serving(service, requester="s1", student_ledger=sled, round_trip=round_trip)
        results["memory"] = link.transfer(program, budget, seed=11, codec=codec)
        rows["memory"] = (_row(tled), _row(sled))
    port = free_port()
    with session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss, \
            Ledger(tmp_path / "zt.db") as tled, Ledger(tmp_path / "zs.db") as sled:
        with TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=model, caps=CAPS,
                         runner=InProcessRunner(), middlewares=[_policy()], ledger=tled), \
                Discovery(ss, FLEET) as disc:
            disc.wait_for(["t1"], timeout=20)
            link = ZenohTeacher(ss, FLEET, "t1", requester="s1", timeout=20, ledger=sled)
            results["zenoh"] = link.transfer(program, budget, seed=11, codec=codec)
        rows["zenoh"] = (_row(tled), _row(sled))
    mem, zen = results["memory"], results["zenoh"]
    assert mem.ok and zen.ok, (mem.error_message, zen.error_message)
    assert mem.samples.encode(codec) == zen.samples.encode(codec)
    assert mem.budget == zen.budget and mem.budget.max_per_class == 3  # the policy clamped both
    assert mem.questions_used == zen.questions_used and mem.reply_bytes == zen.reply_bytes
    assert rows["memory"] == rows["zenoh"]
    teacher_rows, student_row = rows["memory"]
    # the teacher served, the student's receipt came back: served then delivered, both ways
    assert [r["outcome"] for r in teacher_rows] == ["served", "delivered"]
    teacher_row = teacher_rows[-1]
    assert student_row["outcome"] == "delivered"
    assert teacher_row["reply_sha256"] == student_row["reply_sha256"]
    assert teacher_row["role"] == "teacher" and student_row["role"] == "student"
    assert teacher_row["samples"] == student_row["samples"] == len(mem.samples)


def test_refusals_are_the_same_both_ways(tmp_path):
    """A policy refusal: the same code, message and rows in memory and over Zenoh."""
    deny = BudgetPolicy(PolicyConfig.model_validate({"allow": ["someone-else"]}))
    program = load_questioner("rr")
    budget = Budget(max_questions=100, max_per_class=2, max_total=50)
    model = prototype_model()
    out = {}
    with Ledger(tmp_path / "mt.db") as tled, Ledger(tmp_path / "ms.db") as sled:
        link = LocalTeacher("t1", model, CAPS, mods=[deny], ledger=tled, requester="s1",
                            student_ledger=sled, round_trip=True)
        r = link.transfer(program, budget)
        out["memory"] = (r.error_code, r.error_message, _row(tled), _row(sled))
    port = free_port()
    with session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss, \
            Ledger(tmp_path / "zt.db") as tled, Ledger(tmp_path / "zs.db") as sled:
        with TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=model, caps=CAPS,
                         runner=InProcessRunner(), middlewares=[deny], ledger=tled), \
                Discovery(ss, FLEET) as disc:
            disc.wait_for(["t1"], timeout=20)
            r = ZenohTeacher(ss, FLEET, "t1", requester="s1", timeout=20, ledger=sled).transfer(program, budget)
        out["zenoh"] = (r.error_code, r.error_message, _row(tled), _row(sled))
    assert out["memory"] == out["zenoh"]
    code, message, teacher_row, student_row = out["memory"]
    assert code == "mesh.denied" and "not allowed" in message
    assert teacher_row["outcome"] == student_row["outcome"] == "error"
    assert teacher_row["granted"] == student_row["granted"] == {}


def test_localize_is_the_same_both_ways():
    model = prototype_model()
    x = random_rr(__import__("numpy").random.default_rng(0), 16)
    local = LocalTeacher("t1", model, CAPS, round_trip=True).localize(x, "ranks")
    port = free_port()
    with (session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss,
          TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=model, caps=CAPS,
                      runner=InProcessRunner()),
          Discovery(ss, FLEET) as disc):
        disc.wait_for(["t1"], timeout=20)
        remote = ZenohTeacher(ss, FLEET, "t1", requester="s1", timeout=20).localize(x, "ranks")
    assert (local == remote).all() and local.dtype == remote.dtype


class _BusyFirst:
    """A teacher mod that refuses its first ``n`` transfer requests ``mesh.busy`` with a
    drain hint, then lets them through: a scripted busy teacher."""

    def __init__(self, n: int) -> None:
        self.left = n

    def __call__(self, request, ctx, call_next):
        if request.op == "transfer" and self.left > 0:
            self.left -= 1
            return Reply.refuse(Busy(f"{ctx.teacher_id}: no room for another transfer (scripted)"),
                                {"retry_after_s": 0.7})
        return call_next(request, ctx)


def test_the_student_side_is_the_same_both_ways(tmp_path):
    """One StudentClient, two transports: a scripted busy teacher gets the same retry
    decisions (waits, attempts, one row per attempt on both sides), the delivery is kept in
    the inbox and acknowledged, and a restarted student takes it from the inbox without
    asking the teacher again, in memory and over Zenoh alike."""
    program = load_questioner("rr")
    budget = Budget(max_questions=200, max_per_class=3, max_total=60)
    retry = RetryPolicy(attempts=4, base_s=0.3, max_s=2.0, jitter=0.5)
    model = prototype_model()
    out = {}

    def run(name, make_link):
        waits = []
        with Ledger(tmp_path / f"{name}-t.db") as tled, Ledger(tmp_path / f"{name}-s.db") as sled:
            inbox = Inbox(tmp_path / f"{name}-inbox", sled)
            with make_link(tled, sled, inbox, waits) as (first, again):
                r = first.transfer(program, budget, seed=5)
                kept = again.transfer(program, budget, seed=5)  # a restart, before learning
            out[name] = {
                "waits": waits, "attempts": r.attempts, "ok": r.ok,
                "receipt": r.receipt, "samples": r.samples.encode("plain"),
                "kept": (kept.from_inbox, kept.transfer_id == r.transfer_id,
                         kept.samples.encode("plain")),
                "inbox": [{k: e[k] for k in ("receipt", "teacher")} for e in inbox.entries()],
                "teacher_rows": _row(tled), "student_rows": _row(sled)}

    @contextlib.contextmanager
    def memory(tled, sled, inbox, waits):
        service = TeacherService("t1", model, CAPS, InProcessRunner(), mods=[_BusyFirst(2)],
                                 ledger=tled)

        def link():
            return LocalTeacher.serving(service, requester="s1", student_ledger=sled,
                                        round_trip=True, retry=retry, inbox=inbox,
                                        sleep=waits.append, rng=random.Random(3))
        yield link(), link()

    @contextlib.contextmanager
    def zenoh(tled, sled, inbox, waits):
        port = free_port()
        with (session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss,
              TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=model, caps=CAPS,
                          runner=InProcessRunner(), middlewares=[_BusyFirst(2)], ledger=tled),
              Discovery(ss, FLEET) as disc):
            disc.wait_for(["t1"], timeout=20)

            def link():
                return ZenohTeacher(ss, FLEET, "t1", requester="s1", timeout=20, ledger=sled,
                                    retry=retry, inbox=inbox, sleep=waits.append,
                                    rng=random.Random(3))
            yield link(), link()

    run("memory", memory)
    run("zenoh", zenoh)
    assert out["memory"] == out["zenoh"]
    mem = out["memory"]
    assert mem["ok"] and mem["attempts"] == 3 and len(mem["waits"]) == 2
    assert all(0.7 <= w <= 1.05 for w in mem["waits"])  # the hint, jittered by at most 50 %
    assert mem["receipt"] == "acknowledged" and mem["kept"][:2] == (True, True)
    assert mem["inbox"] == [{"receipt": "acknowledged", "teacher": "t1"}]
    # two busy refusals and one delivery on each side, and no second purchase
    assert [r["outcome"] for r in mem["student_rows"]] == ["error", "error", "delivered"]
    assert [r["error_code"] for r in mem["teacher_rows"]][:2] == ["mesh.busy", "mesh.busy"]
    assert [r["outcome"] for r in mem["teacher_rows"]][-2:] == ["served", "delivered"]
