"""The any-teacher confidence questioner on small known teachers (probs, ranks, label)."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import qkit
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import khot_from_ranking, random_rr
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner

KINDS = ("probs", "ranks", "label")


def aligned_teacher(seed: int, kind: str | None = None, rare_scale: float = 1.0) -> PrototypeLocalizer:
    """10 classes whose prototypes are k-hot RRF vectors with their own class at rank 1.

    That is what a real RRF feature of a place looks like (the embedding puts the place's
    own class first). ``rare_scale > 1`` pushes the last three prototypes away from every
    k-hot question, making those classes rare under random questions.
    """
    classes = np.arange(10) * 9 + seed % 9
    rng = np.random.default_rng(seed)
    r = qkit.promote(qkit.question_rankings(random_rr(rng, 10, 100, 10), 10), classes)
    protos = khot_from_ranking(r, 100)
    protos[7:] *= rare_scale
    kinds = frozenset(KINDS) if kind is None else frozenset({kind})
    return PrototypeLocalizer(protos, classes, 100, temperature=0.5, kinds=kinds)


def transfer(name, loc, kind, *, T=2, Tq=1000, seed=0, params=None, **budget):
    b = Budget(max_questions=Tq, max_per_class=T, kind=kind, **budget)
    r = InProcessRunner().run(load_questioner(name), TeacherModel(loc), b, seed=seed, params=params)
    assert r.ok, r.error_message
    return r


def true_confidence(seed, samples):
    """Mean teacher P(top-1 | x) of the selected questions, read from the full teacher."""
    return float(aligned_teacher(seed).probs(samples.x).max(axis=1).mean())


def test_metadata_passes_the_static_check():
    prog = load_questioner("confidence")
    assert prog.name == "confidence" and prog.accepts == KINDS and not prog.uses_replay
    assert set(prog.params) == {"probe_frac", "shortlist", "probes", "max_probes", "moves",
                                "consistency", "swap_prob", "tail_from", "max_shared"}


@pytest.mark.parametrize("kind", KINDS)
def test_runs_on_every_kind_within_the_budget(kind):
    loc = aligned_teacher(1, kind)
    r = transfer("confidence", loc, kind, T=3, Tq=600)
    s = r.samples
    assert r.questions_used <= 600
    assert max(s.per_class_counts().values()) <= 3
    assert set(s.per_class_counts()) <= set(loc.classes.tolist())
    assert len(s.per_class_counts()) >= 9
    assert (s.source == 0).all()


@pytest.mark.parametrize("kind", KINDS)
def test_selects_more_confident_samples_than_rr_from_any_kind(kind):
    # the stability of rank/label answers must find what entropy would: confident samples
    gains = []
    for seed in range(8):
        loc = aligned_teacher(seed, kind)
        conf = transfer("confidence", loc, kind, seed=seed).samples
        rr = transfer("rr", loc, kind, seed=seed).samples
        gains.append(true_confidence(seed, conf) - true_confidence(seed, rr))
    # probs sees the confidence directly; ranks/label estimate it from a few probes each
    assert np.mean(gains) > (0.2 if kind == "probs" else 0.02), gains
    assert sum(g > 0 for g in gains) >= 6, gains


def test_probes_are_spent_from_the_question_budget():
    loc = aligned_teacher(2, "label")
    r = transfer("confidence", loc, "label", Tq=400, params={"probe_frac": 0.5})
    assert 200 < r.questions_used <= 400  # base questions alone would be 200


def test_a_tiny_budget_still_returns_a_valid_selection():
    loc = aligned_teacher(3, "ranks")
    for tq in (1, 2, 7):
        r = transfer("confidence", loc, "ranks", Tq=tq)
        assert r.questions_used <= tq and len(r.samples) >= 1


def test_a_binding_total_cap_takes_classes_in_turns():
    loc = aligned_teacher(4, "label")
    r = transfer("confidence", loc, "label", T=5, max_total=10)
    counts = r.samples.per_class_counts()
    assert len(r.samples) == 10 and max(counts.values()) <= 2


def test_same_seed_same_selection():
    loc = aligned_teacher(5, "ranks")
    a = transfer("confidence", loc, "ranks", seed=7).samples
    b = transfer("confidence", loc, "ranks", seed=7).samples
    np.testing.assert_array_equal(a.x, b.x)


def test_consistency_measures_agreement_of_answer_and_question():
    x = khot_from_ranking(np.array([[3, 1, 2]]), 5)
    assert qkit.consistency(x, np.array([3]), "label")[0] == 1.0
    assert qkit.consistency(x, np.array([2]), "label")[0] == pytest.approx(1 / 3)
    assert qkit.consistency(x, np.array([4]), "label")[0] == 0.0
    assert qkit.consistency(x, np.array([[3, 1, 2]]), "ranks")[0] == pytest.approx(1.0)
    assert qkit.consistency(x, np.array([[4, 0, 3]]), "ranks")[0] == pytest.approx((1 / 3) / (1 + 1 / 4 + 1 / 9))
    p = np.array([[0, 0, 0, 0.5, 0.5]])
    assert qkit.consistency(x, p, "probs")[0] == pytest.approx(0.5)
