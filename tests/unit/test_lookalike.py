"""The view prior and the lookalike questioner: questions shaped like real views."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import qkit
from owdl_mesh.errors import LearningError
from owdl_mesh.learning.prior import ViewPrior
from owdl_mesh.perception.rrf import khot_from_ranking, random_rr
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from test_confidence import KINDS, aligned_teacher, transfer


def _views(seed: int = 0, n_per: int = 30, classes=(0, 1, 2, 3)):
    """Views of ``classes``: own class at rank 1 or 2, then fixed look-alikes c+10, c+20, …"""
    rng = np.random.default_rng(seed)
    rows, cls = [], []
    for c in classes:
        for _ in range(n_per):
            look = [c + 10 * j for j in range(1, 6)]
            rest = [int(v) for v in rng.permutation(100) if v not in look and v != c][:4]
            r = [c] + look + rest if rng.random() < 0.7 else [look[0], c] + look[1:] + rest
            rows.append(r)
            cls.append(c)
    return khot_from_ranking(np.asarray(rows), 100), np.asarray(cls)


def test_prior_measures_rank_of_own_place_and_look_alikes():
    x, c = _views()
    p = ViewPrior.from_views(x, c, k=10)
    assert p.rank_prior.shape == (10,) and abs(p.rank_prior.sum() - 1) < 1e-9
    assert 0.6 < p.rank_prior[0] < 0.8 and 0.2 < p.rank_prior[1] < 0.4
    # class 0's strongest neighbours are its look-alikes, and the matrix is symmetric
    assert set(np.argsort(-p.affinity[0])[:5]) == {10, 20, 30, 40, 50}
    np.testing.assert_allclose(p.affinity, p.affinity.T)
    # a foreign place (10: only ever seen as a look-alike) has a row too
    assert p.affinity[10].sum() > 0 and np.argmax(p.affinity[10]) in (0, 20)


def test_prior_round_trips_through_its_text():
    x, c = _views(1)
    p = ViewPrior.from_views(x, c, k=10)
    text = p.encode(m=8)
    assert text.startswith("v1;") and len(text) < 4 * 8 * 100 + 200
    rank, aff = qkit.decode_view_prior(text, 100, 10)
    np.testing.assert_allclose(rank, p.rank_prior, atol=1e-3)
    # the 8 strongest neighbours of every class survive, in order, quantised
    for cls in (0, 3, 10):
        assert list(np.argsort(-aff[cls], kind="stable")[:3]) == list(np.argsort(-p.affinity[cls], kind="stable")[:3])


@pytest.mark.parametrize("bad", ["v2;1;1;00", "v1;1,1;2;zz", "v1;1;1;0000", "v1;nan;1;" + "00" * 200,
                                 "v1;1;1;" + "ff" * 200])
def test_malformed_prior_text_is_a_clear_error(bad):
    with pytest.raises(ValueError):
        qkit.decode_view_prior(bad, 100, 10)


def test_binary_prior_carries_the_same_numbers_in_half_the_bytes():
    x, c = _views(1)
    p = ViewPrior.from_views(x, c, k=10)
    text, data = p.encode(), p.encode_binary()
    assert isinstance(data, bytes) and data.startswith(b"VP2")
    assert len(data) == 3 + 2 + 2 * 10 + 2 * 16 * 100 and len(data) < len(text) / 2
    r_text, a_text = qkit.decode_view_prior(text, 100, 10)
    r_bin, a_bin = qkit.decode_view_prior(data, 100, 10)
    # equal, not close: the questions a teacher draws do not depend on the form
    assert np.array_equal(r_text, r_bin) and np.array_equal(a_text, a_bin)
    assert np.array_equal(qkit.decode_view_prior(b"", 100, 10)[1], qkit.decode_view_prior("", 100, 10)[1])


@pytest.mark.parametrize(("bad", "match"), [
    (b"VP1\x0a\x10" + b"\x00" * 3220, "starts with"),
    (b"VP2\x0a", "starts with"),
    (b"VP2\x0a\x10\x00\x00", "too short"),
    (b"VP2\x01\x10\x10\x27" + b"\x00" * 10, "holds 10 bytes, expected 3200"),
    (b"VP2\x01\x01\x10\x27" + b"\xff\x01" * 100, "outside the class space"),
    (b"VP2\x01\x01\x00\x00" + b"\x00\x01" * 100, "not all 0"),
])
def test_malformed_binary_prior_is_a_clear_error(bad, match):
    with pytest.raises(ValueError, match=match):
        qkit.decode_view_prior(bad, 100, 10)


def test_the_learner_sends_bytes_only_to_teachers_that_take_them():
    from owdl_mesh.learning.learner import ContinualLearner
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.transfer.budget import Budget

    x, c = _views(1)
    learner = ContinualLearner(MLPLocalizer(100, 100, 16, seed=0), "lookalike",
                               Budget(max_questions=100, max_per_class=1, max_total=100),
                               own_views=(x, c))
    program = load_questioner("lookalike")
    assert learner.params_for(program, features=("receipt", "params-bin"))["prior"] == \
        learner.prior.encode_binary()
    assert learner.params_for(program, features=("receipt",))["prior"] == learner.prior.encode()
    assert learner.params_for(program, {"prior": "mine"})["prior"] == "mine"


def test_a_binary_prior_travels_in_a_transfer_request():
    from owdl_mesh.service.envelope import decode_request, encode_request

    x, c = _views(1)
    data = ViewPrior.from_views(x, c, 10).encode_binary()
    payload = encode_request("transfer", request_id="r1", requester="robot-s", body={
        "transfer_id": "t1", "questioner_source": load_questioner("lookalike").source,
        "budget": {"max_questions": 10, "max_per_class": 1, "max_total": 10},
        "params": {"prior": data}})
    assert decode_request(payload).body.params["prior"] == data


def test_a_transfer_with_a_binary_prior_buys_what_the_text_buys():
    loc = aligned_teacher(3, "probs")
    x, c = _views(0, classes=tuple(int(v) for v in loc.classes[:4]))
    p = ViewPrior.from_views(x, c, 10)
    by_text = transfer("lookalike", loc, "probs", T=2, Tq=2000, params={"prior": p.encode()})
    by_bytes = transfer("lookalike", loc, "probs", T=2, Tq=2000, params={"prior": p.encode_binary()})
    assert by_text.ok and by_bytes.ok
    assert np.array_equal(by_text.samples.x, by_bytes.samples.x)
    assert np.array_equal(by_text.samples.y, by_bytes.samples.y)


def test_prior_needs_rrf_views():
    with pytest.raises(LearningError, match="needs"):
        ViewPrior.from_views(np.zeros((3, 100)), np.zeros(4, int))
    with pytest.raises(LearningError, match="finite"):
        ViewPrior.from_views(np.full((2, 100), np.nan), np.zeros(2, int))


def test_lookalike_rankings_follow_the_prior():
    x, c = _views(2)
    rank, aff = qkit.decode_view_prior(ViewPrior.from_views(x, c, 10).encode(), 100, 10)
    rng = np.random.default_rng(0)
    anchors = np.full(4000, 0)
    r = qkit.lookalike_rankings(rng, anchors, rank, aff, 10, mix=0.1)
    assert r.shape == (4000, 10)
    assert all(len(set(row)) == 10 for row in r[:200].tolist())
    pos = np.argmax(r == 0, axis=1)
    assert (r == 0).any(axis=1).all()
    assert abs((pos == 0).mean() - rank[0]) < 0.03
    # look-alikes of 0 fill the ranking far more often than chance (5 of 99 per slot)
    share = np.isin(r, [10, 20, 30, 40, 50]).sum(axis=1).mean()
    assert share > 3.0, share
    # no prior: uniform look-alikes, built-in rank prior
    rank0, aff0 = qkit.decode_view_prior("", 100, 10)
    r0 = qkit.lookalike_rankings(rng, anchors, rank0, aff0, 10)
    assert np.isin(r0, [10, 20, 30, 40, 50]).sum(axis=1).mean() < 1.0
    assert abs((np.argmax(r0 == 0, axis=1) == 0).mean() - qkit.DEFAULT_RANK_PRIOR[0]) < 0.03


def test_metadata_and_declared_prior_parameter():
    prog = load_questioner("lookalike")
    assert prog.name == "lookalike" and prog.accepts == KINDS and not prog.uses_replay
    assert prog.params["prior"] == ""


@pytest.mark.parametrize("kind", KINDS)
def test_runs_on_every_kind_and_spends_exactly_the_budget(kind):
    loc = aligned_teacher(3, kind)
    r = transfer("lookalike", loc, kind, T=3, Tq=800)
    counts = r.samples.per_class_counts()
    assert r.questions_used == 800
    assert max(counts.values()) <= 3 and set(counts) <= set(loc.classes.tolist())
    # the focus finds (nearly) every class the teacher knows
    assert len(counts) >= 9, counts


def test_focus_spends_the_budget_on_the_teachers_places():
    loc = aligned_teacher(4, "probs")
    r = transfer("lookalike", loc, "probs", T=1, Tq=2000)
    x = r.samples.x
    top = qkit.question_rankings(x, 10)
    # kept questions are anchored on the class they were answered as, near the top
    assert np.mean([c in row[:3] for c, row in zip(r.samples.cls, top)]) > 0.9


def test_more_confident_than_entropy_over_random_questions():
    gaps = []
    for seed in range(4):
        loc = aligned_teacher(seed, "probs")
        la = transfer("lookalike", loc, "probs", T=2, Tq=1000, seed=seed, params={"spread": 0.0}).samples
        en = transfer("entropy", loc, "probs", T=2, Tq=1000, seed=seed).samples
        gaps.append(la.y.max(axis=1).mean() - en.y.max(axis=1).mean())
    assert min(gaps) > 0, gaps


def test_non_rrf_inputs_fall_back_to_random_questions():
    from owdl_mesh.localizers.prototype import PrototypeLocalizer
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.record import TeacherModel

    rng = np.random.default_rng(0)
    loc = PrototypeLocalizer(random_rr(rng, 5, 60, 10), np.arange(5), 100, temperature=0.5)
    b = Budget(max_questions=300, max_per_class=2, kind="probs")
    r = InProcessRunner().run(load_questioner("lookalike"), TeacherModel(loc), b, seed=0)
    assert r.ok and r.questions_used == 300 and len(r.samples) > 0


def test_spread_keeps_the_surest_first_then_typical_questions():
    loc = aligned_teacher(5, "probs")
    best = transfer("lookalike", loc, "probs", T=4, Tq=2000, seed=1, params={"spread": 0.0}).samples
    spread = transfer("lookalike", loc, "probs", T=4, Tq=2000, seed=1).samples
    one = transfer("lookalike", loc, "probs", T=1, Tq=2000, seed=1).samples
    conf = lambda s: s.y.max(axis=1)  # noqa: E731
    # T = 1: the surest question of each class, with or without spread
    for c in np.unique(one.cls):
        assert conf(one)[one.cls == c].max() >= conf(best)[best.cls == c].max() - 1e-6
    # T = 4: spread reaches further down the class than the 4 best do
    assert conf(spread).mean() < conf(best).mean()
    assert len(spread) == len(best)


def test_avoid_keeps_questions_that_rank_the_students_places_high_last():
    loc = aligned_teacher(3, "probs")
    # the student's places look like the teacher's: the prior puts them beside them
    x, c = _views(0, classes=tuple(int(v) for v in loc.classes[:4]))
    prior = ViewPrior.from_views(x, c, 10).encode()
    own = [int(v) + 10 for v in loc.classes[:4]]

    def share(avoid):
        r = transfer("lookalike", loc, "probs", T=5, Tq=3000, params={"prior": prior, "avoid": avoid})
        top = qkit.question_rankings(r.samples.x, 10)
        return np.isin(top[:, :2], own).any(axis=1).mean(), r.samples.per_class_counts()

    before, counts = share("")
    after, counts_after = share(",".join(map(str, own)))
    assert before > 0.1 and after == 0.0
    assert counts_after == counts  # still T per class
    assert load_questioner("lookalike").params["avoid"] == ""
