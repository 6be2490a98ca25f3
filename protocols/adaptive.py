"""History-adaptive search: find the rare classes, then polish each class's best samples.

The paper's questioners decide all their questions up front. This one reads the
question/answer history after every round and steers the next round with it, within the
same T′ (``max_questions``):

1. **Explore.** ``init_frac·T′`` random k-hot RR questions (the ``rr`` pool). Where the
   question space is the class space (N = C, as for RRF inputs), ``seed_frac`` of them are
   *seeded*: a random RR question with class *t* forced to rank 1, *t* running through all
   classes in random order — a class that uniform questions rarely reach is asked about
   directly, and label-only teachers (which give no hints) reveal their rare classes.
2. **Rounds** (``rounds`` of them, sharing the rest of T′). Each round splits its questions:

   - *coverage* (``explore`` of the round): the classes with fewer than ``cover·T`` samples
     that the teacher has hinted at, least covered first. For each target class *t* the
     parent is the asked question whose answer ranks *t* highest (``probs``: largest
     P(t|x); ``ranks``: earliest position of *t*; ``label``: a question answered *t*); the
     child is a local move of it, and (N = C only) every other child also promotes *t* to
     rank 1 (``qkit.promote``). The next round starts again from the best-hinted question,
     so this is a hill-climb on the hint.
   - *refinement* (the rest): per class, its ``elite`` best samples so far get children by
     local moves (``qkit.local_moves``: adjacent-rank swaps, tail substitutions), assigned
     round-robin over classes so that every class is refined, not only the popular ones.

3. **Score and select.** A sample's score is the teacher's confidence where the kind gives
   one (``probs``: −E(x), the entropy of the paper's scheme), else its *stability*
   measured for free by the refinement: each child of a parent is a probe of the parent, and
   ``s = (Σ agreement + 1) / (children + 2)`` (agreement: same top-1; for ``ranks`` plus
   a quarter of the top-3 overlap), so an unprobed sample scores ½. Children of a stable
   parent that keep its class inherit ``s_parent − 0.05`` until probed themselves. For
   RRF questions (N = C), ``consistency·qkit.consistency`` is added to the stability — how
   far the answer agrees with the question's own ranking — which gives the refinement of
   rank-only and label-only teachers something to climb.
   Per class the T best are kept, skipping near-duplicate questions (more than
   ``max_shared`` of the k classes in common with a kept one) while others remain.

Parameters (``PARAMS``):

- ``init_frac`` (0.4): share of T′ spent on the initial random questions.
- ``rounds`` (20): refinement rounds.
- ``explore`` (0.3): share of a round spent on coverage.
- ``cover`` (2.0): a class is "covered" with ``cover·T`` samples.
- ``seed_frac`` (0.5): share of the initial questions that are seeded, and at least one
  sweep over all C classes while the initial budget allows (N = C only; 0 = none).
- ``elite`` (0): parents per class in refinement, 0 = T.
- ``bonus`` (0.5): ranks/label only — optimism ``bonus/√(children+1)`` that makes the
  refinement probe a pool of 3·``elite`` candidates per class, not only the first ones.
- ``moves`` (4): ranks/label only — local moves chained into one child, so that a child
  is a perturbation big enough to probe its parent's stability.
- ``crossover`` (0.0): share of the refinement children that are crossovers of two elites
  of one class (the ranking of their summed RRF).
- ``consistency`` (1.0): ranks/label only, weight of ``qkit.consistency`` (N = C only).
- ``swap_prob`` (0.5), ``tail_from`` (0.5): local moves, as in ``qkit.local_moves``.
- ``max_shared`` (1): diversity of the kept questions — a class's kept samples share at
  most one of their k classes while other candidates remain, so T = 2 buys two different
  regions rather than an elite and its refined child (validation: +4 points at T = 2).

ACCEPTS all three kinds; with ``probs`` it optimises entropy, otherwise stability.
"""

import math

import numpy as np

from owdl_mesh import qkit

NAME = "adaptive"
ACCEPTS = ("probs", "ranks", "label")
USES_REPLAY = False
PARAMS = {"init_frac": 0.4, "rounds": 20, "explore": 0.3, "cover": 2.0, "seed_frac": 0.5,
          "elite": 0, "bonus": 0.5, "moves": 4, "crossover": 0.0, "consistency": 1.0,
          "swap_prob": 0.5, "tail_from": 0.5, "max_shared": 1}


def _agreement(kind: str, y_child: np.ndarray, y_parent: np.ndarray, c_parent: np.ndarray) -> np.ndarray:
    same = (qkit.top1(y_child, kind) == c_parent).astype(np.float64)
    if kind == "ranks":
        m = min(3, y_child.shape[1])
        a, b = y_child[:, :m], y_parent[:, :m]
        overlap = (a[:, :, None] == b[:, None, :]).any(axis=2).sum(axis=1) / m
        return np.asarray(0.75 * same + 0.25 * overlap)
    if kind == "probs":
        return np.asarray(y_child[np.arange(len(c_parent)), c_parent], np.float64)
    return np.asarray(same)


