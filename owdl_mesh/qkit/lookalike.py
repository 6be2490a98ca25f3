"""Questions that look like real views: the view prior and the rankings drawn from it
(the ``lookalike`` questioner's helpers).

Part of :mod:`owdl_mesh.qkit`; import the names from there.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DEFAULT_RANK_PRIOR", "BINARY_PRIOR_MAGIC", "decode_view_prior", "lookalike_rankings"]


#: Where a real view's own place sits in its k-hot ranking (rank 1, 2, …, k), measured on
#: the synthetic campus's training sessions (k = 10); used when a prior carries none.
DEFAULT_RANK_PRIOR = (0.58, 0.17, 0.08, 0.05, 0.03, 0.02, 0.02, 0.01, 0.01, 0.01)


#: First bytes of a binary view prior (``ViewPrior.encode_binary``): the format's version.
BINARY_PRIOR_MAGIC = b"VP2"


def decode_view_prior(prior: str | bytes, n_classes: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Decode a view prior (``owdl_mesh.learning.prior.ViewPrior``) into arrays.

    Two forms carry the same numbers (they decode to equal arrays):

    - text (``ViewPrior.encode``, what every teacher reads): ``"v1;<k rank weights,
      comma-separated, 4 decimals>;<m>;<hex>"``, where the hex holds, per class, ``m``
      neighbour ids then ``m`` weights (uint8 each, weight 0 = none);
    - bytes (``ViewPrior.encode_binary``, half the size, sent to teachers whose card lists
      ``params-bin``): :data:`BINARY_PRIOR_MAGIC`, ``k`` and ``m`` (a byte each), the ``k``
      rank weights as little-endian uint16 in units of 1e-4, then the same ``C × 2 × m``
      table as raw bytes.

    An empty text (or empty bytes) gives :data:`DEFAULT_RANK_PRIOR` (cut or padded to k) and
    a uniform affinity.

    Parameters
    ----------
    prior : str or bytes
        The prior, as the student passed it (e.g. ``teacher.params["prior"]``).
    n_classes : int
        C (``teacher.n_classes``).
    k : int
        Ranks per question (``teacher.k``).

    Returns
    -------
    rank_prior : ndarray
        float64 ``(k,)`` summing to 1: how often a real view ranks its own place at rank
        ``1..k``.
    affinity : ndarray
        float64 ``(C, C)`` ≥ 0 with a zero diagonal: how strongly place ``b`` co-ranks with
        place ``a`` in ``a``'s views (row ``a``).

    Raises
    ------
    ValueError
        For a malformed prior (the message says which part).
    """
    rank = np.zeros(k)
    aff = np.ones((n_classes, n_classes))
    if not prior:
        d = np.asarray(DEFAULT_RANK_PRIOR[:k], np.float64)
        rank[:d.size] = d
        rank[d.size:] = d[-1] if d.size else 1.0
    else:
        w, m, raw = _binary_prior(prior) if isinstance(prior, (bytes, bytearray, memoryview)) \
            else _text_prior(str(prior))
        if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError("view prior rank weights must be finite, >= 0, not all 0")
        rank[:min(k, w.size)] = w[:k]
        if m < 1 or raw.size != n_classes * 2 * m:
            raise ValueError(f"view prior holds {raw.size} bytes, expected {n_classes * 2 * m} "
                             f"for {n_classes} classes and m={m}")
        table = raw.reshape(n_classes, 2, m)
        ids, wts = table[:, 0, :].astype(np.int64), table[:, 1, :].astype(np.float64)
        if (ids >= n_classes).any():
            raise ValueError("view prior names a class outside the class space")
        aff = np.zeros((n_classes, n_classes))
        rows = np.repeat(np.arange(n_classes), m)
        np.add.at(aff, (rows, ids.reshape(-1)), wts.reshape(-1) / 255.0)
    np.fill_diagonal(aff, 0.0)
    if rank.sum() <= 0:
        rank[0] = 1.0
    return rank / rank.sum(), aff


