"""Scene graphs from semantic label maps, docs/design.md §2.2 (the paper's recipe).

Recipe, for a label map of ``H × W`` pixels with Cityscapes trainIds:

1. Re-categorise trainIds into 7 categories (:data:`~owdl_mesh.perception.labels.CATEGORIES`);
   void (255) is never a node.
2. Connected regions of one category: 4-connectivity (``scipy.ndimage.label``).
3. Regions smaller than ``1000 · s`` pixels are noise and dropped, where
   ``s = H·W / (616·808)`` scales the paper's thresholds to the image's pixel count.
4. Node code (one of 189) ``= category·27 + bearing·3 + size`` where
   ``bearing = 3·row + col`` of the region's centroid on a 3×3 grid over the image
   (row 0 = top, col 0 = left) and ``size`` is 0 = small (< 50K·s px), 1 = medium
   (50K·s .. 150K·s px), 2 = large (> 150K·s px).
5. Edges join two kept regions that touch: some pixel of one is a 4-neighbour of a pixel
   of the other. Regions touching only through a dropped region or void are not joined.

Node order: by category index, then by the raster-scan position of the region's first pixel
(``scipy.ndimage.label``'s order). Edges are undirected, stored once as ``(i, j)`` with
``i < j``, sorted lexicographically.

:func:`build_scene_graphs` does a whole batch ``(B, H, W)`` at once (one labelling call per
category over the stack, with no connectivity across the batch axis) and returns a
:class:`PackedGraphs`; :func:`build_scene_graph` is the one-map form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from owdl_mesh.errors import DataError
from owdl_mesh.perception.labels import CATEGORIES, category_map, check_label_map

__all__ = [
    "N_CODES", "REFERENCE_PIXELS", "Thresholds", "SceneGraph", "PackedGraphs",
    "build_scene_graph", "build_scene_graphs",
]

N_CODES = 189
#: The paper's image size, 616 × 808 pixels; its thresholds are in these pixels.
REFERENCE_PIXELS = 616 * 808

_STRUCT_3D = np.zeros((3, 3, 3), dtype=bool)
_STRUCT_3D[1] = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True)
class Thresholds:
    """Region-size thresholds in pixels of the image at hand."""

    noise: float
    medium: float
    large: float

    @classmethod
    def for_pixels(cls, n_pixels: int) -> Thresholds:
        """The paper's thresholds (1,000 / 50K / 150K px at 616×808) scaled to ``n_pixels``."""
        s = n_pixels / REFERENCE_PIXELS
        return cls(noise=1000.0 * s, medium=50_000.0 * s, large=150_000.0 * s)


# eq=False: the __eq__ below compares the arrays, and defining it leaves __hash__ = None, so a
# graph is unhashable. With eq=True the dataclass would put back a field hash (which then fails
# on the arrays with a confusing message).
@dataclass(frozen=True, eq=False)
class SceneGraph:
    """One scene graph: ``node_codes`` int64 ``(n,)`` in 0..188, ``edges`` int64 ``(m, 2)``."""

    node_codes: np.ndarray
    edges: np.ndarray
    __hash__ = None  # type: ignore[assignment]  # what defining __eq__ implies, said out loud

    def __post_init__(self) -> None:
        codes = np.asarray(self.node_codes, dtype=np.int64).reshape(-1)
        edges = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        if codes.size and (codes.min() < 0 or codes.max() >= N_CODES):
            raise DataError(f"node codes must be in 0..{N_CODES - 1}")
        if edges.size and (edges.min() < 0 or edges.max() >= len(codes)):
            raise DataError(f"edges must index nodes 0..{len(codes) - 1}")
        object.__setattr__(self, "node_codes", codes)
        object.__setattr__(self, "edges", edges)

    @property
    def n_nodes(self) -> int:
        """How many nodes (objects) the graph has; 0 for a scene with none."""
        return int(self.node_codes.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SceneGraph):
            return NotImplemented
        return (np.array_equal(self.node_codes, other.node_codes)
                and np.array_equal(self.edges, other.edges))

    def describe(self) -> list[str]:
        """Human-readable node names, e.g. ``'building@top-left/medium'``."""
        bearings = ("top-left", "top", "top-right", "left", "centre", "right",
                    "bottom-left", "bottom", "bottom-right")
        sizes = ("small", "medium", "large")
        return [f"{CATEGORIES[c // 27]}@{bearings[(c % 27) // 3]}/{sizes[c % 3]}"
                for c in self.node_codes.tolist()]


