"""Student-side augmentation of the few bought questions (issue 22, one sample per class).

At T = 1 a teacher class holds one bought row, which :func:`~owdl_mesh.learning.kd.balance`
repeats about a hundred times beside a hundred distinct self-replay rows of every old
class: the student learns one point of the new place. :func:`perturbed_copies` adds, for
every class with fewer than ``per_class`` bought rows, copies of its questions whose
*tail* is redrawn — the answered place and everything ranked above it stay where they
are, and each place ranked below it is swapped, with probability ``redraw``, for a place
drawn by its affinity to the answered place (the student's own view prior; uniform
without one). The copies keep the teacher's answer (its soft target, pseudo label and
weight): the ranks below the answered place carry the smallest RRF weights (1/(p+1)),
so the question still looks like a real view of that place. Nothing is asked of anyone.

Only k-hot RRF questions (``N = C``, ``x = khot_from_ranking(ranking)``) are copied;
others (a blend, a replayed real view) are left to ``balance``.
"""

from __future__ import annotations

import numpy as np

from owdl_mesh.learning.kd import PseudoDataset
from owdl_mesh.perception.rrf import khot_from_ranking

__all__ = ["perturbed_copies"]


def _khot_rankings(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row its ranking (ids by falling weight, ``(n, k)``, k the most non-zero entries
    of a row) and whether the row is exactly the k-hot RRF of that ranking."""
    k = int(np.count_nonzero(x, axis=1).max()) if x.size else 0
    if k == 0:
        return np.zeros((x.shape[0], 0), np.int64), np.zeros(x.shape[0], bool)
    ranking = np.argsort(-x, axis=1, kind="stable")[:, :k]
    exact = np.all(khot_from_ranking(ranking, x.shape[1]) == x, axis=1)
    return ranking, exact


def perturbed_copies(data: PseudoDataset, per_class: int, rng: np.random.Generator, *,
                     affinity: np.ndarray | None = None, redraw: float = 0.5) -> PseudoDataset:
    """Tail-redrawn copies of ``data``'s k-hot questions, so that every class reaches
    ``per_class`` rows (module docstring).

    Parameters
    ----------
    data:
        Bought rows (their ``x`` are questions, ``cls`` the answered places).
    per_class:
        Rows a class should have; a class with as many or more gets no copies.
    rng:
        The only source of randomness (deterministic for a seeded generator).
    affinity:
        ``(C, C)`` ≥ 0 place affinity (:class:`~owdl_mesh.learning.prior.ViewPrior`); row
        ``c`` weighs the places a redrawn id is drawn from for answered place ``c``. None
        (or a zero row): uniform over the places not already in the question.
    redraw:
        Probability in ``[0, 1]`` that each place ranked below the answered one is redrawn.

    Returns
    -------
    PseudoDataset
        Only the new rows (possibly none), tagged with the source row's origin, soft target,
        pseudo label and weight; ``x`` is again k-hot RRF with the same k. Questions whose
        answered place is not ranked, or that are not k-hot RRF, are never copied.
    """
    n, n_in = data.x.shape if len(data) else (0, 0)
    if not n or per_class <= 0 or n_in != data.soft.shape[1]:
        return data.take(np.zeros(0, np.int64))
    ranking, exact = _khot_rankings(np.asarray(data.x, np.float32))
    pos = np.argmax(ranking == data.cls[:, None], axis=1)
    ranked = (ranking == data.cls[:, None]).any(axis=1)
    usable = exact & ranked
    src = []
    for c in np.unique(data.cls):
        rows = np.flatnonzero((data.cls == c) & usable)
        need = per_class - int((data.cls == c).sum())
        if rows.size and need > 0:
            src.append(rng.choice(rows, size=need, replace=True))
    if not src:
        return data.take(np.zeros(0, np.int64))
    idx = np.concatenate(src)
    new = ranking[idx].copy()
    k = new.shape[1]
    for j, (row, c, p) in enumerate(zip(new, data.cls[idx], pos[idx])):
        tail = np.flatnonzero((np.arange(k) > p) & (rng.random(k) < redraw))
        for t in tail:
            w = (np.ones(n_in) if affinity is None
                 else np.clip(np.asarray(affinity[c], np.float64), 0.0, None).copy())
            w[row] = 0.0  # no place twice in one question
            if w.sum() <= 0:
                w = np.ones(n_in)
                w[row] = 0.0
            row[t] = rng.choice(n_in, p=w / w.sum())
        new[j] = row
    out = data.take(idx)
    return PseudoDataset(khot_from_ranking(new, n_in), out.cls, out.soft, out.has_soft,
                         out.origin, out.weight)
