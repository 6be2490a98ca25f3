"""The history-adaptive questioner on small known teachers (probs, ranks, label)."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import qkit
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel
from owdl_mesh.transfer.runner import TeacherHandle

from test_confidence import KINDS, aligned_teacher, transfer, true_confidence


def test_metadata_passes_the_static_check():
    prog = load_questioner("adaptive")
    assert prog.name == "adaptive" and prog.accepts == KINDS and not prog.uses_replay


@pytest.mark.parametrize("kind", KINDS)
def test_runs_on_every_kind_and_spends_exactly_the_budget(kind):
    loc = aligned_teacher(1, kind)
    r = transfer("adaptive", loc, kind, T=3, Tq=700)
    counts = r.samples.per_class_counts()
    assert r.questions_used == 700
    assert max(counts.values()) <= 3 and set(counts) <= set(loc.classes.tolist())


@pytest.mark.parametrize("kind", KINDS)
def test_finds_rare_classes_that_random_questions_miss(kind):
    found_adaptive, found_rr = [], []
    for seed in range(5):
        loc = aligned_teacher(seed, kind, rare_scale=1.75)
        found_adaptive.append(len(transfer("adaptive", loc, kind, Tq=300, seed=seed).samples.per_class_counts()))
        found_rr.append(len(transfer("rr", loc, kind, Tq=300, seed=seed).samples.per_class_counts()))
    assert all(a >= r for a, r in zip(found_adaptive, found_rr)), (found_adaptive, found_rr)
    assert sum(found_adaptive) >= sum(found_rr) + 2, (found_adaptive, found_rr)


def test_improves_elites_beyond_the_lowest_entropy_of_random_questions():
    # same T′: refinement by local moves must beat picking the best of random questions
    gaps = []
    for seed in range(4):
        loc = aligned_teacher(seed, "probs")
        # diversity off: this measures the elites the refinement reaches, not the T-th pick
        ad = transfer("adaptive", loc, "probs", Tq=1000, seed=seed, params={"max_shared": 10}).samples
        en = transfer("entropy", loc, "probs", Tq=1000, seed=seed).samples
        gaps.append(qkit.entropy(ad.y).mean() - qkit.entropy(en.y).mean())
    assert max(gaps) < 0 and np.mean(gaps) < -0.05, gaps


@pytest.mark.parametrize("kind", ["ranks", "label"])
def test_stability_picks_more_confident_samples_than_rr(kind):
    gains = [true_confidence(s, transfer("adaptive", aligned_teacher(s, kind), kind, seed=s).samples)
             - true_confidence(s, transfer("rr", aligned_teacher(s, kind), kind, seed=s).samples)
             for s in range(6)]
    assert np.mean(gains) > 0.02, gains


def test_later_questions_are_steered_by_the_history():
    # after the random start the questions concentrate on the teacher's classes: most put
    # a class the teacher answers at rank 1, where random questions do so one time in ten
    loc = aligned_teacher(2, "ranks")
    prog = load_questioner("adaptive")
    rec = QuestionRecord(TeacherModel(loc), Budget(max_questions=1000, max_per_class=2, kind="ranks"))
    ns: dict = {}
    # The shipped adaptive questioner, run in-process on purpose: this tests its logic, not the sandbox.
    exec(compile(prog.source, prog.origin, "exec"), ns)  # noqa: S102
    ns["run"](TeacherHandle(rec, prog.resolve_params({"seed_frac": 0.0}), 10), np.random.default_rng(0))
    x, _ = rec.history()
    head = qkit.question_rankings(x, 10)[:, 0]
    taught = np.isin(head, loc.classes)
    assert taught[:400].mean() < 0.2          # the random start
    assert taught[400:].mean() > 0.5          # the rounds read the history


def test_max_total_takes_classes_in_turns():
    r = transfer("adaptive", aligned_teacher(3, "label"), "label", T=5, max_total=10)
    assert len(r.samples) == 10 and max(r.samples.per_class_counts().values()) <= 2


@pytest.mark.parametrize("tq", [1, 2, 5, 13])
def test_tiny_budgets(tq):
    r = transfer("adaptive", aligned_teacher(4, "probs"), "probs", Tq=tq)
    assert r.questions_used == tq and len(r.samples) >= 1


def test_kept_samples_of_a_class_are_different_questions():
    # default max_shared = 1: the T samples of a class share at most one class where the
    # history allows, instead of an elite and its near-identical refined child
    s = transfer("adaptive", aligned_teacher(6, "probs"), "probs", T=2, Tq=1000).samples
    r = qkit.question_rankings(s.x, 10)
    shared = []
    for c in np.unique(s.cls):
        a, b = r[s.cls == c][:2] if (s.cls == c).sum() >= 2 else (None, None)
        if a is not None:
            shared.append(len(set(a.tolist()) & set(b.tolist())))
    assert shared and max(shared) <= 1, shared
    tight = transfer("adaptive", aligned_teacher(6, "probs"), "probs", T=2, Tq=1000,
                     params={"max_shared": 10}).samples
    rt = qkit.question_rankings(tight.x, 10)
    overlap = [len(set(rt[tight.cls == c][0].tolist()) & set(rt[tight.cls == c][1].tolist()))
               for c in np.unique(tight.cls) if (tight.cls == c).sum() >= 2]
    assert np.mean(overlap) > 3, overlap  # without the rule, elites and children pair up