@dataclass(frozen=True)
class PackedGraphs:
    """A batch of scene graphs in CSR form (compact; what the world cache stores).

    ``node_codes`` uint8 ``(total_nodes,)``; ``node_ptr`` int64 ``(B+1,)``; ``edges`` int32
    ``(total_edges, 2)`` with node indices *local* to their graph; ``edge_ptr`` int64 ``(B+1,)``.
    """

    node_codes: np.ndarray
    node_ptr: np.ndarray
    edges: np.ndarray
    edge_ptr: np.ndarray

    def __len__(self) -> int:
        return int(self.node_ptr.shape[0] - 1)

    def graph(self, i: int) -> SceneGraph:
        """Graph ``i`` unpacked (int64 codes and local edges, copies); ``IndexError`` past
        the end."""
        a, b = self.node_ptr[i], self.node_ptr[i + 1]
        e0, e1 = self.edge_ptr[i], self.edge_ptr[i + 1]
        return SceneGraph(self.node_codes[a:b].astype(np.int64), self.edges[e0:e1].astype(np.int64))

    def to_list(self) -> list[SceneGraph]:
        """Every graph unpacked, in order (the inverse of :meth:`from_list`)."""
        return [self.graph(i) for i in range(len(self))]

    def select(self, index: np.ndarray) -> PackedGraphs:
        """The graphs at integer ``index`` (any shape, flattened; repeats allowed), packed
        anew in that order."""
        return PackedGraphs.from_list([self.graph(int(i)) for i in np.asarray(index).reshape(-1)])

    @staticmethod
    def from_list(graphs: list[SceneGraph]) -> PackedGraphs:
        """Pack ``graphs`` in order (an empty list packs to zero graphs); codes become uint8
        and edges int32, which the codes' 0..188 and a scene's node count fit."""
        n_nodes = np.array([g.n_nodes for g in graphs], dtype=np.int64)
        n_edges = np.array([len(g.edges) for g in graphs], dtype=np.int64)
        codes = (np.concatenate([g.node_codes for g in graphs]) if graphs else np.zeros(0))
        edges = (np.concatenate([g.edges for g in graphs]) if graphs else np.zeros((0, 2)))
        return PackedGraphs(codes.astype(np.uint8), np.concatenate([[0], np.cumsum(n_nodes)]),
                            edges.reshape(-1, 2).astype(np.int32),
                            np.concatenate([[0], np.cumsum(n_edges)]))

    @staticmethod
    def concatenate(parts: list[PackedGraphs]) -> PackedGraphs:
        """The graphs of ``parts`` one after the other, without unpacking them: offsets are
        shifted, edges stay local to their graph."""
        if not parts:
            return PackedGraphs.from_list([])
        node_off = np.cumsum([0] + [p.node_ptr[-1] for p in parts[:-1]])
        edge_off = np.cumsum([0] + [p.edge_ptr[-1] for p in parts[:-1]])
        return PackedGraphs(
            np.concatenate([p.node_codes for p in parts]),
            np.concatenate([[0]] + [p.node_ptr[1:] + o for p, o in zip(parts, node_off)]),
            np.concatenate([p.edges for p in parts]).reshape(-1, 2),
            np.concatenate([[0]] + [p.edge_ptr[1:] + o for p, o in zip(parts, edge_off)]),
        )


def build_scene_graph(label_map: np.ndarray, thresholds: Thresholds | None = None) -> SceneGraph:
    """The scene graph of one ``(H, W)`` label map of Cityscapes trainIds.

    Raises :class:`~owdl_mesh.errors.LabelMapError` for a wrong dtype, shape or unknown labels.
    """
    lm = check_label_map(label_map)
    return build_scene_graphs(lm[None], thresholds, checked=True).graph(0)