def _text_prior(text: str) -> tuple[np.ndarray, int, np.ndarray]:
    """Rank weights, m and the raw table of a text prior (see :func:`decode_view_prior`)."""
    parts = text.split(";")
    if len(parts) != 4 or parts[0] != "v1":
        raise ValueError("view prior must read 'v1;<rank weights>;<m>;<hex>'")
    try:
        w = np.asarray([float(v) for v in parts[1].split(",")], np.float64)
        return w, int(parts[2]), np.frombuffer(bytes.fromhex(parts[3]), np.uint8)
    except ValueError:
        raise ValueError("view prior must read 'v1;<rank weights>;<m>;<hex>' "
                         "(numbers, an integer and hex digits)") from None


def _binary_prior(data: bytes | bytearray | memoryview) -> tuple[np.ndarray, int, np.ndarray]:
    """Rank weights, m and the raw table of a binary prior (see :func:`decode_view_prior`)."""
    b = bytes(data)
    head = len(BINARY_PRIOR_MAGIC)
    if len(b) < head + 2 or not b.startswith(BINARY_PRIOR_MAGIC):
        raise ValueError(f"a binary view prior starts with {BINARY_PRIOR_MAGIC!r}, k and m")
    k, m = b[head], b[head + 1]
    start = head + 2 + 2 * k
    if k < 1 or len(b) < start:
        raise ValueError(f"binary view prior too short for its {k} rank weights")
    w = np.frombuffer(b[head + 2:start], "<u2").astype(np.float64) / 10_000.0
    return w, int(m), np.frombuffer(b[start:], np.uint8)


# Public qkit API: shipped questioners (protocols/lookalike.py among them) pass mix and
# sharpness positionally, so making them keyword-only would break programs in the field.
def lookalike_rankings(rng: np.random.Generator, anchors: np.ndarray, rank_prior: np.ndarray,  # noqa: PLR0917
                       affinity: np.ndarray, k: int, mix: float = 0.1,
                       sharpness: float = 1.0) -> np.ndarray:
    """Rankings that look like real views of the ``anchors``' places.

    For anchor t a real view ranks t near the top (its position drawn from ``rank_prior``)
    among the places that look like t. The other ``k − 1`` ids are a Plackett–Luce draw
    (Gumbel top-k) with weights ``(1 − mix)·a_t^sharpness/Σ + mix/(C − 1)`` over the other
    classes, ``a_t`` the anchor's row of ``affinity`` (a row of zeros falls back to uniform),
    in the order drawn.

    Parameters
    ----------
    rng : numpy.random.Generator
    anchors : array_like of int, ``(n,)``
        The place each ranking stands for.
    rank_prior : array_like, ``(k,)``
        Probabilities of the anchor's rank ``1..k`` (sums to 1).
    affinity : ndarray, ``(C, C)``
        ≥ 0; row t weighs the places that look like t (:func:`decode_view_prior`).
    k : int
        Ids per ranking.
    mix : float
        Share of uniform weight mixed into the affinity, in ``[0, 1]``.
    sharpness : float
        Exponent on the affinity (> 1 sharpens, < 1 flattens).

    Returns
    -------
    ndarray
        int64 ``(n, k)`` rankings of distinct ids; feed them to :func:`khot_from_ranking`.
    """
    t = np.asarray(anchors, np.int64).reshape(-1)
    n, c = t.size, affinity.shape[0]
    if n == 0:
        return np.zeros((0, k), np.int64)
    if k == 1:
        single: np.ndarray = t.reshape(n, 1).copy()
        return single
    a = np.power(np.clip(affinity[t], 0.0, None), sharpness)
    a[np.arange(n), t] = 0.0
    tot = a.sum(axis=1, keepdims=True)
    a = np.where(tot > 0, a / np.where(tot > 0, tot, 1.0), 1.0 / (c - 1))
    w = (1.0 - mix) * a + mix / (c - 1)
    w[np.arange(n), t] = 0.0
    with np.errstate(divide="ignore"):
        keys = np.log(w) + rng.gumbel(size=w.shape)
    others = np.argsort(-keys, axis=1)[:, :k - 1]
    pos = rng.choice(k, size=n, p=rank_prior)
    out = np.empty((n, k), np.int64)
    col = np.arange(k)[None, :]
    before = col < pos[:, None]
    # slots before the anchor take the first drawn ids, the anchor its slot, the rest follow
    src = np.where(before, col, col - 1)
    src = np.clip(src, 0, k - 2)
    out[:] = np.take_along_axis(others, src, axis=1)
    out[np.arange(n), pos] = t
    return out
