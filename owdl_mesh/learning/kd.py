"""Hinton knowledge distillation of a pseudo-dataset into a new student MLP (docs/design.md §4).

Loss of one sample with soft target ``p`` (teacher probabilities), student logits ``z``
and pseudo label ``y`` (Hinton, Vinyals, Dean 2015; the paper's step 4)::

    p_τ = softmax(log p / τ)          (= p^(1/τ) / Σ p^(1/τ): the teacher softened at τ)
    q_τ = softmax(z / τ)
    L   = α · τ² · KL(p_τ ‖ q_τ) + (1 − α) · CE(softmax(z), y)

``τ²`` keeps the soft term's gradient scale independent of τ. Defaults τ = 2, α = 0.5
(:class:`~owdl_mesh.learning.config.LearningConfig`; the paper gives none).

Fallbacks for poorer answer kinds (documented choice, not the paper's):

- ``ranks``: the soft target is ``p_c ∝ rank(c)^(−γ)`` over the r ranked classes (0
  elsewhere), then softened at τ as above; γ is ``LearningConfig.rank_power``, 16 by
  default: nearly all the mass on the teacher's rank 1. The reciprocal ranks (γ = 1, the
  RRF's own shape) kept about a fifth of it on rank 1 after softening and cost 14.6
  points of top-1 with a retrieval teacher at T = 1 (validation; docs/results.md, "Every
  teacher kind at T = 1");
- ``label``: no soft target; the row's loss is ``CE(softmax(z), y)`` with weight 1.

The pseudo label ``y`` of every row is the class the sample stands for (``SampleSet.cls``:
the teacher's top-1, or the true class of a replay sample).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from owdl_mesh.errors import LearningError
from owdl_mesh.learning.config import LearningConfig
from owdl_mesh.localizers.mlp import MLPLocalizer, seeded_generator
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["kd_loss", "soft_targets", "PseudoDataset", "ORIGIN_TEACHER", "ORIGIN_SELF",
           "balance", "distil"]

ORIGIN_TEACHER = 0
ORIGIN_SELF = 1


def kd_loss(student_logits: torch.Tensor, soft: torch.Tensor, has_soft: torch.Tensor,
            labels: torch.Tensor, *, tau: float, alpha: float,
            weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean KD loss over a batch (formula in the module docstring).

    Parameters
    ----------
    student_logits: float ``(n, C)`` raw student outputs ``z``.
    soft: float ``(n, C)`` teacher soft targets already at temperature τ (rows sum to 1;
        ignored where ``has_soft`` is false).
    has_soft: bool ``(n,)``; rows without soft targets use hard CE alone.
    labels: int64 ``(n,)`` pseudo labels.
    weight: float ``(n,)`` per-row weights (None: all 1); the result is ``mean(w · L)``.
    """
    ce = nn.functional.cross_entropy(student_logits, labels, reduction="none")
    log_q = nn.functional.log_softmax(student_logits / tau, dim=1)
    # KL(p‖q) = Σ p (log p − log q); the 0·log 0 terms are 0 by convention (xlogy does this).
    kl = (torch.special.xlogy(soft, soft) - soft * log_q).sum(dim=1)
    per_row = torch.where(has_soft, alpha * tau * tau * kl + (1.0 - alpha) * ce, ce)
    if weight is not None:
        per_row = per_row * weight
    return per_row.mean()