# One vectorised pass over the whole batch whose steps share the same dozen arrays; split
# into functions it would pass them all along, and the steps read best in sequence.
def build_scene_graphs(label_maps: np.ndarray, thresholds: Thresholds | None = None,  # noqa: PLR0915
                       *, checked: bool = False) -> PackedGraphs:
    """Scene graphs of a batch ``(B, H, W)`` of label maps, packed (see module docstring)."""
    lm = label_maps if checked else check_label_map(label_maps, batch=True)
    n_b, h, w = lm.shape
    th = thresholds or Thresholds.for_pixels(h * w)
    cat = category_map(lm)

    # One global region id per (category, connected region), in category order.
    region = np.zeros(lm.shape, dtype=np.int32)
    region_cat: list[np.ndarray] = []
    offset = 0
    for ci in range(len(CATEGORIES)):
        mask = cat == ci
        if not mask.any():
            continue
        lab, n = ndimage.label(mask, structure=_STRUCT_3D)
        region[mask] = lab[mask] + offset
        region_cat.append(np.full(n, ci, dtype=np.int64))
        offset += n
    n_reg = offset
    cats = np.concatenate(region_cat) if region_cat else np.zeros(0, dtype=np.int64)

    flat = region.reshape(n_b, -1)
    ids = flat.ravel()
    size = np.bincount(ids, minlength=n_reg + 1)[1:]
    rows = np.repeat(np.arange(h, dtype=np.float64), w)
    cols = np.tile(np.arange(w, dtype=np.float64), h)
    sum_r = np.bincount(ids, weights=np.tile(rows, n_b), minlength=n_reg + 1)[1:]
    sum_c = np.bincount(ids, weights=np.tile(cols, n_b), minlength=n_reg + 1)[1:]
    # The graph a region belongs to: all of its pixels are in one map.
    first = np.full(n_reg + 1, -1, dtype=np.int64)
    nz = np.flatnonzero(ids)
    first[ids[nz[::-1]]] = nz[::-1]  # lowest flat index wins (last assignment)
    owner = first[1:] // (h * w)

    keep = size >= th.noise
    with np.errstate(invalid="ignore", divide="ignore"):
        # Pixel (r, c) covers [r, r+1) × [c, c+1): its centre is (r + 0.5, c + 0.5).
        cy = sum_r / np.maximum(size, 1) + 0.5
        cx = sum_c / np.maximum(size, 1) + 0.5
    brow = np.clip(np.floor(3.0 * cy / h), 0, 2).astype(np.int64)
    bcol = np.clip(np.floor(3.0 * cx / w), 0, 2).astype(np.int64)
    bearing = 3 * brow + bcol
    size_cls = np.where(size > th.large, 2, np.where(size >= th.medium, 1, 0))
    code = cats * 27 + bearing * 3 + size_cls

    # Kept regions, ordered by (graph, category, first pixel) == global id order within a graph.
    kept_ids = np.flatnonzero(keep)  # 0-based region index
    order = np.lexsort((kept_ids, owner[kept_ids]))
    kept_sorted = kept_ids[order]
    node_owner = owner[kept_sorted]
    counts = np.bincount(node_owner, minlength=n_b)
    node_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    local = np.full(n_reg + 1, -1, dtype=np.int64)
    local[kept_sorted + 1] = np.arange(len(kept_sorted)) - node_ptr[node_owner]

    # Edges: 4-neighbour pixel pairs with different kept regions.
    pairs = []
    for a, b in ((region[:, :, :-1], region[:, :, 1:]), (region[:, :-1, :], region[:, 1:, :])):
        diff = a != b
        pa, pb = a[diff].astype(np.int64), b[diff].astype(np.int64)
        ok = (local[pa] >= 0) & (local[pb] >= 0) & (pa > 0) & (pb > 0)
        pairs.append((pa[ok], pb[ok]))
    pa = np.concatenate([p[0] for p in pairs])
    pb = np.concatenate([p[1] for p in pairs])
    lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
    key = np.unique(lo * (n_reg + 1) + hi)
    lo, hi = key // (n_reg + 1), key % (n_reg + 1)
    e_owner = owner[lo - 1]
    li, lj = local[lo], local[hi]
    ei, ej = np.minimum(li, lj), np.maximum(li, lj)
    eorder = np.lexsort((ej, ei, e_owner))
    e_owner, ei, ej = e_owner[eorder], ei[eorder], ej[eorder]
    ecounts = np.bincount(e_owner, minlength=n_b)
    edge_ptr = np.concatenate([[0], np.cumsum(ecounts)]).astype(np.int64)
    return PackedGraphs(code[kept_sorted].astype(np.uint8), node_ptr,
                        np.stack([ei, ej], axis=1).astype(np.int32).reshape(-1, 2), edge_ptr)
