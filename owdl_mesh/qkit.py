"""A small, pure helper kit for questioner programs (numpy only).

The one project module a questioner may import besides ``numpy`` and ``math``. It is
loaded inside the sandbox before lockdown, so it must stay free of I/O and side effects.

Functions take arrays and return arrays; none keep state.
"""

from __future__ import annotations

import numpy as np

from owdl_mesh.perception.rrf import khot_from_ranking, random_rr

__all__ = ["random_rr", "khot_from_ranking", "entropy", "top1", "best_per_class",
           "balanced_take"]


def entropy(p: np.ndarray) -> np.ndarray:
    """Shannon entropy ``E(x) = -Σ_c P(c|x) log P(c|x)`` of each row (nats), ``(n,)``."""
    q = np.clip(np.asarray(p, dtype=np.float64), 1e-12, 1.0)
    return -(q * np.log(q)).sum(axis=1)


def top1(y: np.ndarray, kind: str) -> np.ndarray:
    """Top-1 class of each answer row for answers of ``kind`` (probs | ranks | label)."""
    a = np.asarray(y)
    if kind == "probs":
        return np.argmax(a, axis=1).astype(np.int64)
    if kind == "ranks":
        return a[:, 0].astype(np.int64)
    return a.astype(np.int64).reshape(-1)


def best_per_class(classes: np.ndarray, score: np.ndarray, per_class: int,
                   lowest: bool = True) -> np.ndarray:
    """Ids of the ``per_class`` best-scoring rows of each class (lowest score first by default).

    ``classes`` and ``score`` are ``(n,)``; returns sorted row ids. Ties keep row order.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    order = np.lexsort((np.arange(s.size), s if lowest else -s, classes))
    cls_sorted = classes[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cls_sorted)) + 1]
    rank_in_class = np.arange(order.size) - np.repeat(starts, np.diff(np.r_[starts, order.size]))
    return np.sort(order[rank_in_class < per_class])


def balanced_take(classes: np.ndarray, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``per_class`` random row ids of each class present in ``classes`` (sorted)."""
    classes = np.asarray(classes)
    out = []
    for c in np.unique(classes):
        idx = np.flatnonzero(classes == c)
        out.append(rng.choice(idx, size=min(per_class, idx.size), replace=False))
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)
