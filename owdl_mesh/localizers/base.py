"""What a teacher can be: the :class:`Localizer` protocol, docs/design.md §2.5.

Every localizer answers a batch of RRF vectors ``x`` (float32, shape ``(n, n_inputs)``) in
one of the answer kinds it offers:

=========  ==========================  ===============================================
kind       dtype / shape               meaning
=========  ==========================  ===============================================
``probs``  float32 ``(n, n_classes)``  class probability map P(c|x), rows sum to 1
``ranks``  int32 ``(n, rank_depth)``   class ids from most to least likely (top-r)
``label``  int32 ``(n,)``              top-1 class id
=========  ==========================  ===============================================

Class ids are global place classes (``0 .. n_classes-1``, a :class:`~owdl_mesh.places.PlaceGrid`
cell index). A neural teacher offers all three kinds; a retrieval engine offers ``ranks``
and ``label``; a minimal teacher offers only ``label``.

This module is numpy-only; torch lives in the concrete localizers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, cast, runtime_checkable

import numpy as np

from owdl_mesh import qkit
from owdl_mesh.errors import DataError, KindUnavailable
from owdl_mesh.spec import KINDS, MAX_QUESTION_ABS, RANK_DEPTH

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = [
    "DEFAULT_RANK_DEPTH", "Localizer", "answers_from_probs", "answers_from_ranking", "softmax",
    "top1", "validate_questions", "validate_answers", "ReplayBuffer",
]

#: How many places a ``ranks`` answer lists unless a localizer is made otherwise
#: (:data:`owdl_mesh.spec.RANK_DEPTH`, the protocol's value).
DEFAULT_RANK_DEPTH = RANK_DEPTH


@runtime_checkable
class Localizer(Protocol):
    """Anything that can localize. ``answer`` must be safe to call from any thread."""

    n_inputs: int
    n_classes: int
    kinds: frozenset[str]
    rank_depth: int

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        """Answers for questions ``x`` (validated float32 ``(n, n_inputs)``) in ``kind``."""
        ...


def validate_questions(x: object, n_inputs: int, *, field_name: str = "x",
                       max_rows: int | None = None) -> np.ndarray:
    """Questions as a float32 C-contiguous ``(n, n_inputs)`` array, or a clear DataError.

    Accepts a single vector ``(n_inputs,)`` as one row. Rejects other ranks, wrong widths,
    non-numeric dtypes, NaN/inf, values beyond ±:data:`~owdl_mesh.spec.MAX_QUESTION_ABS`,
    and more than ``max_rows`` rows.
    """
    a = np.asarray(x)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating)
                                 or np.issubdtype(a.dtype, np.integer)):
        raise DataError(f"{field_name} must be a numeric array (got dtype {a.dtype})")
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != n_inputs:
        got = np.shape(cast("ArrayLike", x))  # x is anything; np.shape reads its shape as numpy would
        raise DataError(f"{field_name} must have shape (n, {n_inputs}) (got {got})")
    if max_rows is not None and a.shape[0] > max_rows:
        raise DataError(f"{field_name} has {a.shape[0]} rows, more than the cap of {max_rows}")
    with np.errstate(over="ignore"):  # a float64 beyond float32 becomes inf, refused below
        a = np.ascontiguousarray(a, dtype=np.float32)
    # two passes that allocate nothing (np.abs would make a copy of the batch); NaN fails too
    if a.size and not (float(a.max()) <= MAX_QUESTION_ABS and float(a.min()) >= -MAX_QUESTION_ABS):
        bad_rows = ~np.isfinite(a).all(axis=1)
        if bad_rows.any():
            raise DataError(f"{field_name} contains NaN or infinite values ({int(bad_rows.sum())} row(s))")
        big = int((np.abs(a) > MAX_QUESTION_ABS).any(axis=1).sum())
        raise DataError(f"{field_name} has values beyond ±{MAX_QUESTION_ABS:g} ({big} row(s)); "
                        f"questions are reciprocal-rank vectors with values in [0, 1]")
    return a


def softmax(z: np.ndarray, *, inplace: bool = False) -> np.ndarray:
    """Row softmax ``exp(z - max z) / Σ exp(z - max z)`` of scores ``z`` (float ``(n, c)``);
    ``inplace`` computes it in ``z``'s own memory (same bits) and returns ``z``.

    Questions in the allowed range can still push a model's scores to ±inf (a small
    temperature, large weights): such rows are a :class:`~owdl_mesh.errors.DataError`
    (code ``data``) for every answer kind, computed with numpy's floating-point warnings
    off here, so hostile input never prints a RuntimeWarning (with host paths) on the
    teacher's stderr and never yields ranks or labels sorted from NaN.
    """
    with np.errstate(all="ignore"):
        if inplace:
            p: np.ndarray = np.subtract(z, z.max(axis=1, keepdims=True), out=z)
            np.exp(p, out=p)
            np.divide(p, p.sum(axis=1, keepdims=True), out=p)
        else:
            e = np.exp(z - z.max(axis=1, keepdims=True))
            p = e / e.sum(axis=1, keepdims=True)
        bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise DataError(f"the model's scores overflow for {int(bad.sum())} question row(s): "
                        "they are far outside the range it was trained on")
    return p


def answers_from_probs(probs: np.ndarray, kind: str, rank_depth: int = DEFAULT_RANK_DEPTH) -> np.ndarray:
    """Convert a probability map to the requested kind (ties: lower class id first)."""
    p = np.asarray(probs, dtype=np.float32)
    if kind == "probs":
        return np.ascontiguousarray(p)
    order = np.argsort(-p, axis=1, kind="stable")
    if kind == "ranks":
        return np.ascontiguousarray(order[:, :rank_depth].astype(np.int32))
    if kind == "label":
        return np.ascontiguousarray(order[:, 0].astype(np.int32))
    raise KindUnavailable(f"unknown answer kind {kind!r} (expected probs, ranks or label)")


def answers_from_ranking(ranking: np.ndarray, kind: str, rank_depth: int = DEFAULT_RANK_DEPTH) -> np.ndarray:
    """Convert rankings ``(n, r)`` to ``ranks`` or ``label`` answers."""
    r = np.asarray(ranking)
    if kind == "ranks":
        return np.ascontiguousarray(r[:, :rank_depth].astype(np.int32))
    if kind == "label":
        return np.ascontiguousarray(r[:, 0].astype(np.int32))
    raise KindUnavailable(f"a ranking cannot answer kind {kind!r} (only ranks, label)")


def top1(y: np.ndarray, kind: str) -> np.ndarray:
    """The top-1 class of each answer row, int64 ``(n,)`` (:func:`owdl_mesh.qkit.top1`, which
    questioners use too, with the kind checked)."""
    if kind not in KINDS:
        raise KindUnavailable(f"unknown answer kind {kind!r}")
    return qkit.top1(y, kind)


def validate_answers(y: object, kind: str, n: int, n_classes: int, rank_depth: int) -> np.ndarray:
    """Check answers of ``kind`` for ``n`` rows (what a localizer returned or a peer sent)."""
    a = np.asarray(y)
    if kind == "probs":
        if a.shape != (n, n_classes) or not np.issubdtype(a.dtype, np.floating):
            raise DataError(f"probs answers must be float ({n}, {n_classes}) (got {a.dtype} {a.shape})")
        # min/max allocate nothing and propagate NaN: a NaN, a negative or an inf fails
        if a.size and not (float(a.min()) >= 0 and float(a.max()) < math.inf):
            raise DataError("probs answers must be finite and non-negative")
        return np.ascontiguousarray(a, dtype=np.float32)
    if kind == "ranks":
        if a.ndim != 2 or a.shape[0] != n or not 1 <= a.shape[1] <= n_classes \
                or not np.issubdtype(a.dtype, np.integer):
            raise DataError(f"ranks answers must be int ({n}, r<= {n_classes}) (got {a.dtype} {a.shape})")
    elif kind == "label":
        if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
            raise DataError(f"label answers must be int ({n},) (got {a.dtype} {a.shape})")
    else:
        raise KindUnavailable(f"unknown answer kind {kind!r}")
    if a.size and (a.min() < 0 or a.max() >= n_classes):
        raise DataError(f"{kind} answers must be class ids in 0..{n_classes - 1}")
    return np.ascontiguousarray(a, dtype=np.int32)


@dataclass(frozen=True)
class ReplayBuffer:
    """R real training samples per class kept beside a model (non-data-free, docs/design.md §2.5).

    ``x`` float32 ``(m, n_inputs)``, ``cls`` int64 ``(m,)`` true classes. Entry ids are row
    indices. Build one with :meth:`from_samples`.
    """

    x: np.ndarray
    cls: np.ndarray
    _by_class: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.x.ndim != 2 or self.cls.shape != (self.x.shape[0],):
            raise DataError(f"replay buffer needs x (m, N) and cls (m,) (got {self.x.shape}, {self.cls.shape})")
        for c in np.unique(self.cls):
            self._by_class[int(c)] = np.flatnonzero(self.cls == c)

    @classmethod
    def from_samples(cls, x: np.ndarray, labels: np.ndarray, per_class: int,
                     seed: int = 0) -> ReplayBuffer:
        """Keep ``per_class`` samples of each class, chosen with a seeded generator."""
        rng = np.random.default_rng(seed)
        keep: list[np.ndarray] = []
        labels = np.asarray(labels, dtype=np.int64)
        for c in np.unique(labels):
            idx = np.flatnonzero(labels == c)
            keep.append(np.sort(rng.choice(idx, size=min(per_class, idx.size), replace=False)))
        sel = np.concatenate(keep) if keep else np.zeros(0, dtype=np.int64)
        return cls(np.ascontiguousarray(x[sel], dtype=np.float32), labels[sel])

    @property
    def classes(self) -> np.ndarray:
        """The classes with at least one kept sample, sorted, int64 ``(c,)``; a fresh array."""
        return np.array(sorted(self._by_class), dtype=np.int64)

    def ids_of_class(self, c: int) -> np.ndarray:
        """Entry ids (row indices into ``x``) of class ``c``, ascending, int64; empty when the
        buffer keeps none of it (never raises for an unknown class)."""
        return self._by_class.get(int(c), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.x.shape[0])
