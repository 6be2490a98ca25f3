"""The student's trust checks, the lying teachers they face, and feature-space identity."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from owdl_mesh.errors import ConfigError
from owdl_mesh.learning import ContinualLearner, LearningConfig
from owdl_mesh.learning.trust import TrustConfig, judge, label_in_question
from owdl_mesh.ledger import Ledger
from owdl_mesh.localizers.liar import LyingLocalizer
from owdl_mesh.localizers.mlp import MLPLocalizer, SupervisedConfig
from owdl_mesh.perception.feature_space import feature_space_digest
from owdl_mesh.perception.rrf import khot_rrf
from owdl_mesh.service import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.samples import SampleSet

N, K = 40, 5
CFG = LearningConfig(hidden=64, epochs=4, batch_size=64, self_replay_per_class=10,
                     self_replay_question_factor=5)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _views(classes, n, rng):
    """RRF-like views: a place's own id ranks first or second, its neighbours after it."""
    c = np.repeat(np.asarray(classes), n)
    p = rng.random((len(c), N)) * 0.3
    p[np.arange(len(c)), c] += 1.0 + rng.random(len(c))
    p[np.arange(len(c)), (c + 1) % N] += 0.8
    return khot_rrf(p / p.sum(axis=1, keepdims=True), K).astype(np.float32), c


def _model(classes, seed, rng, n=30):
    x, c = _views(classes, n, rng)
    m = MLPLocalizer(N, N, 64, seed=seed)
    m.train_supervised(x, c, SupervisedConfig(epochs=15, batch_size=32), seed=seed)
    m.meta = dataclasses.replace(m.meta, feature_space="fs1-" + "ab" * 16)
    return m, (x, c)


def _scene(mode=None, ledgers=(None, None)):
    rng = np.random.default_rng(0)
    student, own = _model(range(0, 6), 0, rng)
    t1, _ = _model(range(6, 12), 1, rng)
    t2, _ = _model(range(12, 18), 2, rng)
    caps = Budget(max_questions=3000, max_per_class=5, max_total=200)
    loc2 = t2 if mode is None else LyingLocalizer(t2, mode, classes=range(12, 18),
                                                  targets=range(0, 12), honest_on=range(0, 6))
    teachers = [LocalTeacher("t1", TeacherModel(t1), caps, k=K, classes=range(6, 12), ledger=ledgers[0]),
                LocalTeacher("t2", TeacherModel(loc2), caps, k=K, classes=range(12, 18),
                             ledger=ledgers[1])]
    return student, own, teachers


def test_label_in_question_reads_the_k_ranked_places():
    x = np.zeros((3, 6), np.float32)
    x[0, [1, 2]] = [1.0, 0.5]
    x[1, [1, 2]] = [1.0, 0.5]
    x[2] = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4]  # a dense input: the label must be in its top k
    assert label_in_question(x, np.array([2, 4, 1]), 2).tolist() == [True, False, True]
    assert label_in_question(x, np.array([0, 0, 3]), 2).tolist() == [False, False, False]


@pytest.mark.parametrize("mode", ["shuffle", "noise", "poison"])
def test_a_lying_teacher_is_refused_and_its_samples_are_not_learned(tmp_path, mode):
    from owdl_mesh.ledger import reconcile

    t_led = [Ledger(tmp_path / "t1.db"), Ledger(tmp_path / "t2.db")]
    student, own, teachers = _scene(mode, t_led)
    events = []
    with Ledger(tmp_path / "s.db") as led:
        for t in teachers:
            t.student_ledger = led
        learner = ContinualLearner(student, "lookalike", Budget(max_questions=2000, max_per_class=5,
                                                                max_total=200),
                                   CFG, own_views=own, ledger=led, on_event=events.append)
        r1, r2 = learner.run(teachers)
        rows = led.entries()
        # the teacher's ledger stays true: the refused transfer was delivered and acknowledged
        assert [e.outcome for e in t_led[1].entries()] == ["served", "delivered"]
        rec = reconcile(t_led[1], led, teacher_id="t2", student_id="student")
        assert rec.ok and rec.matched == 1
    for t in t_led:
        t.close()
    assert r1.ok and r1.verdict["verdict"] == "accept"
    assert not r2.ok and r2.error_code == "trust.refused" and r2.verdict["verdict"] == "refuse"
    assert r2.bought > 0  # bought and paid for ...
    assert not set(range(12, 18)) & set(learner.student.meta.classes)  # ... never learned
    assert learner.student.meta.lineage[-1].endswith("@t2:refuse")
    assert [st["verdict"] for st in learner.student.meta.extra["stages"]] == ["accept", "refuse"]
    judged = [e for e in rows if e.verdict is not None]
    assert [(e.teacher_id, e.verdict) for e in judged] == [("t1", "accept"), ("t2", "refuse")]
    assert judged[1].evidence["reason"] and judged[1].outcome == "delivered"
    assert [e.name for e in events if e.name == "judge"] == ["judge", "judge"]


