"""A tiny numpy localizer: softmax over negative distances to one prototype per class.

Small and deterministic, it is the "known teacher" of unit tests, sandbox tests and mesh
tests (no torch needed), and a reasonable stand-in for a cheap on-board classifier.
"""

from __future__ import annotations

import numpy as np

from owdl_mesh.localizers.base import DEFAULT_RANK_DEPTH, answers_from_probs, softmax, validate_questions
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.spec import KINDS, RRF_K

__all__ = ["PrototypeLocalizer"]


class PrototypeLocalizer:
    """``P(c|x) ∝ exp(-||x - μ_c||² / t)`` over classes ``classes`` (others get 0 mass).

    Parameters
    ----------
    prototypes: float32 ``(len(classes), n_inputs)`` class centres.
    classes: the global class id of each prototype.
    n_classes: size of the global class space.
    temperature: softness ``t`` of the softmax.
    kinds: answer kinds offered (default all three).
    """

    def __init__(self, prototypes: np.ndarray, classes: np.ndarray, n_classes: int,
                 temperature: float = 0.5, kinds: frozenset[str] = frozenset(KINDS),
                 rank_depth: int = DEFAULT_RANK_DEPTH) -> None:
        self.prototypes = np.ascontiguousarray(prototypes, dtype=np.float32)
        self.classes = np.asarray(classes, dtype=np.int64)
        self.n_inputs = int(self.prototypes.shape[1])
        self.n_classes = int(n_classes)
        self.temperature = float(temperature)
        self.kinds = frozenset(kinds)
        self.rank_depth = int(rank_depth)

    @classmethod
    def random(cls, classes: np.ndarray, n_classes: int = 100, n_inputs: int = 100, k: int = RRF_K,
               seed: int = 0, *, temperature: float = 0.5, kinds: frozenset[str] = frozenset(KINDS),
               rank_depth: int = DEFAULT_RANK_DEPTH) -> PrototypeLocalizer:
        """Prototypes that are random k-hot RR vectors (seeded); the rest as in the constructor."""
        rng = np.random.default_rng(seed)
        protos = random_rr(rng, len(classes), n_inputs, k)
        return cls(protos, np.asarray(classes), n_classes, temperature=temperature, kinds=kinds,
                   rank_depth=rank_depth)

    def probs(self, x: np.ndarray) -> np.ndarray:
        """Softmax over the known classes of -squared distance / ``temperature``, float32
        ``(n, n_classes)``; classes without a prototype get 0, rows sum to 1.

        Raises
        ------
        DataError
            ``x`` is not a finite numeric ``(n, n_inputs)`` array (see ``validate_questions``).
        """
        q = validate_questions(x, self.n_inputs)
        with np.errstate(over="ignore"):  # an inf distance is refused by softmax
            d = ((q[:, None, :] - self.prototypes[None, :, :]) ** 2).sum(axis=2)
            z = -d / self.temperature
        p_local = softmax(z)
        p = np.zeros((q.shape[0], self.n_classes), dtype=np.float32)
        p[:, self.classes] = p_local
        return p

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        """Answers for questions ``x`` in ``kind``, as :meth:`Localizer.answer`.

        ``probs`` float32 ``(n, n_classes)``; ``ranks`` int32 ``(n, rank_depth)``; ``label``
        int32 ``(n,)``. Derived from :meth:`probs` (ties: lower class id first).

        Raises
        ------
        KindUnavailable
            ``kind`` is not in ``self.kinds``.
        """
        if kind not in self.kinds:
            from owdl_mesh.errors import KindUnavailable

            raise KindUnavailable(f"this localizer offers {sorted(self.kinds)}, not {kind!r}")
        return answers_from_probs(self.probs(x), kind, self.rank_depth)
