"""RRF, k-hot RRF and random RR questions (docs/design.md §2.4)."""

import numpy as np

from owdl_mesh.perception.rrf import khot_rrf, random_rr, rrf


def test_rrf_is_reciprocal_rank_with_index_tie_break():
    p = np.array([[0.1, 0.5, 0.1, 0.3]])
    assert np.allclose(rrf(p), [[1 / 3, 1, 1 / 4, 1 / 2]])
    assert np.allclose(khot_rrf(p, k=2), [[0, 1, 0, 1 / 2]])


def test_random_rr_has_k_distinct_ranks():
    x = random_rr(np.random.default_rng(0), 50, n_classes=100, k=10)
    assert x.shape == (50, 100) and x.dtype == np.float32
    for row in x:
        assert np.allclose(np.sort(row[row > 0])[::-1], 1 / np.arange(1, 11))
