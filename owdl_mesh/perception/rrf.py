"""Reciprocal-rank features (RRF), docs/design.md §2.4.

From a class probability map ``p`` over ``N`` classes, rank the classes by ``p`` (rank 1 =
most likely) and set ``RRF_c = 1 / rank(c)``. The k-hot RRF keeps ranks ``<= k`` and zeroes
the rest; it is the input ``x`` of every localizer (``N = 100`` by default).

Numpy only, no torch: this module is imported inside the questioner sandbox (through
``owdl_mesh.qkit``), so it must stay pure and cheap to import.

Ties are broken by class index (lower index ranks first) so results are deterministic.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from owdl_mesh.spec import RRF_K

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["rrf", "khot_rrf", "khot_from_ranking", "ranking_of", "random_rr"]


def _check_2d(p: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(p)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] == 0:
        raise ValueError(f"{name} must have shape (n, N) with N > 0 (got {np.shape(p)})")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be numeric (got dtype {a.dtype})")
    if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def ranking_of(p: np.ndarray, k: int | None = None) -> np.ndarray:
    """Class indices sorted from most to least likely, shape ``(n, k)`` (``k=None``: all N).

    A stable sort on ``-p``: ties rank the lower class index first.
    """
    a = _check_2d(p, "p")
    big_n = a.shape[1]
    kk = big_n if k is None else int(k)
    if not 1 <= kk <= big_n:
        raise ValueError(f"k must be in 1..{big_n} (got {k})")
    return np.argsort(-a, axis=1, kind="stable")[:, :kk].astype(np.int64)


def khot_from_ranking(ranking: ArrayLike, n_classes: int) -> np.ndarray:
    """k-hot RRF vectors from rankings ``(n, k)`` of class ids: ``x[c] = 1/(position+1)``."""
    r = np.asarray(ranking)
    if r.ndim == 1:
        r = r[None, :]
    if r.ndim != 2:
        raise ValueError(f"ranking must have shape (n, k) (got {np.shape(ranking)})")
    n, k = r.shape
    if k > n_classes or (r.size and (r.min() < 0 or r.max() >= n_classes)):
        raise ValueError(f"ranking entries must be class ids in 0..{n_classes - 1}")
    x = np.zeros((n, n_classes), dtype=np.float32)
    weights = (1.0 / np.arange(1, k + 1, dtype=np.float32))[None, :].repeat(n, axis=0)
    np.put_along_axis(x, r.astype(np.int64), weights, axis=1)
    return x


def rrf(p: np.ndarray) -> np.ndarray:
    """Full reciprocal-rank feature, shape ``(n, N)`` float32, ``RRF_c = 1/rank(c)``."""
    a = _check_2d(p, "p")
    return khot_from_ranking(ranking_of(a), a.shape[1])


def khot_rrf(p: np.ndarray, k: int = RRF_K) -> np.ndarray:
    """k-hot RRF: ``1/rank`` for the top ``k`` classes, 0 elsewhere; shape ``(n, N)`` float32."""
    a = _check_2d(p, "p")
    return khot_from_ranking(ranking_of(a, k), a.shape[1])


def random_rr(rng: np.random.Generator, n: int, n_classes: int = 100, k: int = RRF_K) -> np.ndarray:
    """``n`` random k-hot RR questions: the k-hot RRF of the ranking of uniform noise.

    Equivalent to choosing ``k`` distinct classes uniformly at random, in random order.
    Shape ``(n, n_classes)`` float32.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0 (got {n})")
    noise = rng.random((n, n_classes))
    top = np.argpartition(-noise, k - 1, axis=1)[:, :k] if k < n_classes else np.tile(
        np.arange(n_classes), (n, 1))
    vals = np.take_along_axis(noise, top, axis=1)
    order = np.argsort(-vals, axis=1)
    ranking = np.take_along_axis(top, order, axis=1)
    return khot_from_ranking(ranking, n_classes)
