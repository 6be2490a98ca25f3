"""Tail-redrawn copies of the bought questions (owdl_mesh.learning.augment)."""

from __future__ import annotations

import numpy as np

from owdl_mesh.learning.augment import perturbed_copies
from owdl_mesh.learning.kd import ORIGIN_TEACHER, PseudoDataset
from owdl_mesh.perception.rrf import khot_from_ranking

C = 20


def _bought(rankings, cls, weight=None):
    x = khot_from_ranking(np.asarray(rankings), C)
    n = x.shape[0]
    soft = np.zeros((n, C), np.float32)
    soft[np.arange(n), cls] = 1.0
    return PseudoDataset(x, np.asarray(cls), soft, np.ones(n, bool),
                         np.full(n, ORIGIN_TEACHER, np.uint8), weight)


def test_copies_fill_each_class_and_keep_the_answer_and_the_head_of_the_question():
    r = [[4, 7, 1, 2, 3, 5, 6, 8, 9, 10], [11, 12, 13, 14, 15, 16, 17, 18, 19, 0]]
    data = _bought(r, [7, 11], weight=np.array([0.5, 1.0], np.float32))
    out = perturbed_copies(data, 6, np.random.default_rng(0))
    assert out.per_class_counts() == {7: 5, 11: 5}
    ranks = np.argsort(-out.x, axis=1)[:, :10]
    np.testing.assert_array_equal(khot_from_ranking(ranks, C), out.x)  # still k-hot RRF
    for row, c, soft, w in zip(ranks, out.cls, out.soft, out.weight):
        assert len(set(row.tolist())) == 10  # no place twice
        src = 0 if c == 7 else 1
        head = r[src].index(c) + 1
        assert row[:head].tolist() == r[src][:head]  # the answered place and above stay
        assert soft.argmax() == c and w == data.weight[src]
    assert (out.origin == ORIGIN_TEACHER).all()
    # the tails were redrawn somewhere
    assert any(row[2:].tolist() != r[0][2:] for row, c in zip(ranks, out.cls) if c == 7)


def test_redraws_follow_the_affinity_and_are_deterministic():
    r = [[3, 1, 2, 4, 5, 6, 7, 8, 9, 10]]
    aff = np.zeros((C, C))
    aff[3, 19] = 1.0  # the only look-alike of place 3
    data = _bought(r, [3])
    out = perturbed_copies(data, 40, np.random.default_rng(1), affinity=aff, redraw=1.0)
    ranks = np.argsort(-out.x, axis=1)[:, :10]
    assert (ranks[:, 0] == 3).all()
    assert (ranks[:, 1:] == 19).sum(axis=1).tolist() == [1] * len(out)  # 19 once, rest uniform
    again = perturbed_copies(data, 40, np.random.default_rng(1), affinity=aff, redraw=1.0)
    np.testing.assert_array_equal(out.x, again.x)


def test_nothing_to_copy():
    r = [[3, 1, 2, 4, 5, 6, 7, 8, 9, 10]]
    data = _bought(r, [3])
    rng = np.random.default_rng(0)
    assert len(perturbed_copies(data, 1, rng)) == 0  # the class is full already
    assert len(perturbed_copies(data, 0, rng)) == 0
    unranked = _bought(r, [0])  # the answered place is not in the question
    assert len(perturbed_copies(unranked, 5, rng)) == 0
    blend = PseudoDataset(0.5 * data.x + 0.01, data.cls, data.soft, data.has_soft, data.origin)
    assert len(perturbed_copies(blend, 5, rng)) == 0  # not a k-hot RRF question
    # redraw 0: exact copies of the question
    same = perturbed_copies(data, 4, rng, redraw=0.0)
    np.testing.assert_array_equal(same.x, np.repeat(data.x, 3, axis=0))
