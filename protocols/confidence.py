"""Any-teacher confidence: keep the samples whose answer survives small changes of the question.

The paper's ``entropy`` scheme scores a question by the entropy of the teacher's probability
map, so it needs ``probs``; a retrieval engine (``ranks``) or a label-only teacher gets only
``rr``. This scheme measures confidence from what every teacher answers: how *stable* the
answer stays when the k-hot question is nudged. A sample deep inside the teacher's region of
its class keeps its answer under perturbation; one on a decision boundary flips.

Idea, with T′ = ``max_questions`` and T = ``max_per_class``:

1. Ask ``(1 − probe_frac)·T′`` random k-hot RR questions (the ``rr`` scheme's pool); each
   answer's top-1 class is the class the sample stands for.
2. Shortlist up to ``shortlist·T`` candidates per class — round-robin over classes, so a rare
   class gets its candidates probed before a popular class gets its third (class balancing).
   Within a class the order is the teacher's own confidence where it has one (lowest
   entropy first for ``probs``); for ``ranks``/``label`` answers to RRF questions (N = C)
   it is ``qkit.consistency`` — how far the answer agrees with the question's own ranking
   (a real feature of place c ranks c first, and a teacher that localizes it answers c) —
   and the order of asking otherwise.
3. Ask ``probes`` perturbed copies of each shortlisted question (``moves`` chained
   ``qkit.local_moves``: a swap of two adjacent ranks, or a tail class replaced by an unused
   one — one move alone rarely flips any answer, so it measures little), spending the rest of
   T′ — every probe is a question, counted like any other. When fewer candidates exist
   than the budget allows, each gets more probes (up to ``max_probes``).
4. Stability of candidate *i* with base answer top-1 ``c_i`` over its probes *j*::

       probs:  s_i = mean_j P_j(c_i)                      (neighbourhood confidence)
       ranks:  s_i = mean_j 1 / rank_j(c_i)              (0 where c_i left the ranking)
       label:  s_i = mean_j 1(top1_j = c_i)

   The selection score is ``s_i`` plus the shortlist prior: for ``probs`` the entropy breaks
   ties only; for ``ranks``/``label`` (N = C) ``consistency·qkit.consistency`` is added.
5. Per class keep the T most stable candidates, skipping near-duplicate questions (more than
   ``max_shared`` of the k classes in common with one already kept) while others remain. A
   class with fewer than T candidates is topped up with probes that landed in it (the least
   common classes are thus not lost).

Parameters (``PARAMS``):

- ``probe_frac`` (0.5): share of T′ spent on probes.
- ``shortlist`` (3): candidates probed per class, in multiples of T.
- ``probes`` (4): perturbed copies per candidate (at least; see ``max_probes``).
- ``max_probes`` (16): cap on probes per candidate when the budget allows more.
- ``moves`` (4): local moves chained into one probe (the size of the perturbation).
- ``consistency`` (1.0): weight of the question/answer agreement for ``ranks``/``label``
  (N = C only; 0 = stability alone).
- ``swap_prob`` (0.5): share of moves that are adjacent-rank swaps (the rest substitute).
- ``tail_from`` (0.5): substitutions replace a class at rank ≥ ``tail_from·k``.
- ``max_shared`` (8): diversity of the kept questions (k = 10: at most 8 classes shared).

Needs nothing but top-1 answers (ACCEPTS all three kinds); uses richer kinds when granted.
"""

import numpy as np

from owdl_mesh import qkit

NAME = "confidence"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"probe_frac": 0.5, "shortlist": 3, "probes": 4, "max_probes": 16, "moves": 4,
          "consistency": 1.0, "swap_prob": 0.5, "tail_from": 0.5, "max_shared": 8}


