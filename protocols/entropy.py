"""Lowest-entropy reciprocal-rank questions (the paper's ``entropy`` scheme).

Asks T′ ≫ T random k-hot RRF candidates (``candidates``, default all of the granted
``max_questions``), reads the teacher's probability map P(c|x) for each, and keeps, per
predicted class ``argmax_c P(c|x)``, the T candidates (``max_per_class``) with the lowest
entropy

    E(x) = -Σ_c P(c|x) log P(c|x)

i.e. the questions the teacher is most confident about. Popular classes (those most
random questions fall into) are undersampled twice: each class keeps at most T of its
candidates however many it attracted, and when ``max_total`` binds the classes give up
their samples in turns (every class's best before any class's second), so a popular class
never crowds a rare one out. Rare classes keep all they got (the student's balancing
oversamples them later).

Needs ``probs`` answers (entropy is undefined on a ranking or a label).

Budget use: exactly ``candidates`` questions, in batches of ``batch`` rows.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "entropy"
ACCEPTS = ("probs",)
USES_REPLAY = False
PARAMS = {"candidates": 0, "batch": 4096}


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Ask the random k-hot RRF candidates and keep, per predicted class, the T of lowest
    entropy (at most ``max_total`` in all): the ids of the kept questions."""
    b = teacher.budget
    p = qkit.ask_in_batches(teacher, lambda m: qkit.random_rr(rng, m, teacher.n_inputs, teacher.k),
                            n=teacher.params["candidates"], batch=teacher.params["batch"])
    cls, ent = qkit.top1(p, "probs"), qkit.entropy(p)
    ids = qkit.best_per_class(cls, ent, b.max_per_class, lowest=True)
    if ids.size > b.max_total:
        ids = ids[qkit.round_robin(cls[ids], ent[ids], b.max_total)]
    return {"history": ids.tolist()}
