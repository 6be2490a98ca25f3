"""The GCN embedding, docs/design.md §2.3, in plain PyTorch.

Per layer ``l = 1..L``: every node sums its neighbours' features (SUM aggregation over the
undirected scene-graph edges, ``index_add_``), then one fully connected layer and ReLU::

    h_v^(l) = ReLU(W_l · Σ_{u ∈ N(v)} h_u^(l-1) + b_l)        (+ h_v^(l-1) with self_loops)

``h^(0)`` is the 189-dim one-hot node code. Then mean-pool the nodes of each graph, one FC
to the place classes and softmax: ``P(c | view)``. A graph with no nodes pools to zeros.
Defaults (the paper gives none; from the same lab's public code): ``L = 2``, width 256,
no self-loops, Adam lr 1e-3, batch 32. Deterministic on CPU for a given seed.

Torch is imported here only; the rest of :mod:`owdl_mesh.perception` stays numpy-only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from owdl_mesh.errors import ConfigError, DataError
from owdl_mesh.perception.scene_graph import N_CODES, PackedGraphs, SceneGraph

__all__ = ["GCN", "GraphBatch", "collate", "train_gcn", "predict_probs", "predict_logits"]


class GraphBatch:
    """Graphs of a batch merged into one disconnected graph (tensors on CPU).

    ``codes`` (n_nodes,) long; ``src``/``dst`` (2·n_edges,) long — both directions of every
    edge; ``graph_of`` (n_nodes,) long; ``n_graphs``.
    """

    __slots__ = ("codes", "src", "dst", "graph_of", "n_graphs")

    def __init__(self, codes: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
                 graph_of: torch.Tensor, n_graphs: int) -> None:
        self.codes, self.src, self.dst, self.graph_of, self.n_graphs = (
            codes, src, dst, graph_of, n_graphs)


def _ranges(ptr: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated ``arange(ptr[i], ptr[i+1])`` for i in idx, and the batch position of each."""
    starts, ends = ptr[idx], ptr[idx + 1]
    lens = ends - starts
    pos = np.repeat(np.arange(len(idx)), lens)
    offs = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens)
    return starts[pos] + offs, pos


def _as_packed(graphs: PackedGraphs | Sequence[SceneGraph]) -> PackedGraphs:
    if isinstance(graphs, PackedGraphs):
        return graphs
    if len(graphs) and not all(isinstance(g, SceneGraph) for g in graphs):
        raise DataError("graphs must be SceneGraph objects or a PackedGraphs")
    return PackedGraphs.from_list(list(graphs))


def collate(graphs: PackedGraphs, idx: np.ndarray) -> GraphBatch:
    """Merge graphs ``idx`` of a packed set into one :class:`GraphBatch`."""
    idx = np.asarray(idx, dtype=np.int64)
    nodes, node_pos = _ranges(graphs.node_ptr, idx)
    counts = graphs.node_ptr[idx + 1] - graphs.node_ptr[idx]
    base = np.cumsum(counts) - counts  # first node of each graph in the batch
    eidx, epos = _ranges(graphs.edge_ptr, idx)
    e = graphs.edges[eidx].astype(np.int64) + base[epos][:, None]
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    return GraphBatch(torch.from_numpy(graphs.node_codes[nodes].astype(np.int64)),
                      torch.from_numpy(src), torch.from_numpy(dst),
                      torch.from_numpy(node_pos.astype(np.int64)), len(idx))


