"""Teachers that lie: the threat a student's trust checks are measured against.

A :class:`LyingLocalizer` wraps an honest localizer and changes its answers the way a broken
or hostile robot would. The questioner still runs honestly against it (the teacher's own
record builds the reply), so what reaches the student is exactly what such a robot would
sell. It exists to rehearse the student's defences (``owdl experiment --liar``,
``owdl peer teacher --lie``, the trust tests); docs/security.md, "A lying teacher", lists
what each mode does and what the student's checks find.

=========== ==========================================================================
mode        what the teacher answers
=========== ==========================================================================
shuffle     every class renamed: one fixed random permutation of all class ids
noise       confident random answers: a random class per question with most of the mass
poison      its answers relabelled as ``targets`` (the student's or an earlier
            teacher's places): each of its classes is mapped onto one target
partial     20 % of its answers (a fixed, question-determined share) renamed as in
            ``shuffle``; the rest honest
adaptive    ``poison``, except on questions whose first-ranked place is one of
            ``honest_on`` (questions anchored on the student's places): those are
            answered honestly, to pass checks asked there
=========== ==========================================================================

Every mode is deterministic per question (a hash of the question's bytes seeds what
varies), so asking the same question twice gives the same lie, as a real broken model would.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from owdl_mesh.errors import ConfigError
from owdl_mesh.localizers.base import Localizer, answers_from_probs
from owdl_mesh.spec import RANK_DEPTH

__all__ = ["LIE_MODES", "LyingLocalizer"]

#: The lie modes of :class:`LyingLocalizer` (``lazy``, an honest teacher trained on one
#: view per class, is made by the experiment, not by a wrapper).
LIE_MODES = ("shuffle", "noise", "poison", "partial", "adaptive")

_PARTIAL_SHARE = 0.2


def _row_hash(x: np.ndarray) -> np.ndarray:
    """A 64-bit hash per row of float32 ``x`` (FNV-style over its 32-bit words)."""
    words = np.ascontiguousarray(x, np.float32).view(np.uint32).astype(np.uint64)
    h = np.full(words.shape[0], 1469598103934665603, np.uint64)
    with np.errstate(over="ignore"):
        for j in range(words.shape[1]):
            h = (h ^ words[:, j]) * np.uint64(1099511628211)
    return h


class LyingLocalizer:
    """``inner``'s answers, changed as ``mode`` says (see the module's table).

    Parameters
    ----------
    inner:
        The honest localizer; it must offer ``probs`` (the lie is made on the map, then
        converted to the asked kind).
    mode:
        One of :data:`LIE_MODES`.
    classes:
        The teacher's own classes-in-charge (``poison``/``adaptive`` map them onto
        ``targets``).
    targets:
        The places ``poison`` relabels answers as (non-empty for ``poison``/``adaptive``).
    honest_on:
        The places on whose anchored questions ``adaptive`` answers honestly.
    seed:
        Seeds the permutation and the noise.
    """

    def __init__(self, inner: Localizer, mode: str, *, classes: Sequence[int] = (),
                 targets: Sequence[int] = (), honest_on: Sequence[int] = (), seed: int = 0) -> None:
        if mode not in LIE_MODES:
            raise ConfigError(f"lie mode must be one of {', '.join(LIE_MODES)} (got {mode!r})")
        if "probs" not in inner.kinds:
            raise ConfigError("a lying teacher needs an inner localizer that answers probs")
        if mode in ("poison", "adaptive") and (not targets or not classes):
            raise ConfigError(f"lie mode {mode!r} needs the teacher's classes and target places")
        self.inner = inner
        self.mode = mode
        self.n_inputs = int(inner.n_inputs)
        self.n_classes = int(inner.n_classes)
        self.rank_depth = int(getattr(inner, "rank_depth", RANK_DEPTH))
        self.kinds = frozenset(inner.kinds)
        self.meta = getattr(inner, "meta", None)
        self.seed = int(seed)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 71]))
        self._perm = rng.permutation(self.n_classes)
        # poison: each of the teacher's classes goes onto one target place (in turns)
        self._map = np.arange(self.n_classes)
        tgt = [int(t) for t in targets]
        for i, c in enumerate(int(c) for c in classes):
            if tgt:
                self._map[c] = tgt[i % len(tgt)]
        self._honest_on = np.zeros(self.n_classes, bool)
        self._honest_on[[int(c) for c in honest_on]] = True

    def _rename(self, p: np.ndarray, to: np.ndarray) -> np.ndarray:
        out = np.zeros_like(p)
        np.add.at(out.T, to, p.T)  # column c's mass moves to column to[c]
        return out

    def _noise(self, x: np.ndarray) -> np.ndarray:
        h = _row_hash(x)
        out = np.empty((x.shape[0], self.n_classes), np.float32)
        for i, v in enumerate(h):
            r = np.random.default_rng([self.seed, int(v) & 0x7FFFFFFF, int(v) >> 33])
            z = r.normal(size=self.n_classes) * 4.0
            z[r.integers(self.n_classes)] += 12.0
            e = np.exp(z - z.max())
            out[i] = e / e.sum()
        return out

    def probs(self, x: np.ndarray) -> np.ndarray:
        """The lying probability map for questions ``x`` (float32 ``(n, C)``)."""
        p = np.asarray(self.inner.answer(x, "probs"), np.float32)
        if self.mode == "shuffle":
            return self._rename(p, self._perm)
        if self.mode == "noise":
            return self._noise(x)
        if self.mode == "poison":
            return self._rename(p, self._map)
        if self.mode == "partial":
            lie = np.less(_row_hash(x) % np.uint64(1000), np.uint64(int(_PARTIAL_SHARE * 1000)))
            part: np.ndarray = p.copy()
            if lie.any():
                part[lie] = self._rename(p[lie], self._perm)
            return part
        # adaptive: honest where the question is anchored on a protected place
        honest = self._honest_on[np.argmax(x, axis=1)] if x.size else np.zeros(0, bool)
        out = self._rename(p, self._map)
        out[honest] = p[honest]
        return out

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        """Answers for questions ``x`` in ``kind``, as :meth:`Localizer.answer`.

        ``probs`` float32 ``(n, n_classes)``; ``ranks`` int32 ``(n, rank_depth)``; ``label``
        int32 ``(n,)``. Derived from the lying :meth:`probs`, so every kind tells the same lie.

        Raises
        ------
        KindUnavailable
            ``kind`` is not one of ``probs``, ``ranks``, ``label``.
        """
        out: np.ndarray = answers_from_probs(self.probs(x), kind, self.rank_depth)
        return out
