"""The five built-in schemes on a small known teacher: what they select, what they spend."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import qkit
from owdl_mesh.localizers import LabelOnlyLocalizer, PrototypeLocalizer, ReplayBuffer, RetrievalLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import pick_kind
from owdl_mesh.transfer.questioner import builtin_questioners, check_source, load_questioner
from owdl_mesh.transfer.record import TeacherModel

CLASSES = np.arange(20, 26)
CAPS = Budget(max_questions=5000, max_per_class=50, max_total=1000, max_replay_per_class=8)


def _teacher(localizer=None, replay=True, runner=None):
    loc = localizer or PrototypeLocalizer.random(CLASSES, seed=3, temperature=0.5)
    rb = None
    if replay:
        x = random_rr(np.random.default_rng(1), 300)
        rb = ReplayBuffer.from_samples(x, PrototypeLocalizer.random(CLASSES, seed=3).answer(x, "label"), 8)
    return LocalTeacher("known", TeacherModel(loc, rb), CAPS, runner=runner)


def _transfer(teacher, name, T=4, questions=600, total=1000, seed=0):
    prog = load_questioner(name)
    kind = pick_kind(teacher.card(), prog)
    b = Budget(max_questions=questions, max_per_class=T, max_total=total, kind=kind,
               max_replay_per_class=T if prog.uses_replay else 0)
    return teacher.transfer(prog, b, seed=seed)


@pytest.mark.parametrize("name", ["random", "rr", "entropy", "mixup", "replay"])
def test_builtin_files_pass_the_static_check_and_ship(name):
    path = builtin_questioners()[name]
    meta = check_source(path.read_text(), str(path))
    assert meta["name"] == name


@pytest.mark.parametrize("name", ["random", "rr", "entropy"])
def test_question_schemes_spend_all_of_t_prime_and_keep_t_per_class(name):
    r = _transfer(_teacher(), name, T=4, questions=600)
    assert r.ok, r.error_message
    assert r.questions_used == 600
    counts = r.samples.per_class_counts()
    assert set(counts) <= set(CLASSES.tolist())
    assert max(counts.values()) == 4
    assert (r.samples.source == 0).all()


def test_rr_keeps_the_first_answers_of_each_class():
    t = _teacher()
    r = _transfer(t, "rr", T=2, questions=300, seed=5)
    x = qkit.random_rr(np.random.default_rng(5), 300, 100, 10)
    cls = t.model.localizer.answer(x, "label")
    want = np.sort(np.concatenate([np.flatnonzero(cls == c)[:2] for c in np.unique(cls)]))
    np.testing.assert_array_equal(r.samples.x, x[want])


def test_entropy_keeps_the_lowest_entropy_candidates_per_class():
    t = _teacher()
    r = _transfer(t, "entropy", T=3, questions=400, seed=7)
    x = qkit.random_rr(np.random.default_rng(7), 400, 100, 10)
    p = t.model.localizer.answer(x, "probs")
    cls, ent = p.argmax(1), qkit.entropy(p)
    got = {c: sorted(qkit.entropy(r.samples.y[r.samples.cls == c]).tolist()) for c in np.unique(r.samples.cls)}
    for c, e in got.items():
        want = np.sort(ent[cls == c])[:3]
        np.testing.assert_allclose(e, want, rtol=1e-6)
    # the chosen ones are more confident than the random ones rr keeps
    rr = _transfer(t, "rr", T=3, questions=400, seed=7)
    assert qkit.entropy(r.samples.y).mean() < qkit.entropy(rr.samples.y).mean()


def test_total_cap_undersamples_popular_classes():
    r = _transfer(_teacher(), "entropy", T=50, questions=2000, total=12)
    counts = r.samples.per_class_counts()
    assert sum(counts.values()) == 12 and max(counts.values()) - min(counts.values()) <= 1


def test_mixup_puts_r_replay_samples_inside_t():
    r = _transfer(_teacher(), "mixup", T=4, questions=600)
    assert r.ok, r.error_message
    s = r.samples
    rep = s.per_class_counts()
    assert max(rep.values()) <= 4
    by_class_replay = {int(c): int(((s.cls == c) & (s.source == 1)).sum()) for c in np.unique(s.cls)}
    assert set(by_class_replay.values()) == {1}   # R = 1 replay per class ...
    assert r.questions_used == 600                # ... and entropy questions to fill T


def test_replay_asks_nothing_and_returns_real_samples():
    r = _transfer(_teacher(), "replay", T=3)
    assert r.ok, r.error_message
    assert r.questions_used == 0
    assert (r.samples.source == 1).all() and max(r.samples.per_class_counts().values()) == 3


def test_probs_schemes_refuse_a_ranks_only_teacher():
    x = random_rr(np.random.default_rng(0), 60)
    t = _teacher(RetrievalLocalizer(x, np.repeat(CLASSES, 10)))
    for name in ("entropy", "mixup"):
        prog = load_questioner(name)
        with pytest.raises(Exception) as e:
            pick_kind(t.card(), prog)
        assert getattr(e.value, "code", None) == "questioner.kind"
        r = t.transfer(prog, Budget(kind="ranks", max_replay_per_class=1))
        assert not r.ok and r.error_code == "questioner.kind" and "accept" in r.error_message
    r = _transfer(t, "rr")
    assert r.ok and r.samples.kind == "ranks"


def test_replay_schemes_refuse_a_teacher_without_replay():
    t = _teacher(replay=False)
    r = t.transfer(load_questioner("replay"), Budget(kind="label", max_replay_per_class=1))
    assert not r.ok and r.error_code == "questioner.kind" and "replay" in r.error_message


def test_label_only_teacher_serves_rr_and_random():
    t = _teacher(LabelOnlyLocalizer(PrototypeLocalizer.random(CLASSES, seed=3)))
    for name in ("rr", "random"):
        r = _transfer(t, name)
        assert r.ok and r.samples.kind == "label"


@pytest.mark.parametrize("name", ["random", "rr", "entropy", "mixup", "replay"])
def test_schemes_run_unchanged_in_the_sandbox(name):
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.transfer.runner import InProcessRunner

    prog = load_questioner(name)
    got = []
    for runner in (InProcessRunner(), SandboxRunner()):
        t = _teacher(runner=runner)
        kind = pick_kind(t.card(), prog)
        r = t.transfer(prog, Budget(max_questions=300, max_per_class=3, max_total=100, kind=kind,
                                    max_replay_per_class=3 if prog.uses_replay else 0), seed=4)
        if r.error_code == "sandbox.unavailable":
            pytest.skip(f"no sandbox on this machine: {r.error_message}")
        assert r.ok, (r.error_code, r.error_message)
        got.append(r)
    a, b = got
    assert "seccomp" in b.layers
    np.testing.assert_array_equal(a.samples.x, b.samples.x)
    np.testing.assert_array_equal(a.samples.y, b.samples.y)
    np.testing.assert_array_equal(a.samples.cls, b.samples.cls)
    assert a.questions_used == b.questions_used