def soft_targets(samples: SampleSet, tau: float, *,
                 rank_power: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Soft targets at temperature τ for a sample set: ``(soft (n, C) float32, has_soft (n,) bool)``.

    ``probs`` → ``p^(1/τ)`` normalised; ``ranks`` → ``p_c ∝ rank(c)^(−rank_power)`` over
    the ranked classes, softened likewise (``rank_power`` 1: normalised reciprocal ranks);
    ``label`` → zeros and ``has_soft`` false (see the module docstring). Every row with
    ``has_soft`` true sums to 1 and is finite.
    """
    n, c = len(samples), samples.n_classes
    if samples.kind == "label":
        return np.zeros((n, c), np.float32), np.zeros(n, bool)
    if samples.kind == "probs":
        p = np.asarray(samples.y, np.float64)
    elif samples.kind == "ranks":
        r = np.asarray(samples.y, np.int64)
        p = np.zeros((n, c), np.float64)
        w_rank = np.power(np.arange(1, r.shape[1] + 1, dtype=np.float64), -rank_power)
        np.put_along_axis(p, r, w_rank[None, :].repeat(n, axis=0), axis=1)
    else:  # SampleSet validated the kind already
        raise LearningError(f"unknown answer kind {samples.kind!r}")
    pt = np.power(np.clip(p, 0.0, None), 1.0 / tau)
    s = pt.sum(axis=1, keepdims=True)
    ok = s[:, 0] > 0
    pt = np.where(ok[:, None], pt / np.where(s > 0, s, 1.0), 0.0)
    return pt.astype(np.float32), ok


@dataclass(frozen=True)
class PseudoDataset:
    """A student's training set of one stage.

    ``x`` float32 ``(n, N)``; ``cls`` int64 ``(n,)`` pseudo labels; ``soft`` float32
    ``(n, C)`` soft targets at τ (zeros where ``has_soft`` is false); ``origin`` uint8
    ``(n,)``: :data:`ORIGIN_TEACHER` (bought from a teacher) or :data:`ORIGIN_SELF`
    (cost-free replay of the previous student); ``weight`` float32 ``(n,)`` each row's loss
    weight (``None``: all 1; a down-weighted teacher's rows carry its reliability).
    """

    x: np.ndarray
    cls: np.ndarray
    soft: np.ndarray
    has_soft: np.ndarray
    origin: np.ndarray
    weight: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @classmethod
    def from_samples(cls, samples: SampleSet, tau: float, origin: int,
                     weight: float = 1.0, *, rank_power: float = 1.0) -> PseudoDataset:
        """Rows for bought or replayed ``samples``: soft targets at temperature ``tau`` where
        the answers carry probabilities or ranks, every row tagged ``origin``
        (:data:`ORIGIN_TEACHER` or :data:`ORIGIN_SELF`) and weighted ``weight`` (``None``
        stored for 1, so an all-honest set costs no weight array); ``rank_power`` shapes
        the soft targets of ``ranks`` answers (:func:`soft_targets`)."""
        soft, has = soft_targets(samples, tau, rank_power=rank_power)
        w = None if weight == 1.0 else np.full(len(samples), weight, np.float32)
        return cls(samples.x, samples.cls, soft, has, np.full(len(samples), origin, np.uint8), w)

    @classmethod
    def concat(cls, parts: list[PseudoDataset]) -> PseudoDataset:
        """The rows of ``parts`` in order, empty parts skipped; a weight array (1 where a
        part had none) only if some part is weighted.

        Raises
        ------
        LearningError
            Every part is empty: there is nothing to distil.
        """
        parts = [p for p in parts if len(p)]
        if not parts:
            raise LearningError("the pseudo-dataset is empty: nothing to distil")
        arrays = [np.concatenate([getattr(p, f) for p in parts])
                  for f in ("x", "cls", "soft", "has_soft", "origin")]
        weight = None
        if any(p.weight is not None for p in parts):
            weight = np.concatenate([p.weight if p.weight is not None
                                     else np.ones(len(p), np.float32) for p in parts])
        return cls(arrays[0], arrays[1], arrays[2], arrays[3], arrays[4], weight)

    def take(self, index: np.ndarray) -> PseudoDataset:
        """The rows at ``index`` (any numpy index: ints, repeats allowed, or a bool mask)."""
        return PseudoDataset(self.x[index], self.cls[index], self.soft[index], self.has_soft[index],
                             self.origin[index], None if self.weight is None else self.weight[index])

    def per_class_counts(self) -> dict[int, int]:
        """Rows per pseudo-label class, only classes present, ascending."""
        u, c = np.unique(self.cls, return_counts=True)
        return {int(a): int(b) for a, b in zip(u, c)}

    @property
    def classes(self) -> tuple[int, ...]:
        """The pseudo-label classes present, sorted."""
        return tuple(int(c) for c in np.unique(self.cls))


def balance(data: PseudoDataset, rng: np.random.Generator) -> PseudoDataset:
    """Class-balanced copy: every class oversampled (with replacement) to the largest count.

    A class keeps all its own rows and gains ``max_count − count`` rows drawn uniformly
    from them, so no sample is dropped and every class weighs the same in the loss.
    """
    if not len(data):
        return data
    classes, counts = np.unique(data.cls, return_counts=True)
    target = int(counts.max())
    idx = [np.arange(len(data))]
    for c, n in zip(classes, counts):
        if n < target:
            rows = np.flatnonzero(data.cls == c)
            idx.append(rng.choice(rows, size=target - int(n), replace=True))
    return data.take(np.concatenate(idx))


def distil(data: PseudoDataset, config: LearningConfig, *, n_inputs: int, n_classes: int,
           seed: int) -> tuple[MLPLocalizer, list[float]]:
    """Train a **new** student MLP on ``data`` with :func:`kd_loss`; returns it and epoch losses.

    Adam, ``config.epochs`` passes in minibatches of ``config.batch_size`` (at most
    ``config.max_steps`` steps when set). Deterministic for ``seed`` and a fixed thread
    count. ``meta.classes`` of the result are the classes of ``data``; each row's loss is
    weighted by ``data.weight`` when it has one.
    """
    if not len(data):
        raise LearningError("the pseudo-dataset is empty: nothing to distil")
    if data.x.shape[1] != n_inputs or data.soft.shape[1] != n_classes:
        raise LearningError(f"pseudo-dataset shape {data.x.shape}/{data.soft.shape} does not fit "
                            f"a student of {n_inputs} inputs and {n_classes} classes")
    student = MLPLocalizer(n_inputs, n_classes, config.hidden, seed=seed)
    net = student.net
    x = torch.from_numpy(np.ascontiguousarray(data.x, np.float32))
    y = torch.from_numpy(np.ascontiguousarray(data.cls, np.int64))
    soft = torch.from_numpy(np.ascontiguousarray(data.soft, np.float32))
    has = torch.from_numpy(np.ascontiguousarray(data.has_soft, bool))
    w_row = (None if data.weight is None
             else torch.from_numpy(np.ascontiguousarray(data.weight, np.float32)))
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    g = seeded_generator(seed + 1)
    n, bs = len(data), config.batch_size
    steps, losses = 0, []
    net.train()
    try:
        for _ in range(config.epochs):
            perm = torch.randperm(n, generator=g)
            total = 0.0
            for i in range(0, n, bs):
                b = perm[i:i + bs]
                loss = kd_loss(net(x[b]), soft[b], has[b], y[b], tau=config.tau, alpha=config.alpha,
                               weight=None if w_row is None else w_row[b])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * b.numel()
                steps += 1
                if config.max_steps and steps >= config.max_steps:
                    break
            losses.append(total / n)
            if config.max_steps and steps >= config.max_steps:
                break
    finally:
        net.eval()
    if not np.isfinite(losses).all():
        raise LearningError(f"distillation diverged (epoch losses {losses})")
    student.meta = student.meta.evolve(classes=data.classes, step="distil")
    return student, losses
