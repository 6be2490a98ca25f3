"""Random reciprocal-rank questions (the paper's ``rr`` scheme).

Asks ``candidates`` random k-hot RRF questions (default: all of T′, the granted
``max_questions``; ``k`` is the teacher's) and keeps, for every class the teacher
predicts, the first T answers (``max_per_class``) — no scoring. Needs only the top-1
class, so it accepts ``probs``, ``ranks`` and ``label`` answers alike.

Budget use: exactly ``candidates`` questions (asked in batches of ``batch`` rows); at most
T per predicted class and ``max_total`` samples (classes taken in turns when it binds).

Parameters (``PARAMS``): ``candidates`` — questions to ask, 0 = the whole of T′;
``batch`` — rows per ``ask``.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "rr"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"candidates": 0, "batch": 4096}


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Ask the random k-hot RRF questions and keep the first T answers per predicted class
    (at most ``max_total`` in all, classes taking turns): the ids of the kept questions."""
    b = teacher.budget
    y = qkit.ask_in_batches(teacher, lambda m: qkit.random_rr(rng, m, teacher.n_inputs, teacher.k),
                            n=teacher.params["candidates"], batch=teacher.params["batch"])
    cls = qkit.top1(y, teacher.kind)
    order = np.arange(cls.size)
    ids = qkit.best_per_class(cls, order, b.max_per_class, lowest=True)
    if ids.size > b.max_total:
        ids = ids[qkit.round_robin(cls[ids], order[ids], b.max_total)]
    return {"history": ids.tolist()}
