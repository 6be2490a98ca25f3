"""The GCN embedding (docs/design.md §2.3): sum aggregation, batching, determinism, learning."""

import numpy as np
import pytest
import torch

from owdl_mesh.errors import DataError
from owdl_mesh.perception.gcn import GCN, collate, predict_probs, train_gcn
from owdl_mesh.perception.scene_graph import PackedGraphs, SceneGraph


def graphs_fixture():
    return [
        SceneGraph(np.array([3, 40, 100]), np.array([[0, 1], [1, 2]])),
        SceneGraph(np.array([7]), np.zeros((0, 2))),
        SceneGraph(np.zeros(0), np.zeros((0, 2))),           # no nodes: pools to zeros
        SceneGraph(np.array([0, 188, 5, 5]), np.array([[0, 3], [1, 2], [2, 3]])),
    ]


def dense_reference(model: GCN, g: SceneGraph) -> torch.Tensor:
    """h_l = ReLU(W_l (A h_{l-1}) + b_l), mean pool, FC — with a dense adjacency matrix."""
    n = g.n_nodes
    if n == 0:
        return model.head(torch.zeros(1, model.width))[0]
    a = torch.zeros(n, n)
    for i, j in g.edges.tolist():
        a[i, j] = a[j, i] = 1.0
    if model.self_loops:
        a = a + torch.eye(n)
    h = torch.nn.functional.one_hot(torch.from_numpy(g.node_codes), 189).float()
    for fc in model.layers:
        h = torch.relu(fc(a @ h))
    return model.head(h.mean(0, keepdim=True))[0]


@pytest.mark.parametrize("self_loops", [False, True])
def test_batched_forward_matches_dense_sum_aggregation(self_loops):
    torch.manual_seed(0)
    model = GCN(5, width=16, layers=2, self_loops=self_loops)
    gs = graphs_fixture()
    batch = collate(PackedGraphs.from_list(gs), np.arange(len(gs)))
    with torch.no_grad():
        out = model(batch)
        for i, g in enumerate(gs):
            assert torch.allclose(out[i], dense_reference(model, g), atol=1e-5)


def test_predict_probs_shape_and_softmax():
    torch.manual_seed(0)
    model = GCN(7, width=8)
    p = predict_probs(model, graphs_fixture(), batch_size=3)
    assert p.shape == (4, 7) and p.dtype == np.float32
    assert np.allclose(p.sum(1), 1.0, atol=1e-5)


def separable(n_per=12, seed=0):
    rng = np.random.default_rng(seed)
    gs, y = [], []
    for c in range(4):
        for _ in range(n_per):
            k = int(rng.integers(2, 5))
            codes = np.full(k, 10 * c) + rng.integers(0, 3, k)
            edges = np.array([[i, i + 1] for i in range(k - 1)])
            gs.append(SceneGraph(codes, edges))
            y.append(c)
    return gs, np.array(y)


def test_training_is_deterministic_and_learns():
    gs, y = separable()
    m1 = train_gcn(gs, y, 4, epochs=15, width=32, lr=1e-2, seed=5)
    m2 = train_gcn(gs, y, 4, epochs=15, width=32, lr=1e-2, seed=5)
    for a, b in zip(m1.state_dict().values(), m2.state_dict().values()):
        assert torch.equal(a, b)
    acc = (predict_probs(m1, gs).argmax(1) == y).mean()
    assert acc == 1.0
    m3 = train_gcn(gs, y, 4, epochs=1, width=32, seed=6)
    assert not torch.equal(m1.head.weight, m3.head.weight)


def test_training_rejects_bad_labels():
    gs, y = separable(2)
    with pytest.raises(DataError, match="one entry per graph"):
        train_gcn(gs, y[:-1], 4, epochs=1)
    with pytest.raises(DataError, match="cls must be in 0..3"):
        train_gcn(gs, y + 1, 4, epochs=1)
