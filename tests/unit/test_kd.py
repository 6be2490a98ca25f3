"""Hinton KD loss (golden values), soft targets per answer kind, balancing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from owdl_mesh.learning.kd import PseudoDataset, balance, kd_loss, soft_targets
from owdl_mesh.transfer.samples import SampleSet


def test_kd_loss_golden_value():
    # Worked by hand (τ = 2, α = 0.5):
    # row 0: log q_τ = [0.5, 0, -0.5] - ln(e^.5 + 1 + e^-.5) = [-0.680270, -1.180270, -1.680270]
    #        KL = Σ p ln p - Σ p ln q = -0.801819 + 0.880270 = 0.078451
    #        CE = ln(e + 1 + 1/e) - 1 = 0.407606 → 0.5·4·0.078451 + 0.5·0.407606 = 0.360705
    # row 1: no soft target → CE only = ln(2e^.5 + 1) - 0 = 1.458020
    z = torch.tensor([[1.0, 0.0, -1.0], [0.5, 0.5, 0.0]])
    p = torch.tensor([[0.7, 0.2, 0.1], [0.0, 0.0, 0.0]])
    loss = kd_loss(z, p, torch.tensor([True, False]), torch.tensor([0, 2]), tau=2.0, alpha=0.5)
    assert loss.item() == pytest.approx((0.360705 + 1.458020) / 2, abs=2e-6)


def test_kd_loss_alpha_zero_is_cross_entropy_and_zero_kl_when_matched():
    z = torch.tensor([[2.0, -1.0, 0.3]])
    y = torch.tensor([1])
    ce = torch.nn.functional.cross_entropy(z, y).item()
    p = torch.softmax(z / 3.0, dim=1)
    assert kd_loss(z, p, torch.tensor([True]), y, tau=3.0, alpha=0.0).item() == pytest.approx(ce, rel=1e-6)
    # α = 1 and the teacher equal to the student at τ: KL = 0
    assert kd_loss(z, p, torch.tensor([True]), y, tau=3.0, alpha=1.0).item() == pytest.approx(0.0, abs=1e-6)


def _set(kind, y, n_classes=4):
    n = len(y)
    return SampleSet(np.zeros((n, 3), np.float32), np.asarray(y), np.zeros(n, np.int64),
                     np.zeros(n, np.uint8), kind, n_classes)


def test_soft_targets_per_kind():
    probs = _set("probs", np.array([[0.64, 0.16, 0.16, 0.04]], np.float32))
    soft, has = soft_targets(probs, tau=2.0)
    # p^(1/2) = [.8, .4, .4, .2], sum 1.8
    assert has.tolist() == [True]
    np.testing.assert_allclose(soft[0], np.array([0.8, 0.4, 0.4, 0.2]) / 1.8, rtol=1e-6)
    ranks = _set("ranks", np.array([[2, 0]], np.int32))
    soft, has = soft_targets(ranks, tau=1.0)
    # reciprocal ranks: class 2 → 1, class 0 → 1/2; normalised by 1.5
    np.testing.assert_allclose(soft[0], [1 / 3, 0, 2 / 3, 0], rtol=1e-6)
    assert has.tolist() == [True]
    soft, has = soft_targets(_set("label", np.array([3], np.int32)), tau=2.0)
    assert has.tolist() == [False] and not soft.any()


def test_balance_oversamples_to_the_largest_class_and_keeps_every_row():
    cls = np.array([0] * 5 + [1] * 2 + [2])
    n = cls.size
    data = PseudoDataset(np.arange(n, dtype=np.float32)[:, None], cls, np.zeros((n, 3), np.float32),
                         np.zeros(n, bool), np.zeros(n, np.uint8))
    out = balance(data, np.random.default_rng(0))
    assert out.per_class_counts() == {0: 5, 1: 5, 2: 5}
    assert set(out.x[:, 0].tolist()) == set(range(n))
    assert math.isclose(len(out), 15)


def test_kd_loss_row_weights():
    z = torch.tensor([[1.0, 0.0, -1.0], [0.5, 0.5, 0.0]])
    p = torch.zeros(2, 3)
    has = torch.tensor([False, False])
    y = torch.tensor([0, 2])
    ce = torch.nn.functional.cross_entropy(z, y, reduction="none")
    w = torch.tensor([3.0, 1.0])
    got = kd_loss(z, p, has, y, tau=2.0, alpha=0.5, weight=w).item()
    assert got == pytest.approx(float((3 * ce[0] + ce[1]) / 2), rel=1e-6)


def test_distil_weighs_each_row_by_the_pseudo_datasets_weight():
    from owdl_mesh.learning.config import LearningConfig
    from owdl_mesh.learning.kd import distil

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    # one ambiguous region: the pseudo-dataset labels it 1 three times as often as 0
    x = (0.5 + 0.05 * rng.random((80, 8))).astype(np.float32)
    cls = np.array([1] * 60 + [0] * 20)
    n = cls.size
    data = PseudoDataset(x, cls, np.zeros((n, 3), np.float32), np.zeros(n, bool), np.zeros(n, np.uint8))
    cfg = LearningConfig(hidden=16, epochs=30, batch_size=16, lr=1e-2)

    def share0(model):
        return float((model.predict(x) == 0).mean())

    plain, _ = distil(data, cfg, n_inputs=8, n_classes=3, seed=0)
    assert share0(plain) < 0.5
    # the rows labelled 1 weighted down to a fifth: class 0 wins the region
    weighted = PseudoDataset(data.x, data.cls, data.soft, data.has_soft, data.origin,
                             np.where(cls == 1, 0.2, 1.0).astype(np.float32))
    held, _ = distil(weighted, cfg, n_inputs=8, n_classes=3, seed=0)
    assert share0(held) > 0.5


@pytest.mark.parametrize("power", [0.5, 1.0, 2.0, 4.0])
@pytest.mark.parametrize("tau", [1.0, 2.0, 4.0])
def test_rank_soft_targets_sum_to_one_fall_with_rank_and_sharpen_with_the_power(power, tau):
    rng = np.random.default_rng(0)
    r = np.stack([rng.permutation(12)[:10] for _ in range(5)])
    s = SampleSet(np.zeros((5, 3), np.float32), r.astype(np.int32), r[:, 0], np.zeros(5, np.uint8),
                  "ranks", 12)
    soft, has = soft_targets(s, tau=tau, rank_power=power)
    assert soft.shape == (5, 12) and has.all() and np.isfinite(soft).all()
    np.testing.assert_allclose(soft.sum(axis=1), 1.0, rtol=1e-6)
    by_rank = np.take_along_axis(soft, r, axis=1)
    assert (np.diff(by_rank, axis=1) < 0).all()  # strictly falling with the rank
    assert (np.delete(soft, r[0], axis=1)[0] == 0).all()  # unranked classes get nothing
    # p_c ∝ rank^(−power/τ) after softening
    want = np.arange(1, 11) ** (-power / tau)
    np.testing.assert_allclose(by_rank[0], want / want.sum(), rtol=1e-5)
    sharper, _ = soft_targets(s, tau=tau, rank_power=2 * power)
    assert (sharper[np.arange(5), r[:, 0]] > soft[np.arange(5), r[:, 0]]).all()


def test_rank_power_one_is_the_reciprocal_rank_target():
    r = np.array([[2, 0, 3]], np.int32)
    s = SampleSet(np.zeros((1, 3), np.float32), r, np.array([2]), np.zeros(1, np.uint8), "ranks", 4)
    np.testing.assert_array_equal(soft_targets(s, tau=2.0)[0], soft_targets(s, tau=2.0, rank_power=1.0)[0])
