"""The host's record: every question charged, every reply built from the record and capped."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh.errors import BudgetExceeded, DataError, KindUnavailable, SelectionError
from owdl_mesh.localizers import PrototypeLocalizer, ReplayBuffer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel

LOC = PrototypeLocalizer.random(np.arange(4), seed=0)
X = random_rr(np.random.default_rng(1), 12)


def _record(**kw):
    rb = ReplayBuffer.from_samples(X, LOC.answer(X, "label"), 2)
    return QuestionRecord(TeacherModel(LOC, rb), Budget(**{"max_questions": 10, "max_per_class": 2,
                                                           "max_total": 5, "max_replay_per_class": 1, **kw}))


def test_questions_are_charged_per_row_and_capped():
    r = _record()
    r.ask(X[:6])
    assert r.questions_used == 6 and r.questions_left == 4
    with pytest.raises(BudgetExceeded, match="exceed max_questions=10"):
        r.ask(X[:5])
    with pytest.raises(DataError):
        r.ask(np.full((1, 100), np.nan))
    with pytest.raises(DataError):
        r.ask(np.zeros((1, 99)))


def test_reply_is_built_from_the_record_and_enforces_caps():
    r = _record()
    y = r.ask(X[:8])
    labels = y.argmax(1)
    c0 = np.flatnonzero(labels == labels[0])
    ok = r.build_reply({"history": c0[:2].tolist()})
    np.testing.assert_array_equal(ok.y, y[c0[:2]])
    assert (ok.cls == labels[0]).all()
    if len(c0) > 2:
        with pytest.raises(SelectionError, match="max_per_class=2"):
            r.build_reply({"history": c0[:3].tolist()})
    with pytest.raises(SelectionError, match="unknown ids"):
        r.build_reply({"history": [99]})
    with pytest.raises(SelectionError, match="repeats"):
        r.build_reply({"history": [0, 0]})
    with pytest.raises(SelectionError, match="keys"):
        r.build_reply({"samples": [0]})


def test_replay_reads_are_capped_and_must_precede_selection():
    r = _record()
    with pytest.raises(SelectionError, match="never read"):
        r.build_reply({"replay": [0]})
    ids, x, _ = r.replay(int(r.teacher.replay.classes[0]), 5)
    assert len(ids) == 1  # max_replay_per_class
    s = r.build_reply({"replay": ids.tolist()})
    assert (s.source == 1).all()


def test_kind_not_offered_is_refused():
    from owdl_mesh.localizers import LabelOnlyLocalizer

    with pytest.raises(KindUnavailable):
        QuestionRecord(TeacherModel(LabelOnlyLocalizer(LOC)), Budget(kind="probs"))


@pytest.mark.parametrize("raw,shown", [(np.array([2**64 - 1], np.uint64), "18446744073709551615"),
                                       ([2**63 + 5], "9223372036854775813"), ([-3, 1], "-3")])
def test_selection_ids_are_judged_and_printed_as_sent(raw, shown):
    """A uint64 id past int64 wrapped when cast: printed as another number (or accepted)."""
    from owdl_mesh.transfer.record import _ids

    with pytest.raises(SelectionError, match=rf"unknown ids \[{shown}\]"):
        _ids(raw, "history", 10)