class GCN(nn.Module):
    """Scene-graph classifier: L × (SUM-aggregate → FC → ReLU), mean pool, FC.

    ``forward`` returns logits ``(n_graphs, n_classes)``; :func:`predict_probs` applies softmax.
    """

    def __init__(self, n_classes: int, *, width: int = 256, layers: int = 2,
                 self_loops: bool = False, n_codes: int = N_CODES) -> None:
        super().__init__()
        if n_classes < 1 or width < 1 or layers < 1:
            raise ConfigError(
                f"GCN needs n_classes, width, layers >= 1 (got {n_classes}, {width}, {layers})")
        self.n_classes, self.width, self.n_layers = n_classes, width, layers
        self.self_loops, self.n_codes = self_loops, n_codes
        dims = [n_codes] + [width] * layers
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.head = nn.Linear(width, n_classes)

    def hparams(self) -> dict[str, Any]:
        """The constructor's arguments by name: ``GCN(**g.hparams())`` builds the same shape
        (saved beside the weights so a file can be loaded back)."""
        return {"n_classes": self.n_classes, "width": self.width, "layers": self.n_layers,
                "self_loops": self.self_loops, "n_codes": self.n_codes}

    def forward(self, batch: GraphBatch) -> torch.Tensor:
        """Class logits ``(batch.n_graphs, n_classes)``, float32: one-hot node codes, message
        passing over both directions of each edge, mean-pooled per graph (an empty graph
        pools to zeros) and a linear head."""
        n = batch.codes.shape[0]
        h = torch.zeros(n, self.n_codes)
        if n:
            h[torch.arange(n), batch.codes] = 1.0
        for fc in self.layers:
            agg = torch.zeros_like(h).index_add_(0, batch.dst, h[batch.src])
            if self.self_loops:
                agg = agg + h
            h = torch.relu(fc(agg))
        pooled = torch.zeros(batch.n_graphs, h.shape[1]).index_add_(0, batch.graph_of, h)
        count = torch.bincount(batch.graph_of, minlength=batch.n_graphs).clamp_min(1)
        logits: torch.Tensor = self.head(pooled / count[:, None].to(h.dtype))
        return logits


def train_gcn(graphs: PackedGraphs | Sequence[SceneGraph], cls: np.ndarray, n_classes: int,
              *, epochs: int = 20, width: int = 256, layers: int = 2, self_loops: bool = False,
              lr: float = 1e-3, batch_size: int = 32, seed: int = 0,
              progress: bool = False) -> GCN:
    """Train a :class:`GCN` with Adam and cross-entropy on ``(graphs, cls)``.

    Deterministic on CPU: parameters are initialised under ``torch.manual_seed(seed)`` and
    batches are shuffled with ``numpy.random.default_rng(seed)``.
    """
    pg = _as_packed(graphs)
    y = np.asarray(cls, dtype=np.int64).reshape(-1)
    if len(y) != len(pg):
        raise DataError(f"cls must have one entry per graph ({len(pg)}) (got {len(y)})")
    if len(y) == 0:
        raise DataError("cannot train a GCN on zero graphs")
    if y.min() < 0 or y.max() >= n_classes:
        raise DataError(f"cls must be in 0..{n_classes - 1} (got {y.min()}..{y.max()})")
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise ConfigError(
            f"epochs, batch_size must be >= 1 and lr > 0 (got {epochs}, {batch_size}, {lr})")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = GCN(n_classes, width=width, layers=layers, self_loops=self_loops)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    yt = torch.from_numpy(y)
    loss_fn = nn.CrossEntropyLoss()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=epochs, desc="train GCN", unit="epoch", leave=False)
    model.train()
    for _ in range(epochs):
        perm = rng.permutation(len(y))
        for s in range(0, len(y), batch_size):
            idx = perm[s:s + batch_size]
            logits = model(collate(pg, idx))
            loss = loss_fn(logits, yt[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    model.eval()
    return model


@torch.no_grad()
def predict_logits(model: GCN, graphs: PackedGraphs | Sequence[SceneGraph],
                   batch_size: int = 4096) -> np.ndarray:
    """Logits of ``model`` on ``graphs``, float32 ``(len(graphs), n_classes)``, in eval mode
    and without gradients, ``batch_size`` graphs at a time (memory, not results).

    Raises
    ------
    DataError
        ``graphs`` is a sequence holding something other than :class:`SceneGraph`.
    """
    pg = _as_packed(graphs)
    model.eval()
    out = np.zeros((len(pg), model.n_classes), dtype=np.float32)
    for s in range(0, len(pg), batch_size):
        idx = np.arange(s, min(s + batch_size, len(pg)))
        out[idx] = model(collate(pg, idx)).numpy()
    return out


@torch.no_grad()
def predict_probs(model: GCN, graphs: PackedGraphs | Sequence[SceneGraph],
                  batch_size: int = 4096) -> np.ndarray:
    """Class probability maps ``P(c | view)``, float32 ``(n_graphs, n_classes)``."""
    logits = torch.from_numpy(predict_logits(model, graphs, batch_size))
    return torch.softmax(logits, dim=1).numpy().astype(np.float32)
