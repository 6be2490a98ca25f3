"""Random reciprocal-rank questions (the paper's ``rr`` scheme).

Asks ``candidates`` random k-hot RRF questions (default: all of T′, the granted
``max_questions``) and keeps, for every class the teacher predicts, the first T answers
(``max_per_class``) — no scoring. Works with any teacher: it needs only the top-1 class,
so it accepts ``probs``, ``ranks`` and ``label`` answers alike.

Parameters (``PARAMS``): ``candidates`` — questions to ask, 0 = the whole of T′.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "rr"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"candidates": 0}


def run(teacher, rng):
    b = teacher.budget
    n = teacher.params["candidates"] or teacher.questions_left
    n = min(n, teacher.questions_left)
    x = qkit.random_rr(rng, n, teacher.n_inputs, teacher.k)
    y = teacher.ask(x)
    cls = qkit.top1(y, teacher.kind)
    ids = qkit.best_per_class(cls, np.arange(n), b.max_per_class, lowest=True)
    if ids.size > b.max_total:
        ids = np.sort(rng.choice(ids, size=b.max_total, replace=False))
    return {"history": ids.tolist()}
