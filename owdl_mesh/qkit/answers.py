"""Reading answers: the top-1 place of any answer kind, entropy, and how consistent answers are.

Part of :mod:`owdl_mesh.qkit`; import the names from there.
"""

from __future__ import annotations

import numpy as np

__all__ = ["top1", "entropy", "consistency"]


def entropy(p: np.ndarray) -> np.ndarray:
    """Shannon entropy ``E(x) = -Σ_c P(c|x) log P(c|x)`` of each row, in nats.

    Parameters
    ----------
    p : array_like, ``(n, C)``
        Probability rows (``probs`` answers); values are clipped to ``[1e-12, 1]``.

    Returns
    -------
    ndarray
        float64 ``(n,)``; 0 for a one-hot row, ``log C`` for a uniform one.
    """
    q = np.clip(np.asarray(p, dtype=np.float64), 1e-12, 1.0)
    e: np.ndarray = -(q * np.log(q)).sum(axis=1)
    return e


def top1(y: np.ndarray, kind: str) -> np.ndarray:
    """The top-1 class of each answer, for any answer kind.

    Parameters
    ----------
    y : array_like
        Answers as ``teacher.ask`` gives them: ``probs`` ``(n, C)``, ``ranks`` ``(n, r)``
        or ``label`` ``(n,)``.
    kind : str
        ``"probs"`` (argmax; ties: the lower class), ``"ranks"`` (the first column) or
        ``"label"``.

    Returns
    -------
    ndarray
        int64 ``(n,)`` class ids.
    """
    a = np.asarray(y)
    if kind == "probs":
        best: np.ndarray = np.argmax(a, axis=1).astype(np.int64)
        return best
    if kind == "ranks":
        return a[:, 0].astype(np.int64)
    return a.astype(np.int64).reshape(-1)


def consistency(x: np.ndarray, y: np.ndarray, kind: str) -> np.ndarray:
    """How far the teacher's answer agrees with the question's own ranking, in [0, 1].

    Meaningful where the question space is the class space (RRF inputs, N = C): a real
    feature of place c ranks c (and its look-alikes) first, and the teacher, localizing the
    same place, answers with a similar ranking — so a question the teacher answers "in its
    own order" looks like real data. With ``w_j = 1/(j+1)`` the RRF weight of rank j:

    - ``label``: ``x[ℓ]``, the question's weight on the answered class;
    - ``ranks``: ``Σ_j w_j·x[a_j] / Σ_j w_j²`` over the first ``min(r, k)`` answered classes
      ``a_j`` (1 when the question's ranking starts like the answer);
    - ``probs``: ``Σ_c P(c|x)·x[c]``.

    Parameters
    ----------
    x : array_like, ``(n, N)`` with ``N = C``
        The questions (k-hot RRF).
    y : array_like
        Their answers: ``probs`` ``(n, C)``, ``ranks`` ``(n, r)`` or ``label`` ``(n,)``.
    kind : str
        The answer kind.

    Returns
    -------
    ndarray
        float64 ``(n,)``.
    """
    q = np.asarray(x, dtype=np.float64)
    a = np.asarray(y)
    n = q.shape[0]
    if kind == "probs":
        expected: np.ndarray = (a.astype(np.float64) * q).sum(axis=1)
        return expected
    if kind == "label":
        return q[np.arange(n), a.astype(np.int64).reshape(-1)]
    k = int(np.count_nonzero(q, axis=1).max()) if n else 1
    m = max(1, min(a.shape[1], k))
    w = 1.0 / np.arange(1, m + 1)
    agreement: np.ndarray = (np.take_along_axis(q, a[:, :m].astype(np.int64), axis=1) * w).sum(axis=1) / (w * w).sum()
    return agreement
