"""Questions that look like real views of a place (data-free, any answer kind).

The paper's questioners ask uniformly random k-hot RRF rankings. A real view's ranking is
nothing like that: its own place sits at or near rank 1 (58 % at rank 1, 17 % at rank 2
on the synthetic campus) among the places that look like it. This questioner asks
rankings of that shape and keeps the ones the teacher answers most surely:

1. **Prior.** ``prior`` (text, or bytes for a teacher that takes them: see
   ``qkit.decode_view_prior``) carries two statistics the
   student measured on its *own* real views: where a view's place sits in its ranking,
   and which places co-rank (``owdl_mesh.learning.prior.ViewPrior``). It is the only
   information about real data that travels, and it is about the student's places, not
   the teacher's. Empty: the built-in rank prior and a uniform affinity.
2. **Sweep.** ``sweep·T′`` questions anchored on every class in turn
   (``qkit.lookalike_rankings``: the anchor at a rank drawn from the rank prior, the
   other k − 1 places drawn by affinity to it, ``mix`` of uniform mixed in).
3. **Focus.** The rest of T′ goes, in equal shares, to the anchors the teacher answered
   with the anchor itself at least ``min_hits`` times: the places it knows.
4. **Select.** Each question's score is the teacher's surety (``probs``: the answered
   probability P(c|x), or −E(x) with ``score = "entropy"``; ``ranks``/``label``:
   ``qkit.consistency``, how far the answer agrees with the question's own order), plus
   1 when the answer is the question's anchor. Per answered class, T questions evenly
   spaced over its best ``spread`` share (at most ``spread_pool·T`` questions), the best
   first: at T = 1 the surest question, at larger T the class's typical questions rather
   than T near-copies of its extreme. ``spread = 0``: the T best, skipping near-duplicates
   (more than ``max_shared`` of k places in common with a kept one) while others remain.
   ``max_total`` binds class by class in turns.
5. **Avoid.** ``avoid`` (text: comma-separated class ids, the student's own places; empty:
   off) sinks below every other question of its class each question answered as a class
   outside ``avoid`` that ranks an ``avoid`` class in its first ``avoid_rank`` places: the
   teacher, which knows nothing of the student's places, answers such a question with all
   its mass on its own place, and a student taught so drifts its real views of its own
   places to the teacher's. Kept only where a class has nothing else.

Parameters were chosen on the validation session (2012-03-17) of the default world, never
on the test session (docs/results.md, "Ablation"): ``sweep`` 0.2, ``mix`` 0.1, ``spread``
0.5 with ``spread_pool`` 40 (against the T best: −0.5 points at T = 2, +1.7 at T = 5,
+2.1 at T = 10).

Needs RRF questions (N = C); with other inputs it asks uniform random RR questions.
Budget use: exactly ``max_questions``, in batches of ``batch`` rows.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "lookalike"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"prior": "", "sweep": 0.2, "mix": 0.1, "sharpness": 1.0, "min_hits": 1,
          "score": "confidence", "spread": 0.5, "spread_pool": 40, "max_shared": 3, "batch": 4096,
          "avoid": "", "avoid_rank": 2}


def _avoided(text: str, rankings: np.ndarray, cls: np.ndarray, n_cls: int, depth: int) -> np.ndarray:
    """Questions answered as a class outside ``text`` (comma-separated class ids) that rank
    one of those classes in their first ``depth`` places."""
    ids = [int(v) for v in str(text).split(",") if v.strip()]
    if not ids or depth <= 0:
        return np.zeros(cls.size, bool)
    mine = np.zeros(n_cls, bool)
    mine[[i for i in ids if 0 <= i < n_cls]] = True
    return np.asarray(~mine[cls] & mine[rankings[:, :depth]].any(axis=1))


def _spread(cls: np.ndarray, score: np.ndarray, per_class: int, frac: float,
            pool_per_sample: int) -> np.ndarray:
    """Per class, ``per_class`` ids evenly spaced over its best ``frac`` share by score
    (at most ``pool_per_sample·per_class`` rows when > 0; the best first): the typical
    questions of a class rather than only its extremes."""
    out = []
    for c in np.unique(cls):
        idx = np.flatnonzero(cls == c)
        idx = idx[np.argsort(-score[idx], kind="stable")]
        pool = max(1, int(np.ceil(frac * idx.size)))
        if pool_per_sample > 0:
            pool = min(pool, pool_per_sample * per_class)
        take = min(per_class, idx.size)
        if take >= pool:
            out.append(idx[:take])
        else:
            out.append(idx[np.unique(np.round(np.linspace(0, pool - 1, take)).astype(np.int64))])
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Ask view-like questions (a sweep over the places, then more around the places it
    found) and keep the most confident, spread or diverse per class: the kept question ids
    (at most ``max_total``)."""
    p = teacher.params
    kind, k, n_cls, n_in = teacher.kind, teacher.k, teacher.n_classes, teacher.n_inputs
    total = teacher.questions_left
    if total <= 0:
        return {"history": []}
    if n_in != n_cls:
        rankings = qkit.question_rankings(qkit.random_rr(rng, total, n_in, k), k)
        anchors = np.full(total, -1)
    else:
        rank_prior, affinity = qkit.decode_view_prior(p["prior"], n_cls, k)

        def draw(a: np.ndarray) -> np.ndarray:
            return qkit.lookalike_rankings(rng, a, rank_prior, affinity, k, float(p["mix"]),
                                           float(p["sharpness"]))

        n_sweep = min(total, max(n_cls, int(round(float(p["sweep"]) * total))))
        anchors = np.resize(rng.permutation(n_cls), n_sweep)
        rankings = draw(anchors)
    y = qkit.ask_in_batches(teacher, qkit.khot_from_ranking(rankings, n_in), batch=p["batch"])
    cls = qkit.top1(y, kind)
    if n_in == n_cls and teacher.questions_left > 0:
        hits = np.bincount(anchors[cls == anchors], minlength=n_cls)
        known = np.flatnonzero(hits >= int(p["min_hits"]))
        if known.size == 0:
            known = np.unique(cls)
        more = np.resize(rng.permutation(known), teacher.questions_left)
        r2 = draw(more)
        y = np.concatenate([y, qkit.ask_in_batches(teacher, qkit.khot_from_ranking(r2, n_in),
                                                   batch=p["batch"])])
        rankings = np.concatenate([rankings, r2])
        anchors = np.concatenate([anchors, more])
        cls = qkit.top1(y, kind)
    x = qkit.khot_from_ranking(rankings, n_in)
    if kind == "probs":
        score = (-qkit.entropy(y) if p["score"] == "entropy"
                 else y[np.arange(cls.size), cls].astype(np.float64))
    else:
        score = qkit.consistency(x, y, kind)
    score = score + (cls == anchors)
    score = score - 3.0 * _avoided(p["avoid"], rankings, cls, n_cls, int(p["avoid_rank"]))
    if float(p["spread"]) > 0:
        ids = _spread(cls, score, teacher.budget.max_per_class, float(p["spread"]),
                      int(p["spread_pool"]))
        if ids.size > teacher.budget.max_total:
            ids = ids[qkit.round_robin(cls[ids], score[ids], teacher.budget.max_total, lowest=False)]
        return {"history": ids.tolist()}
    ids = qkit.diverse_best_per_class(cls, score, rankings, teacher.budget.max_per_class,
                                      int(p["max_shared"]), lowest=False)
    if ids.size > teacher.budget.max_total:
        ids = ids[qkit.round_robin(cls[ids], score[ids], teacher.budget.max_total, lowest=False)]
    return {"history": ids.tolist()}
