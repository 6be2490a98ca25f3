"""Replay plus lowest-entropy questions (the paper's ``mixup`` scheme; not data-free).

Per class, R of the T samples (``replay_per_class``, default R = 1; capped by the granted
``max_replay_per_class``) are the teacher's real stored training samples; the other T − R
are filled with the lowest-entropy random k-hot RRF candidates predicted as that class
(as in ``entropy``). Replay samples count inside T. Classes without replay get T entropy
samples. When ``max_total`` binds, replay is kept first and the entropy samples are taken
class by class in turns.

Needs ``probs`` answers and a teacher with replay.

Budget use: ``candidates`` questions (default all of T′) in batches of ``batch`` rows,
and one ``replay(c, R)`` read per class id.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "mixup"
ACCEPTS = ("probs",)
USES_REPLAY = True
PARAMS = {"replay_per_class": 1, "candidates": 0, "batch": 4096}


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """R replay ids per class, then the lowest-entropy candidates filling each class up to
    T (at most ``max_total`` in all): the question ids and the replay ids."""
    b = teacher.budget
    r_want = min(int(teacher.params["replay_per_class"]), b.max_replay_per_class, b.max_per_class)
    replay_ids: list[int] = []
    replay_count = np.zeros(teacher.n_classes, np.int64)
    if r_want > 0:
        for c in range(teacher.n_classes):
            ids, _, _ = teacher.replay(c, r_want)
            replay_ids.extend(int(i) for i in ids)
            replay_count[c] = len(ids)
    replay_ids = replay_ids[: b.max_total]
    p = qkit.ask_in_batches(teacher, lambda m: qkit.random_rr(rng, m, teacher.n_inputs, teacher.k),
                            n=teacher.params["candidates"], batch=teacher.params["batch"])
    cls, ent = qkit.top1(p, "probs"), qkit.entropy(p)
    quota = b.max_per_class - replay_count[cls]
    ids = np.flatnonzero(qkit.rank_in_class(cls, ent) < quota)
    room = b.max_total - len(replay_ids)
    if ids.size > room:
        ids = ids[qkit.round_robin(cls[ids], ent[ids], room)]
    return {"history": ids.tolist(), "replay": replay_ids}
