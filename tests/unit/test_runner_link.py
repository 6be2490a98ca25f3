"""The teacher link: cards, kind negotiation, clamping and refusals as results."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh.errors import ConfigError, KindUnavailable
from owdl_mesh.localizers import LabelOnlyLocalizer, PrototypeLocalizer, ReplayBuffer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card, TeacherLink, choose_questioner, pick_kind
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import TeacherModel

CLASSES = np.arange(5, 9)


def _teacher(caps=None, replay=True, loc=None):
    loc = loc or PrototypeLocalizer.random(CLASSES, seed=2)
    rb = ReplayBuffer.from_samples(random_rr(np.random.default_rng(0), 40), np.repeat(CLASSES, 10), 3) \
        if replay else None
    return LocalTeacher("t1", TeacherModel(loc, rb),
                        caps or Budget(max_questions=500, max_per_class=5, max_total=100, max_replay_per_class=3),
                        classes=CLASSES)


def test_card_describes_the_model_and_round_trips():
    t = _teacher()
    assert isinstance(t, TeacherLink)
    card = t.card()
    assert card.kinds == ("probs", "ranks", "label") and card.replay and card.classes == (5, 6, 7, 8)
    assert card.n_inputs == 100 and card.n_classes == 100 and "plain" in card.codecs
    assert Card.from_dict(card.to_dict()) == card
    d = card.to_dict()
    d["surprise"] = 1  # a later teacher may publish more: ignored, not refused (protocol.md §4.1)
    assert Card.from_dict(d) == card
    with pytest.raises(ConfigError, match="missing"):
        Card.from_dict({"robot_id": "x"})


def test_pick_kind_takes_the_best_kind_both_sides_support():
    rich, poor = _teacher().card(), _teacher(loc=LabelOnlyLocalizer(PrototypeLocalizer.random(CLASSES))).card()
    assert pick_kind(rich, load_questioner("rr")) == "probs"
    assert pick_kind(poor, load_questioner("rr")) == "label"
    with pytest.raises(KindUnavailable, match="entropy"):
        pick_kind(poor, load_questioner("entropy"))
    prog, kind = choose_questioner(poor, [load_questioner("entropy"), load_questioner("rr")])
    assert (prog.name, kind) == ("rr", "label")
    no_replay = _teacher(replay=False).card()
    with pytest.raises(KindUnavailable, match="replay"):
        pick_kind(no_replay, load_questioner("mixup"))


def test_requests_are_clamped_to_the_caps():
    r = _teacher().transfer(load_questioner("rr"), Budget(max_questions=10_000, max_per_class=50, max_total=1000))
    assert r.ok
    assert (r.budget.max_questions, r.budget.max_per_class, r.budget.max_total) == (500, 5, 100)
    assert r.questions_used == 500 and max(r.samples.per_class_counts().values()) == 5


def test_refusals_come_back_as_results_with_stable_codes():
    t = _teacher(loc=LabelOnlyLocalizer(PrototypeLocalizer.random(CLASSES)))
    r = t.transfer(load_questioner("rr"), Budget(kind="probs"))
    assert not r.ok and r.error_code == "questioner.kind" and r.questions_used == 0
    r = _teacher().transfer(load_questioner("rr"), Budget(kind="probs"), codec="nope")
    assert not r.ok and r.error_code == "budget.refused" and "codec" in r.error_message
    no_replay_caps = Budget(max_questions=100, max_replay_per_class=0)
    r = _teacher(caps=no_replay_caps).transfer(load_questioner("replay"), Budget(max_replay_per_class=2))
    assert not r.ok and r.error_code in ("budget.refused", "questioner.kind")


def test_a_card_carries_lineage_only_for_a_teacher_that_was_a_student():
    plain = _teacher().card()
    assert plain.lineage is None and "lineage" not in plain.to_dict()  # v1 cards unchanged
    learned = Card(**{**{f: getattr(plain, f) for f in ("robot_id", "kinds", "caps", "replay",
                                                        "n_inputs", "n_classes")},
                      "lineage": ["supervised", "stage1:rr@t1"]})
    d = learned.to_dict()
    assert d["lineage"] == ["supervised", "stage1:rr@t1"] and Card.from_dict(d) == learned
    assert learned.digest() != plain.digest()
    with pytest.raises(ConfigError, match="lineage"):
        Card.from_dict({**d, "lineage": "supervised"})
