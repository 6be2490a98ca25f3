"""The teacher's stored training samples (the paper's ``replay`` scheme; not data-free).

Reads up to T real samples per class (``max_per_class``, capped by the granted
``max_replay_per_class``) from the teacher's replay buffer, for every class id, and
returns them all; the answers in the reply are the teacher's own answers to those views,
the class each stands for is its true class. Asks no questions. A benchmark of what real
data would give, not a data-free scheme.

Accepts any answer kind; needs a teacher with replay. When ``max_total`` binds, classes
give up samples in turns.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "replay"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = True
PARAMS = {}  # type: ignore[var-annotated]  # the static check reads only a plain assignment


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Read up to T stored samples of every class and return their ids (at most
    ``max_total``, classes taking turns); no question is asked."""
    b = teacher.budget
    per = min(b.max_per_class, b.max_replay_per_class)
    got_ids: list[int] = []
    got_cls: list[int] = []
    for c in range(teacher.n_classes):
        got, _, _ = teacher.replay(c, per)
        got_ids.extend(int(i) for i in got)
        got_cls.extend([c] * len(got))
    ids = np.asarray(got_ids, dtype=np.int64)
    if ids.size > b.max_total:
        cls = np.asarray(got_cls, dtype=np.int64)
        ids = ids[qkit.round_robin(cls, np.arange(ids.size), b.max_total)]
    return {"replay": ids.tolist()}