def _agreement(kind: str, y_probe: np.ndarray, y_base: np.ndarray, c_base: np.ndarray) -> np.ndarray:
    """Per-probe agreement with the base answer, in [0, 1]."""
    if kind == "probs":
        return np.asarray(y_probe[np.arange(len(c_base)), c_base], np.float64)
    if kind == "ranks":
        # reciprocal rank of the base class in the probe's ranking (1 = still first, 0 = gone)
        hit = y_probe == c_base[:, None]
        pos = np.argmax(hit, axis=1)
        return np.where(hit.any(axis=1), 1.0 / (pos + 1.0), 0.0)
    return np.asarray(qkit.top1(y_probe, kind) == c_base, np.float64)


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Ask base questions, probe the shortlisted ones with small moves, and keep per class
    the most stable (then most confident), topped up with probes that landed in short
    classes: the kept question ids (at most ``max_total``)."""
    p = teacher.params
    b = teacher.budget
    kind = teacher.kind
    per_class = b.max_per_class
    total = teacher.questions_left
    k, n_in = teacher.k, teacher.n_inputs
    n_base = max(1, min(total, int(round((1.0 - p["probe_frac"]) * total))))

    xb = qkit.random_rr(rng, n_base, n_in, k)
    yb = teacher.ask(xb)
    cb = qkit.top1(yb, kind)
    # the teacher's own confidence where it gives one; else, for RRF inputs (N = C), how far
    # its answer agrees with the question's own ranking (qkit.consistency). Lower is better.
    if kind == "probs":
        prior = qkit.entropy(yb)
    elif n_in == teacher.n_classes:
        prior = -p["consistency"] * qkit.consistency(xb, yb, kind)
    else:
        prior = np.zeros(n_base)

    # round-robin shortlist: position within the class first, so every class gets probed
    order = np.lexsort((np.arange(n_base), prior, cb))
    cs = cb[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cs)) + 1]
    pos = np.arange(n_base) - np.repeat(starts, np.diff(np.r_[starts, n_base]))
    keep = pos < max(1, int(p["shortlist"] * per_class))
    cand = order[keep][np.lexsort((prior[order[keep]], pos[keep]))]

    left = teacher.questions_left
    probes = int(p["probes"])
    n_cand = min(cand.size, left // max(1, probes))
    if n_cand == 0 and left > 0 and cand.size:
        n_cand, probes = min(cand.size, left), 1
    if n_cand:
        probes = max(probes, min(int(p["max_probes"]), left // n_cand))
    cand = cand[:n_cand]

    stab = np.full(n_base, -1.0)  # unprobed base questions rank below every probed one
    if n_cand:
        rb = qkit.question_rankings(xb[cand], k)
        moved = np.repeat(rb, probes, axis=0)
        for _ in range(max(1, int(p["moves"]))):
            moved = qkit.local_moves(rng, moved, n_in, p["swap_prob"], p["tail_from"])
        yp = teacher.ask(qkit.khot_from_ranking(moved, n_in))
        base_rep = np.repeat(cand, probes)
        agree = _agreement(kind, yp, yb[base_rep], cb[base_rep])
        stab[cand] = agree.reshape(n_cand, probes).mean(axis=1)

    # score: stability first, then the base answer's own confidence (entropy is < 1e3 nats)
    score = stab * (1e3 if kind == "probs" else 1.0) - prior
    ids = qkit.diverse_best_per_class(cb, score, qkit.question_rankings(xb, k), per_class,
                                      int(p["max_shared"]), lowest=False)

    # top up short classes with probes that landed in them (ids after the base block)
    hx, hy = teacher.history()
    hc = qkit.top1(hy, kind)
    counts = np.bincount(cb[ids], minlength=teacher.n_classes)
    extra = []
    for c in np.unique(hc[n_base:]):
        need = per_class - counts[c]
        if need > 0:
            extra.append(n_base + np.flatnonzero(hc[n_base:] == c)[:need])
    if extra:
        ids = np.sort(np.concatenate([ids] + extra))
    if ids.size > b.max_total:
        # classes give up samples in turns (best first), so popular ones are undersampled
        full = np.full(hc.size, -2e3)  # top-up probes rank after every scored base question
        full[:n_base] = score
        ids = ids[qkit.round_robin(hc[ids], full[ids], b.max_total, lowest=False)]
    return {"history": ids.tolist()}