class _State:
    """The history as arrays, plus per-question stability statistics (ranks/label)."""

    def __init__(self, kind: str, n_classes: int, k: int, aligned: bool = False,
                 w_consistency: float = 0.0) -> None:
        self.kind, self.n_classes, self.k = kind, n_classes, k
        self.aligned, self.w_consistency = aligned, w_consistency
        self.cons = np.zeros(0)                # qkit.consistency of each question
        self.R = np.zeros((0, k), np.int64)   # question rankings
        self.Y: np.ndarray | None = None       # answers (None until the first add)
        self.cls = np.zeros(0, np.int64)
        self.agree = np.zeros(0)               # Σ agreement of children
        self.trials = np.zeros(0)              # number of children asked
        self.inherit = np.zeros(0)             # prior from the parent (ranks/label)

    def add(self, rankings: np.ndarray, y: np.ndarray, parents: np.ndarray | None = None) -> None:
        n = rankings.shape[0]
        c = qkit.top1(y, self.kind)
        inherit = np.full(n, 0.5)
        if parents is not None:
            has = parents >= 0
            if has.any():
                pp = parents[has]
                a = _agreement(self.kind, y[has], self.answers()[pp], self.cls[pp])
                np.add.at(self.agree, pp, a)
                np.add.at(self.trials, pp, 1.0)
                same = c[has] == self.cls[pp]
                inh = np.where(same, self.stability()[pp] - 0.05, 0.5)
                inherit[np.flatnonzero(has)] = inh
        self.R = np.concatenate([self.R, rankings])
        self.Y = y if self.Y is None else np.concatenate([self.Y, y])
        self.cls = np.concatenate([self.cls, c])
        if self.aligned:
            x = qkit.khot_from_ranking(rankings, self.n_classes)
            self.cons = np.concatenate([self.cons, qkit.consistency(x, y, self.kind)])
        self.agree = np.concatenate([self.agree, np.zeros(n)])
        self.trials = np.concatenate([self.trials, np.zeros(n)])
        self.inherit = np.concatenate([self.inherit, inherit])

    def answers(self) -> np.ndarray:
        """The answers so far (``ValueError`` before the first :meth:`add`)."""
        if self.Y is None:
            raise ValueError("no answers yet")
        return self.Y

    def stability(self) -> np.ndarray:
        probed = (self.agree + 1.0) / (self.trials + 2.0)
        return np.where(self.trials > 0, probed, self.inherit)

    def score(self) -> np.ndarray:
        """Higher is better."""
        if self.kind == "probs":
            return -qkit.entropy(self.answers())
        s = self.stability()
        if self.aligned and self.w_consistency:
            s = s + self.w_consistency * self.cons
        return s

    def hint(self) -> np.ndarray:
        """(n, C) evidence that question i is near class t; higher is nearer, 0 = none."""
        n, C = len(self.cls), self.n_classes
        if self.kind == "probs":
            return self.answers().astype(np.float64)
        h = np.zeros((n, C))
        if self.kind == "ranks":
            y = self.answers()
            r = y.shape[1]
            np.put_along_axis(h, y.astype(np.int64), 1.0 / np.arange(1, r + 1)[None, :], axis=1)
        else:
            h[np.arange(n), self.cls] = 1.0
        return h


