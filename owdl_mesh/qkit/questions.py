"""Making questions: random k-hot rankings, and local moves from the questions already asked.

Part of :mod:`owdl_mesh.qkit`; import the names from there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from owdl_mesh.perception.rrf import khot_from_ranking as _khot_from_ranking
from owdl_mesh.perception.rrf import random_rr as _random_rr
from owdl_mesh.spec import RRF_K

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["random_rr", "khot_from_ranking", "question_rankings", "local_moves", "promote"]


def random_rr(rng: np.random.Generator, n: int, n_classes: int = 100, k: int = RRF_K) -> np.ndarray:
    """Random k-hot reciprocal-rank questions: ``k`` distinct ids in random order.

    Row ``j`` is the k-hot RRF of a uniformly random ranking: ``x[j, c] = 1/p`` for the id
    ``c`` at position ``p = 1..k``, 0 elsewhere (the paper's ``rr`` questions).

    Parameters
    ----------
    rng : numpy.random.Generator
    n : int
        Questions to make (``>= 0``).
    n_classes : int
        N, the question width (``teacher.n_inputs``).
    k : int
        Ids ranked per question (``teacher.k``), ``1 <= k <= N``.

    Returns
    -------
    ndarray
        float32 ``(n, N)``.
    """
    return _random_rr(rng, n, n_classes, k)


def khot_from_ranking(ranking: ArrayLike, n_classes: int) -> np.ndarray:
    """k-hot RRF questions from rankings: ``x[j, ranking[j, p]] = 1/(p+1)``, 0 elsewhere.

    Parameters
    ----------
    ranking : array_like of int, ``(n, k)`` or ``(k,)``
        Distinct ids in ``0..N-1`` per row, best first.
    n_classes : int
        N, the question width (``teacher.n_inputs``).

    Returns
    -------
    ndarray
        float32 ``(n, N)`` (one row for a 1-D ranking).

    Raises
    ------
    ValueError
        For ids outside ``0..N-1`` or ``k > N``.
    """
    return _khot_from_ranking(ranking, n_classes)


def question_rankings(x: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` highest-weighted input ids of each question, best first.

    For a k-hot RRF question this is exactly the ranking it was built from
    (``khot_from_ranking(question_rankings(x, k), N) == x``).

    Parameters
    ----------
    x : array_like, ``(n, N)``
        Questions.
    k : int
        Ids per ranking (``teacher.k``).

    Returns
    -------
    ndarray
        int64 ``(n, k)``. Ties: the lower id first.
    """
    a = np.asarray(x, dtype=np.float32)
    return np.argsort(-a, axis=1, kind="stable")[:, :k].astype(np.int64)


def _fresh_ids(rng: np.random.Generator, rankings: np.ndarray, n_inputs: int) -> np.ndarray:
    """One random input id per row that the row's ranking does not contain, ``(n,)``."""
    n: int = rankings.shape[0]
    out = rng.integers(0, n_inputs, size=n)
    bad = (rankings == out[:, None]).any(axis=1)
    while bad.any():  # a k-of-N ranking leaves N-k free ids, so this ends fast for k << N
        out[bad] = rng.integers(0, n_inputs, size=int(bad.sum()))
        bad = (rankings == out[:, None]).any(axis=1)
    return out


def local_moves(rng: np.random.Generator, rankings: np.ndarray, n_inputs: int,
                swap_prob: float = 0.5, tail_from: float = 0.5) -> np.ndarray:
    """One random local move per ranking: a neighbour of each k-hot question.

    With probability ``swap_prob`` two adjacent ranks swap places (positions ``i, i+1``,
    ``i`` uniform); otherwise the id at a tail position (uniform in
    ``[floor(tail_from·k), k)``) is replaced by an id the ranking does not hold. The head of
    a question carries most of its weight (``1/rank``), so both moves change it a little.

    Parameters
    ----------
    rng : numpy.random.Generator
    rankings : array_like of int, ``(n, k)``
        Distinct input ids per row (``k >= 1``), e.g. :func:`question_rankings`.
    n_inputs : int
        N, the question width (``N > k`` for substitutions; with ``N <= k`` every move is
        a swap).
    swap_prob : float
        Probability of a swap rather than a substitution (swaps need ``k > 1``).
    tail_from : float
        Substitutions replace a position in ``[floor(tail_from·k), k)``.

    Returns
    -------
    ndarray
        int64 ``(n, k)``, a new array; rows keep distinct ids.
    """
    r = np.array(rankings, dtype=np.int64, copy=True)
    n: int
    k: int
    n, k = r.shape
    if n == 0:
        return r
    rows = np.arange(n)
    # (np.less, not <: numpy 2.4's stubs type ``array < float`` as bool | ndarray)
    swap = np.less(rng.random(n), swap_prob) if k > 1 else np.zeros(n, bool)
    if n_inputs <= k:
        swap[:] = k > 1
    if swap.any():
        i = rng.integers(0, k - 1, size=int(swap.sum()))
        sr = rows[swap]
        a, b = r[sr, i].copy(), r[sr, i + 1].copy()
        r[sr, i], r[sr, i + 1] = b, a
    sub = np.logical_not(swap)
    if sub.any():
        lo = min(int(tail_from * k), k - 1)
        pos = rng.integers(lo, k, size=int(sub.sum()))
        sr = rows[sub]
        r[sr, pos] = _fresh_ids(rng, r[sr], n_inputs)
    return r


def promote(rankings: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Put ``ids[j]`` at rank 1 of ``rankings[j]``, the others shifted down one place.

    An id already in the ranking moves up to the front (the ids behind it keep their
    order); a new id pushes the last one out.

    Parameters
    ----------
    rankings : array_like of int, ``(n, k)``
        Distinct ids per row.
    ids : array_like of int, ``(n,)``
        The id to put first in each row.

    Returns
    -------
    ndarray
        int64 ``(n, k)``, a new array.
    """
    r = np.asarray(rankings, dtype=np.int64)
    t = np.asarray(ids, dtype=np.int64).reshape(-1)
    n, k = r.shape
    out = np.empty_like(r)
    out[:, 0] = t
    keep = r != t[:, None]
    # drop the promoted id where present, else the last one, then keep the order of the rest
    absent = keep.all(axis=1)
    keep[absent, k - 1] = False
    out[:, 1:] = r[keep].reshape(n, k - 1)
    return out
