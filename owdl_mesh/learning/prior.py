"""The view prior: what a real question looks like, learned from the student's own views.

A real view's k-hot RRF ranks its own place near the top, among the places that look like
it (docs/design.md §2.4). The student owns real, labelled views of its own places, so it can
measure both without any foreign data:

- ``rank_prior`` ``(k,)``: how often the view's own place sits at rank 1, 2, …, k (views
  whose place falls outside the top k are left out);
- ``affinity`` ``(C, C)``: how strongly two places co-rank, ``A[a, b] = Σ_views w(r_a)·w(r_b)``
  over the pairs of places in one view's top k, ``w(r) = 1/r`` (the RRF weight),
  symmetrised. Own views rank many foreign places too (as look-alikes of the student's
  places), so the matrix has rows for places the student has never been to: measured on
  the default world, the top-15 of a teacher place's row holds 49 % of the places that
  really co-rank with it in unseen views (15 % by chance).

:meth:`ViewPrior.encode` packs it for the ``lookalike`` questioner's ``prior`` parameter
(its ``m`` strongest neighbours per place, quantised to a byte): 6.5 KB of text, or 3.2 KB
as bytes (:meth:`ViewPrior.encode_binary`) for teachers that take binary parameters, that
travel with the transfer request and are counted in its bytes. Only these statistics of the student's
own views cross the wire, never a view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from owdl_mesh.errors import LearningError
from owdl_mesh.spec import RRF_K

__all__ = ["ViewPrior", "checked_views"]


@dataclass(frozen=True)
class ViewPrior:
    """Rank prior ``(k,)`` and place affinity ``(C, C)`` (see the module docstring)."""

    rank_prior: np.ndarray
    affinity: np.ndarray

    @classmethod
    def from_khot_views(cls, x: np.ndarray, classes: np.ndarray) -> ViewPrior:
        """:meth:`from_views` with k read off the k-hot views themselves (their most
        non-zero entries in a row; 1 when there are none)."""
        k = max(1, int(np.count_nonzero(x, axis=1).max())) if np.size(x) else 1
        return cls.from_views(x, classes, k)

    @classmethod
    def from_views(cls, x: np.ndarray, classes: np.ndarray, k: int = RRF_K) -> ViewPrior:
        """Measure the prior on labelled k-hot RRF views ``x`` ``(n, C)``, ``classes`` ``(n,)``."""
        x = np.asarray(x, np.float64)
        c = np.asarray(classes, np.int64).reshape(-1)
        if x.ndim != 2 or x.shape[0] != c.size or x.shape[0] == 0:
            raise LearningError(f"a view prior needs (n, C) views and n labels "
                                f"(got {x.shape} and {c.shape})")
        if not np.isfinite(x).all():
            raise LearningError("a view prior needs finite views")
        n, n_cls = x.shape
        k = min(k, n_cls)
        r = np.argsort(-x, axis=1, kind="stable")[:, :k]
        r_w = np.take_along_axis(x, r, axis=1) > 0          # ranked places only
        hit = (r == c[:, None]) & r_w
        rank = hit.sum(axis=0).astype(np.float64)
        if rank.sum() == 0:  # views that never rank their own place: keep the built-in shape
            from owdl_mesh.qkit import DEFAULT_RANK_PRIOR

            rank = np.resize(np.asarray(DEFAULT_RANK_PRIOR, np.float64), k)
        w = np.where(r_w, 1.0 / np.arange(1, k + 1)[None, :], 0.0)
        aff = np.zeros((n_cls, n_cls))
        for i in range(k):       # k² vectorised passes over the views
            for j in range(k):
                if i != j:
                    np.add.at(aff, (r[:, i], r[:, j]), w[:, i] * w[:, j])
        aff = aff + aff.T
        np.fill_diagonal(aff, 0.0)
        return cls(rank / rank.sum(), aff)

    def encode(self, m: int = 16) -> str:
        """The text of the ``lookalike`` questioner's ``prior`` parameter (``qkit.decode_view_prior``).

        Per place its ``m`` strongest neighbours (id, weight quantised to 1..255 relative to
        the row's maximum; absent neighbours weigh 0), ``m`` cut to ``C − 1``; the rank
        prior to 4 decimals. Size ``≈ 4·m·C`` hex characters (6.5 KB for C = 100, m = 16).
        Every teacher reads it; :meth:`encode_binary` is the same numbers in half the bytes.
        """
        rank, m, table = self._quantised(m)
        return f"v1;{','.join(f'{v:.4f}' for v in rank)};{m};{table.hex()}"

    def encode_binary(self, m: int = 16) -> bytes:
        """The same prior as :meth:`encode`, as bytes (``qkit.decode_view_prior`` gives equal
        arrays for both): ``b"VP2"``, k and m (a byte each), the rank prior as uint16 in
        units of 1e-4, then the neighbour table. ``5 + 2·k + 2·m·C`` bytes (3.2 KB for
        C = 100, m = 16, k = 10). Only for teachers whose card lists ``params-bin``: older
        ones take scalar text, int, float and bool parameters only.
        """
        from owdl_mesh.qkit.lookalike import BINARY_PRIOR_MAGIC

        rank, m, table = self._quantised(m)
        if len(rank) > 255:
            raise LearningError(f"a binary view prior holds at most 255 rank weights (got {len(rank)})")
        # the text's 4 decimals, read back exactly: both forms decode to the same floats
        units = np.asarray([round(float(f"{v:.4f}") * 10_000) for v in rank], "<u2")
        return BINARY_PRIOR_MAGIC + bytes((len(rank), m)) + units.tobytes() + table

    def _quantised(self, m: int) -> tuple[np.ndarray, int, bytes]:
        """The rank prior, the neighbour count and the ``(C, 2, m)`` uint8 table of both
        encodings."""
        n_cls = self.affinity.shape[0]
        if m < 1 or n_cls < 2 or n_cls > 256:
            raise LearningError(f"a view prior needs m >= 1 and 2 <= C <= 256 (got m={m}, C={n_cls})")
        m = min(m, n_cls - 1)
        ids = np.argsort(-self.affinity, axis=1, kind="stable")[:, :m]
        wts = np.take_along_axis(self.affinity, ids, axis=1)
        top = wts.max(axis=1, keepdims=True)
        q = np.where(wts > 0, np.clip(np.rint(255 * wts / np.where(top > 0, top, 1.0)), 1, 255), 0)
        table = np.stack([ids, q], axis=1).astype(np.uint8)  # (C, 2, m)
        return np.asarray(self.rank_prior, np.float64), m, table.tobytes()

def checked_views(views: tuple[np.ndarray, np.ndarray], n_inputs: int) -> tuple[np.ndarray, np.ndarray]:
    """A student's own labelled views ``(x, cls)`` as float32 ``(n, n_inputs)`` and int64
    ``(n,)``; raises :class:`~owdl_mesh.errors.LearningError` (naming ``own_views``) when
    they do not fit a student of ``n_inputs`` inputs."""
    x = np.ascontiguousarray(views[0], np.float32)
    cls = np.asarray(views[1], np.int64).reshape(-1)
    if x.ndim != 2 or x.shape != (cls.size, n_inputs):
        raise LearningError(f"own_views must be (n, {n_inputs}) views and n labels "
                            f"(got {x.shape} and {cls.shape})")
    return x, cls