def test_honest_teachers_are_accepted_and_the_run_is_unchanged_by_the_checks():
    student, own, teachers = _scene()
    budget = Budget(max_questions=2000, max_per_class=5, max_total=200)
    on = ContinualLearner(student, "lookalike", budget, CFG, own_views=own).run(teachers)
    off = ContinualLearner(student, "lookalike", budget, CFG, own_views=own,
                           trust=TrustConfig(enabled=False)).run(teachers)
    assert [r.verdict["verdict"] for r in on] == ["accept", "accept"]
    assert [r.evaluation for r in on] == [r.evaluation for r in off]
    assert [r.losses for r in on] == [r.losses for r in off]


def test_judge_evidence_thresholds_and_down_weight():
    rng = np.random.default_rng(1)
    x, c = _views(range(0, 4), 20, rng)
    own = (x, c)
    honest = SampleSet(x, np.eye(N, dtype=np.float32)[c], c, np.zeros(len(c), np.uint8), "probs", N)
    v = judge(honest, card_classes=range(4), own_views=own, previous=None, known=(), k=K)
    assert v.verdict == "accept" and v.weight == 1.0 and v.evidence["claims"]["outside"] == 0.0
    # labels outside the card's claim: mostly → refused; a few → dropped, and the rest learned
    v = judge(honest, card_classes=range(1), own_views=own, previous=None, known=(), k=K)
    assert v.verdict == "refuse" and "card does not claim" in v.reason and v.keep is None
    stray = dataclasses.replace(honest, cls=np.where(np.arange(len(c)) < 5, 30, c))
    v = judge(stray, card_classes=range(4), own_views=own, previous=None, known=(), k=K)
    assert v.verdict == "accept" and v.evidence["claims"]["dropped"] == 5 and "dropped" in v.reason
    assert v.keep.tolist() == (np.arange(len(c)) >= 5).tolist()
    v = judge(honest, card_classes=range(3), own_views=own, previous=None, known=(), k=K)
    assert (v.verdict, v.weight, int(v.keep.sum())) == ("down-weight", 0.75, 60)
    # a third of the labels off the questions' ranked places: down-weighted, not refused
    bad = c.copy()
    idx = np.arange(0, len(c), 3)
    bad[idx] = (c[idx] + 20) % N
    part = dataclasses.replace(honest, cls=bad)
    v = judge(part, card_classes=None, own_views=own, previous=None, known=(), k=K)
    rel = v.evidence["consistency"]["reliability"]
    assert v.verdict == "down-weight" and v.weight == pytest.approx(rel) and 0.5 <= rel < 0.9
    assert judge(part, card_classes=None, own_views=own, previous=None, known=(), k=K,
                 config=TrustConfig(enabled=False)).verdict == "accept"
    with pytest.raises(ConfigError, match="refuse_below"):
        TrustConfig(refuse_below=0.9, full_above=0.5)
    with pytest.raises(ConfigError, match="trust setting"):
        TrustConfig.from_dict({"claim_max": 0.1})


def test_a_down_weighted_teacher_counts_for_less_in_the_loss():
    from owdl_mesh.learning.kd import ORIGIN_TEACHER, PseudoDataset

    rng = np.random.default_rng(2)
    x, c = _views(range(3), 5, rng)
    s = SampleSet(x, np.eye(N, dtype=np.float32)[c], c, np.zeros(len(c), np.uint8), "probs", N)
    a = PseudoDataset.from_samples(s, 2.0, ORIGIN_TEACHER, 0.5)
    b = PseudoDataset.from_samples(s, 2.0, ORIGIN_TEACHER)
    both = PseudoDataset.concat([a, b])
    assert b.weight is None and both.weight.tolist() == [0.5] * len(c) + [1.0] * len(c)
    assert both.take(np.array([0, len(c)])).weight.tolist() == [0.5, 1.0]


