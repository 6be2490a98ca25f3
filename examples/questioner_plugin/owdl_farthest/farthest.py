"""Farthest-point questions: diverse k-hot RR questions, T per predicted class.

Asks ``candidates`` random k-hot RR vectors (default: the whole granted ``max_questions``),
then, per predicted class, keeps up to T samples chosen greedily to be far apart in the
input space (farthest-point sampling, squared Euclidean distance) so the student sees the
spread of each place rather than T near-duplicates. Works with any answer kind.
"""

import numpy as np

NAME = "farthest"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"candidates": 0, "batch": 2048}


def _rr(rng, m, n, k):
    order = np.argsort(rng.random((m, n)), axis=1)[:, :k]
    x = np.zeros((m, n), np.float32)
    rows = np.repeat(np.arange(m), k)
    x[rows, order.reshape(-1)] = np.tile(1.0 / np.arange(1, k + 1, dtype=np.float32), m)
    return x


def _top1(y, kind):
    if kind == "probs":
        return np.argmax(y, axis=1)
    if kind == "ranks":
        return y[:, 0]
    return y


def run(teacher, rng):
    """Ask the candidates, then per predicted class keep up to T far-apart questions
    (farthest-point, from the class's first): the kept question ids, at most ``max_total``."""
    b = teacher.budget
    want = teacher.params["candidates"] or teacher.questions_left
    want = min(want, teacher.questions_left)
    while want > 0:
        m = min(want, teacher.params["batch"])
        teacher.ask(_rr(rng, m, teacher.n_inputs, teacher.k))
        want -= m
    x, y = teacher.history()
    cls = _top1(y, teacher.kind)
    keep = []
    for c in np.unique(cls):
        idx = np.flatnonzero(cls == c)
        chosen = [int(idx[0])]
        d = ((x[idx] - x[idx[0]]) ** 2).sum(axis=1)
        while len(chosen) < min(b.max_per_class, idx.size):
            j = int(np.argmax(d))
            chosen.append(int(idx[j]))
            d = np.minimum(d, ((x[idx] - x[idx[j]]) ** 2).sum(axis=1))
        keep.extend(chosen)
    return {"history": keep[: b.max_total]}
