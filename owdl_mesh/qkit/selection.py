"""Choosing what to keep: the best questions per class, spread, balanced, or in turns.

Part of :mod:`owdl_mesh.qkit`; import the names from there.
"""

from __future__ import annotations

import numpy as np

__all__ = ["best_per_class", "diverse_best_per_class", "balanced_take", "rank_in_class", "round_robin"]


def best_per_class(classes: np.ndarray, score: np.ndarray, per_class: int,
                   lowest: bool = True) -> np.ndarray:
    """Ids of the ``per_class`` best-scoring rows of each class.

    Parameters
    ----------
    classes : array_like of int, ``(n,)``
        The class of each row (e.g. :func:`top1` of the answers).
    score : array_like, ``(n,)``
        The score of each row.
    per_class : int
        Rows kept per class (T, ``budget.max_per_class``).
    lowest : bool
        True: the lowest scores are best (entropy); False: the highest.

    Returns
    -------
    ndarray
        int64 ``(m,)`` row ids, sorted; at most ``per_class`` of each class. Ties keep row
        order.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    order = np.lexsort((np.arange(s.size), s if lowest else -s, classes))
    cls_sorted = classes[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cls_sorted)) + 1]
    rank_in_class = np.arange(order.size) - np.repeat(starts, np.diff(np.r_[starts, order.size]))
    return np.sort(order[rank_in_class < per_class])


def balanced_take(classes: np.ndarray, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``per_class`` random row ids of each class present in ``classes``.

    Parameters
    ----------
    classes : array_like of int, ``(n,)``
        The class of each row.
    per_class : int
        Rows drawn per class, without replacement (all of a class that has fewer).
    rng : numpy.random.Generator
        Draws the rows, class by class in increasing class order.

    Returns
    -------
    ndarray
        int64 ``(m,)`` row ids, sorted (empty for empty ``classes``).
    """
    classes = np.asarray(classes)
    out = []
    for c in np.unique(classes):
        idx = np.flatnonzero(classes == c)
        out.append(rng.choice(idx, size=min(per_class, idx.size), replace=False))
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def diverse_best_per_class(classes: np.ndarray, score: np.ndarray, rankings: np.ndarray,
                           per_class: int, max_shared: int, lowest: bool = True) -> np.ndarray:
    """Like :func:`best_per_class`, but near-duplicate questions do not fill a class.

    Walking each class from its best score, a row is skipped while it shares more than
    ``max_shared`` of the first ``m`` ranked ids (as a set; ``m`` = the width of
    ``rankings``) with a row already taken; skipped rows fill the class afterwards if it is
    still short. ``max_shared >= m`` gives exactly :func:`best_per_class`.

    Parameters
    ----------
    classes, score : array_like, ``(n,)``
        The class (int) and the score of each row, as in :func:`best_per_class`.
    rankings : array_like of int, ``(n, m)``
        Each row's question as a ranking (:func:`question_rankings`).
    per_class : int
        Rows kept per class (T).
    max_shared : int
        Ids a kept row may share with another kept row of its class while others remain.
    lowest : bool
        As in :func:`best_per_class`.

    Returns
    -------
    ndarray
        int64 ``(m,)`` row ids, sorted; at most ``per_class`` of each class.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    r = np.asarray(rankings)
    order = np.lexsort((np.arange(s.size), s if lowest else -s, classes))
    out: list[int] = []
    start = 0
    while start < order.size:
        c = classes[order[start]]
        stop = start
        while stop < order.size and classes[order[stop]] == c:
            stop += 1
        taken: list[int] = []
        skipped: list[int] = []
        for i in order[start:stop]:
            if len(taken) >= per_class:
                break
            row = set(r[i].tolist())
            if all(len(row.intersection(r[j].tolist())) <= max_shared for j in taken):
                taken.append(int(i))
            else:
                skipped.append(int(i))
        taken += skipped[: max(0, per_class - len(taken))]
        out += taken
        start = stop
    return np.sort(np.asarray(out, dtype=np.int64))


def rank_in_class(classes: np.ndarray, score: np.ndarray, lowest: bool = True) -> np.ndarray:
    """Position of each row within its class when the class is sorted by ``score``.

    Parameters
    ----------
    classes, score : array_like, ``(n,)``
        The class (int) and the score of each row, as in :func:`best_per_class`.
    lowest : bool
        As in :func:`best_per_class`.

    Returns
    -------
    ndarray
        int64 ``(n,)``: 0 for the best row of its class, 1 for the next, …; ties keep row
        order. ``rank_in_class(c, s) < T`` marks the rows :func:`best_per_class` keeps.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    n = s.size
    order = np.lexsort((np.arange(n), s if lowest else -s, classes))
    cls_sorted = classes[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cls_sorted)) + 1] if n else np.zeros(0, np.int64)
    pos = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n])) if n else np.zeros(0, np.int64)
    out = np.empty(n, np.int64)
    out[order] = pos
    return out


def round_robin(classes: np.ndarray, score: np.ndarray, limit: int, lowest: bool = True) -> np.ndarray:
    """At most ``limit`` rows, taken class by class in turns (each class's best first).

    Every class gives its best row before any class gives its second, so when a total cap
    (``budget.max_total``) binds, popular classes are undersampled and rare ones are kept.
    In the last, partial turn, the better scores are taken first.

    Parameters
    ----------
    classes, score : array_like, ``(n,)``
        The class (int) and the score of each row, as in :func:`best_per_class`.
    limit : int
        Rows to keep (``<= 0``: none).
    lowest : bool
        As in :func:`best_per_class`.

    Returns
    -------
    ndarray
        int64 ``(min(n, limit),)`` row ids (indices into ``classes``), sorted.
    """
    r = rank_in_class(classes, score, lowest)
    s = np.asarray(score, dtype=np.float64)
    order = np.lexsort((np.arange(r.size), s if lowest else -s, r))
    return np.sort(order[:max(0, int(limit))])