@pytest.mark.parametrize("mode", ["shuffle", "noise", "poison", "partial", "adaptive"])
def test_lying_localizers_are_deterministic_and_lie_as_documented(mode):
    rng = np.random.default_rng(3)
    honest, _ = _model(range(12, 18), 2, rng)
    liar = LyingLocalizer(honest, mode, classes=range(12, 18), targets=range(0, 6),
                          honest_on=range(0, 6), seed=4)
    x, c = _views(range(12, 18), 20, rng)
    a, b = liar.answer(x, "probs"), liar.answer(x, "probs")
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a.sum(axis=1), 1.0, rtol=1e-5)
    assert liar.answer(x, "label").shape == (len(c),) and liar.answer(x, "ranks").shape[1] == 10
    truth = honest.answer(x, "label")
    lied = liar.answer(x, "label")
    share = float((lied != truth).mean())
    if mode == "partial":
        assert 0.05 < share < 0.4
    elif mode == "adaptive":  # honest on questions whose first place is a protected one
        xo, _ = _views(range(0, 6), 5, rng)
        np.testing.assert_array_equal(liar.answer(xo, "label"), honest.answer(xo, "label"))
        assert share > 0.9
    else:
        assert share > 0.8
    if mode in ("poison", "adaptive"):
        assert set(lied.tolist()) <= set(range(0, 6))
    with pytest.raises(ConfigError, match="lie mode"):
        LyingLocalizer(honest, "fib")
    with pytest.raises(ConfigError, match="needs the teacher's classes"):
        LyingLocalizer(honest, "poison")


# -- feature-space identity ----------------------------------------------------------------
def _gcn_state(seed):
    import torch

    from owdl_mesh.perception.gcn import GCN

    torch.manual_seed(seed)
    g = GCN(n_classes=16, width=8, layers=2)
    return g.hparams(), g.state_dict()


GRID = {"x_min": 0.0, "y_min": 0.0, "x_max": 40.0, "y_max": 40.0, "rows": 4, "cols": 4}


def test_the_digest_changes_with_every_part_of_the_feature_space_and_nothing_else():
    hp, state = _gcn_state(0)
    base = feature_space_digest(gcn_hparams=hp, gcn_state=state, grid=GRID, k=5)
    assert base.startswith("fs1-") and len(base) == 36
    assert base == feature_space_digest(gcn_hparams=hp, gcn_state=dict(reversed(state.items())),
                                        grid=GRID, k=5)  # name order, not dict order
    hp1, state1 = _gcn_state(1)
    one_weight = {k: v.clone() for k, v in state.items()}
    first = next(iter(one_weight))
    one_weight[first].view(-1)[0] += 1e-6
    others = {
        feature_space_digest(gcn_hparams=hp1, gcn_state=state1, grid=GRID, k=5),  # other GCN
        feature_space_digest(gcn_hparams=hp, gcn_state=one_weight, grid=GRID, k=5),  # one weight
        feature_space_digest(gcn_hparams=hp, gcn_state=state, grid=GRID, k=4),  # another k
        feature_space_digest(gcn_hparams=hp, gcn_state=state, grid={**GRID, "x_max": 41.0}, k=5),
        feature_space_digest(gcn_hparams={**hp, "self_loops": True}, gcn_state=state, grid=GRID, k=5),
    }
    assert len(others) == 5 and base not in others


def test_cards_carry_the_digest_and_keep_older_digests_without_one():
    m = MLPLocalizer(N, N, 16, seed=0)
    caps = Budget(max_questions=10, max_per_class=1, max_total=10)
    plain = Card.for_model("t", TeacherModel(m), caps)
    assert plain.feature_space is None and "feature_space" not in plain.to_dict()
    m.meta = dataclasses.replace(m.meta, feature_space="fs1-" + "cd" * 16)
    card = Card.for_model("t", TeacherModel(m), caps)
    assert card.to_dict()["feature_space"] == "fs1-" + "cd" * 16
    assert Card.from_dict(card.to_dict()) == card and card.digest() != plain.digest()
    with pytest.raises(ConfigError, match="feature_space must be a digest"):
        Card.from_dict({**card.to_dict(), "feature_space": "\x1b]52;c;AAAA\x07"})