def _coverage(state: _State, rng: np.random.Generator, budget: int, per_class: int,
              p: dict[str, float], *, n_in: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    counts = np.bincount(state.cls, minlength=state.n_classes)
    goal = max(1, int(math.ceil(p["cover"] * per_class)))
    hint = state.hint()
    best_parent = np.argmax(hint, axis=0)
    best_hint = hint[best_parent, np.arange(state.n_classes)]
    hinted = np.flatnonzero((best_hint > 1e-4) & (counts < goal))
    hinted = hinted[np.lexsort((rng.random(hinted.size), counts[hinted]))]
    aligned = n_in == state.n_classes  # RRF inputs: input id t is class t
    n_hint = budget if hinted.size else 0
    rankings = []
    if n_hint > 0:
        targets = np.resize(hinted, n_hint)  # cycle over the targets, least covered first
        par = best_parent[targets]
        moved = qkit.local_moves(rng, state.R[par], n_in, p["swap_prob"], p["tail_from"])
        if aligned:
            # every other child promotes the target to rank 1 (keeps the move otherwise):
            # for RRF inputs that is the strongest single step towards class t; the plain
            # local moves are a model-agnostic hill-climb on the hint, since the next round
            # starts from the best-hinted question again
            half = np.arange(n_hint) % 2 == 0
            moved[half] = qkit.promote(moved[half], targets[half])
        rankings.append(moved)
    if not rankings:
        return np.zeros((0, k), np.int64), np.zeros(0, np.int64)
    out = np.concatenate(rankings)
    # coverage children aim at another class than their parent's: they are no probes of it
    return out, np.full(out.shape[0], -1)


def _refinement(state: _State, rng: np.random.Generator, budget: int, per_class: int,
                p: dict[str, float], *, n_in: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    elite = int(p["elite"]) or per_class
    score = state.score()
    if budget <= 0 or state.cls.size == 0:
        return np.zeros((0, k), np.int64), np.zeros(0, np.int64)
    if state.kind == "probs":
        pick = score
    else:
        # stability is learnt by probing: an optimistic bonus for rarely probed samples of a
        # wider pool (3 elites' worth) so that the elite is found, not just confirmed
        pool = qkit.best_per_class(state.cls, score, 3 * elite, lowest=False)
        pick = np.full(score.size, -np.inf)
        pick[pool] = score[pool] + p["bonus"] / np.sqrt(state.trials[pool] + 1.0)
    ids = qkit.best_per_class(state.cls, pick, elite, lowest=False)
    ids = ids[np.isfinite(pick[ids])]
    # order parents round-robin over classes: best of every class, then second best, ...
    c = state.cls[ids]
    order = np.lexsort((-pick[ids], c))
    ids, c = ids[order], c[order]
    starts = np.r_[0, np.flatnonzero(np.diff(c)) + 1]
    pos = np.arange(ids.size) - np.repeat(starts, np.diff(np.r_[starts, ids.size]))
    ids = ids[np.lexsort((rng.random(ids.size), pos))]
    parents = np.resize(ids, budget)
    moved = state.R[parents]
    # probs: small steps of a hill-climb on entropy; ranks/label: the children are also the
    # probes of their parent's stability, and a single move almost never flips an answer
    for _ in range(1 if state.kind == "probs" else max(1, int(p["moves"]))):
        moved = qkit.local_moves(rng, moved, n_in, p["swap_prob"], p["tail_from"])
    n_cross = int(round(p["crossover"] * budget))
    if n_cross and ids.size > 1:
        # crossover: a child ranks the summed RRF of two elites of one class (ties broken
        # by noise), a step towards the class's "centre" that single moves cannot take
        a = np.resize(ids, n_cross)
        same = [np.flatnonzero(state.cls[ids] == state.cls[i]) for i in a]
        b = np.array([ids[rng.choice(j)] for j in same])
        xa = qkit.khot_from_ranking(state.R[a], n_in)
        xb = qkit.khot_from_ranking(state.R[b], n_in)
        mix = xa + xb + 1e-3 * rng.random(xa.shape)
        moved[:n_cross] = qkit.question_rankings(mix, k)
        parents[:n_cross] = -1
    return moved, parents


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict[str, list[int]]:
    """Search in rounds (coverage of rare classes, refinement of each class's best) steered
    by the history, and keep the best per class: the kept question ids (at most
    ``max_total``)."""
    p = teacher.params
    kind, per_class = teacher.kind, teacher.budget.max_per_class
    k, n_in, n_cls = teacher.k, teacher.n_inputs, teacher.n_classes
    total = teacher.questions_left
    state = _State(kind, n_cls, k, aligned=n_in == n_cls, w_consistency=p["consistency"])

    n0 = max(1, min(total, int(round(p["init_frac"] * total))))
    r0 = qkit.question_rankings(qkit.random_rr(rng, n0, n_in, k), k)
    if n_in == n_cls:
        # seeded questions: every class in turn at rank 1 of a random RR question, so a class
        # that uniform questions rarely reach is asked about directly (RRF inputs only)
        # at least one sweep over all classes when the initial budget allows it
        n_seed = min(n0, max(int(round(p["seed_frac"] * n0)), n_cls)) if p["seed_frac"] > 0 else 0
        seeds = np.resize(rng.permutation(n_cls), n_seed)
        r0[:n_seed] = qkit.promote(r0[:n_seed], seeds)
        r0 = r0[rng.permutation(n0)]
    state.add(r0, teacher.ask(qkit.khot_from_ranking(r0, n_in)))

    rounds = max(1, int(p["rounds"]))
    for r in range(rounds):
        left = teacher.questions_left
        if left <= 0:
            break
        budget = left if r == rounds - 1 else min(left, int(math.ceil(left / (rounds - r))))
        n_cov = int(round(budget * p["explore"]))
        rc, pc = _coverage(state, rng, n_cov, per_class, p, n_in=n_in, k=k)
        rr_, pr = _refinement(state, rng, budget - rc.shape[0], per_class, p, n_in=n_in, k=k)
        rankings = np.concatenate([rc, rr_])
        parents = np.concatenate([pc, pr])
        if rankings.shape[0] == 0:
            break
        y = teacher.ask(qkit.khot_from_ranking(rankings, n_in))
        state.add(rankings, y, parents)

    score = state.score()
    ids = qkit.diverse_best_per_class(state.cls, score, state.R, per_class,
                                      int(p["max_shared"]), lowest=False)
    b = teacher.budget
    if ids.size > b.max_total:
        # classes give up samples in turns (best first), so popular ones are undersampled
        ids = ids[qkit.round_robin(state.cls[ids], score[ids], b.max_total, lowest=False)]
    return {"history": ids.tolist()}
