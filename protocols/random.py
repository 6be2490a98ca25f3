"""Uniform noise in the input space (the paper's ``random`` scheme — the floor).

Asks ``candidates`` questions drawn uniformly from ``[0, 1]^N`` (default: all of T′, the
granted ``max_questions``) and keeps, for every class the teacher predicts, the first T
(``max_per_class``). Such questions lie far from the k-hot RRF vectors every localizer is
trained on, so the pseudo-samples carry little of the teacher's knowledge; the paper
reports that the framework fails with them, and the experiment keeps the scheme as the
floor. Needs only the top-1 class: accepts ``probs``, ``ranks`` and ``label``.

Budget use: exactly ``candidates`` questions (asked in batches of ``batch`` rows); at most
T per predicted class and ``max_total`` samples (classes taken in turns when it binds).
"""

import numpy as np

from owdl_mesh import qkit

NAME = "random"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"candidates": 0, "batch": 4096}


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Ask the uniform-noise questions and keep the first T answers per predicted class
    (at most ``max_total`` in all, classes taking turns): the ids of the kept questions."""
    b = teacher.budget
    y = qkit.ask_in_batches(teacher, lambda m: rng.random((m, teacher.n_inputs)).astype(np.float32),
                            n=teacher.params["candidates"], batch=teacher.params["batch"])
    cls = qkit.top1(y, teacher.kind)
    order = np.arange(cls.size)
    ids = qkit.best_per_class(cls, order, b.max_per_class, lowest=True)
    if ids.size > b.max_total:
        ids = ids[qkit.round_robin(cls[ids], order[ids], b.max_total)]
    return {"history": ids.tolist()}