def test_a_teacher_of_another_feature_space_is_refused_before_any_question(tmp_path):
    student, own, teachers = _scene()
    t = teachers[0]
    t.service.card = dataclasses.replace(t.service.card, feature_space="fs1-" + "ef" * 16)
    with Ledger(tmp_path / "s.db") as led:
        learner = ContinualLearner(student, "lookalike", Budget(max_questions=2000, max_per_class=5,
                                                                max_total=200),
                                   CFG, own_views=own, ledger=led)
        (rep,) = learner.run([t])
        rows = led.entries()
    assert not rep.ok and rep.error_code == "trust.feature_space" and rep.questions_used == 0
    assert "fs1-" + "ef" * 16 in rep.error_message and "fs1-" + "ab" * 16 in rep.error_message
    assert [(e.outcome, e.error_code, e.feature_space) for e in rows] == [
        ("error", "trust.feature_space", "fs1-" + "ef" * 16)]
    # no request ever reached the teacher
    assert t.service.ledger is None or not t.service.ledger.entries()


# -- re-judging ----------------------------------------------------------------------------
def test_rejudging_undoes_a_teacher_and_relearns_later_stages_without_buying(tmp_path):
    from owdl_mesh.errors import LearningError
    from owdl_mesh.learning.kept import kept_stages
    from owdl_mesh.learning.rejudge import rejudge

    rng = np.random.default_rng(5)
    student, own = _model(range(0, 6), 0, rng)
    caps = Budget(max_questions=3000, max_per_class=5, max_total=200)
    t_led = [Ledger(tmp_path / f"t{i}.db") for i in (1, 2, 3)]
    teachers = [LocalTeacher(f"t{i}", TeacherModel(_model(range(6 * i, 6 * i + 6), i, rng)[0]), caps,
                             k=K, classes=range(6 * i, 6 * i + 6), ledger=t_led[i - 1])
                for i in (1, 2, 3)]
    budget = Budget(max_questions=2000, max_per_class=5, max_total=200)
    ckpt = tmp_path / "ckpt"
    with Ledger(tmp_path / "s.db") as led:
        for t in teachers:
            t.student_ledger = led
        learner = ContinualLearner(student, "lookalike", budget, CFG, own_views=own, ledger=led,
                                   checkpoint_dir=ckpt)
        assert all(r.ok for r in learner.run(teachers))
        assert set(range(12, 18)) & set(learner.student.meta.classes)
        bought3 = learner.reports[-1].bought
        rows_before = [len(t.entries()) for t in t_led]
        again = ContinualLearner(student, "lookalike", budget, CFG, own_views=own, ledger=led,
                                 checkpoint_dir=ckpt)
        (r3,) = rejudge(again, "t2", ckpt, stage0=student, reason="its owner reported it broken")
        judged = {e.teacher_id: e for e in led.states("student").values()}
    assert [len(t.entries()) for t in t_led] == rows_before  # nothing asked, nothing bought
    assert r3.ok and r3.teacher == "t3" and r3.stage == 3 and r3.bought == bought3
    m = again.student.meta
    assert not set(range(12, 18)) & set(m.classes) and set(range(18, 24)) & set(m.classes)
    assert set(range(6, 12)) & set(m.classes)  # stage 1 is kept
    assert [s.rsplit(":", 1)[-1] for s in m.lineage if s.startswith("stage")] == [
        "accept", "refuse", "accept"]
    assert judged["t2"].verdict == "refuse" and judged["t2"].evidence["rejudged"] is True
    assert judged["t2"].evidence["reason"] == "its owner reported it broken"
    assert judged["t3"].verdict == "accept"
    for t in t_led:
        t.close()
    # a kept stage whose samples were altered is never learned again
    (ckpt / "stage-3.samples.owdl").write_bytes(b"\x00" + (ckpt / "stage-3.samples.owdl").read_bytes()[1:])
    with pytest.raises(LearningError, match="do not match the recorded sha256"):
        kept_stages(ckpt)
    with pytest.raises(LearningError, match="no kept stage of teacher 'nobody'"):
        rejudge(again, "nobody", tmp_path / "empty", stage0=student, reason="x")
