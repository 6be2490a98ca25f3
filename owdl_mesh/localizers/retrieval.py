"""An image-retrieval teacher (docs/design.md §2.5): nearest stored RRF descriptors, ranks only.

It stores the RRF descriptors of its training views with their classes and answers a
question ``x`` with the classes ranked by their best cosine similarity to ``x``:

    score(c | x) = max_{i : cls_i = c} <x, d_i> / (|x| |d_i|)

classes with no stored view rank last (by class id). It offers ``ranks`` and ``label`` —
a retrieval engine has no calibrated probability map — and cannot be trained by gradient
(:meth:`add` only appends descriptors).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from owdl_mesh.errors import ConfigError, KindUnavailable
from owdl_mesh.localizers.base import DEFAULT_RANK_DEPTH, answers_from_ranking, validate_questions

__all__ = ["RetrievalLocalizer", "LabelOnlyLocalizer"]


class RetrievalLocalizer:
    """Nearest-neighbour class ranking over stored descriptors ``(m, n_inputs)``.

    Parameters
    ----------
    descriptors: float ``(m, n_inputs)`` RRF vectors of the training views.
    cls: int ``(m,)`` global class of each view.
    n_classes: size of the global class space.
    rank_depth: length r of ``ranks`` answers.
    feature_space: the digest of the feature space its descriptors live in (shown on its card;
        :mod:`owdl_mesh.perception.feature_space`).
    """

    kinds = frozenset({"ranks", "label"})
    _classes: np.ndarray  # the classes present, sorted; set by add()
    _starts: np.ndarray  # first column of each class in _d (for reduceat); set by add()

    def __init__(self, descriptors: Any, cls: Any, n_classes: int = 100, *,
                 rank_depth: int = DEFAULT_RANK_DEPTH, feature_space: str | None = None) -> None:
        self.feature_space = feature_space
        d = np.asarray(descriptors, dtype=np.float32)
        if d.ndim != 2 or d.shape[0] == 0:
            raise ConfigError(f"descriptors must be a non-empty (m, N) array (got {d.shape})")
        self.n_inputs = int(d.shape[1])
        self.n_classes = int(n_classes)
        self.rank_depth = min(int(rank_depth), self.n_classes)
        self._lock = threading.Lock()
        self._d = np.zeros((0, self.n_inputs), np.float32)
        self._cls = np.zeros(0, np.int64)
        self.add(d, cls)

    def add(self, descriptors: Any, cls: Any) -> None:
        """Append views (the only way a retrieval engine learns)."""
        d = validate_questions(descriptors, self.n_inputs, field_name="descriptors")
        c = np.asarray(cls, dtype=np.int64).reshape(-1)
        if c.shape != (d.shape[0],) or (c.size and (c.min() < 0 or c.max() >= self.n_classes)):
            raise ConfigError(f"cls must be ({d.shape[0]},) class ids in 0..{self.n_classes - 1}")
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        d = d / np.maximum(norm, 1e-12)
        with self._lock:
            allc = np.concatenate([self._cls, c])
            alld = np.concatenate([self._d, d])
            order = np.argsort(allc, kind="stable")  # group columns by class for reduceat
            self._cls, self._d = allc[order], np.ascontiguousarray(alld[order])
            self._classes, self._starts = np.unique(self._cls, return_index=True)

    @property
    def classes(self) -> np.ndarray:
        """The classes with at least one stored descriptor, sorted, int64; a copy."""
        classes: np.ndarray = self._classes.copy()
        return classes

    def __len__(self) -> int:
        return int(self._d.shape[0])

    def scores(self, x: Any) -> np.ndarray:
        """Per-class best cosine similarity, float32 ``(n, n_classes)``; -inf for absent classes."""
        q = validate_questions(x, self.n_inputs)
        q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        with self._lock:
            sim = q @ self._d.T
            best = np.maximum.reduceat(sim, self._starts, axis=1) if sim.shape[0] else \
                np.zeros((0, self._classes.size), np.float32)
            out = np.full((q.shape[0], self.n_classes), -np.inf, np.float32)
            out[:, self._classes] = best
        return out

    def ranking(self, x: Any) -> np.ndarray:
        """Classes from best to worst, int64 ``(n, n_classes)`` (ties: lower id first)."""
        return np.argsort(-self.scores(x), axis=1, kind="stable")

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        """Answers for questions ``x`` in ``kind`` from :meth:`ranking`: ``ranks`` int32
        ``(n, rank_depth)`` or ``label`` int32 ``(n,)``; a ranking has no probabilities.

        Raises
        ------
        KindUnavailable
            ``kind`` is not in ``self.kinds`` (``probs`` never is).
        """
        if kind not in self.kinds:
            raise KindUnavailable(f"a retrieval engine offers {sorted(self.kinds)}, not {kind!r}")
        return answers_from_ranking(self.ranking(x)[:, :self.rank_depth], kind, self.rank_depth)


class LabelOnlyLocalizer:
    """Wraps any localizer and offers only its top-1 ``label`` (the poorest teacher)."""

    kinds = frozenset({"label"})

    def __init__(self, inner: Any) -> None:
        if "label" not in inner.kinds:
            raise ConfigError(f"the wrapped localizer offers no labels (offers {sorted(inner.kinds)})")
        self.inner = inner
        self.n_inputs = int(inner.n_inputs)
        self.n_classes = int(inner.n_classes)
        self.rank_depth = int(getattr(inner, "rank_depth", DEFAULT_RANK_DEPTH))
        self.meta = getattr(inner, "meta", None)  # its lineage and feature space are the inner's

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        """The wrapped localizer's ``label`` answers, int32 ``(n,)``.

        Raises
        ------
        KindUnavailable
            ``kind`` is anything but ``label``.
        """
        if kind != "label":
            raise KindUnavailable(f"this teacher answers only 'label', not {kind!r}")
        labels: np.ndarray = self.inner.answer(x, "label")
        return labels
