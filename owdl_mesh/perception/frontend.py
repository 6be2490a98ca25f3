"""The paper's front end in one object: camera images → localizer inputs.

::

    images (B, H, W, 3) uint8
      └─ segment      Segmenter → label maps of Cityscapes trainIds (B, H, W)
         └─ graphs    build_scene_graphs → PackedGraphs
            └─ gcn    the fleet's embedding GCN → P(c | view) (B, N)
               └─ rrf khot_rrf(·, k) → x (B, N): what every localizer of the fleet reads

The GCN and ``k`` are the fleet's feature space: a robot's inputs mean something to a
teacher only when both used the same ones (``World.gcn()`` and ``World.k`` of the world
the fleet's models were trained on). :class:`FrontEnd` keeps per-stage wall times so
``benchmarks/bench_frontend.py`` and ``owdl localize`` can say where time goes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from owdl_mesh.perception.rrf import khot_rrf
from owdl_mesh.perception.scene_graph import PackedGraphs, build_scene_graphs
from owdl_mesh.perception.segment import Segmenter, check_images, segment

if TYPE_CHECKING:  # pragma: no cover
    from owdl_mesh.perception.gcn import GCN
    from owdl_mesh.world.cache import World

__all__ = ["FrontEnd", "FrontEndOutput", "STAGES"]

#: Stage names, in order (keys of :attr:`FrontEndOutput.seconds`).
STAGES: tuple[str, ...] = ("segment", "graphs", "gcn", "rrf")


@dataclass(frozen=True, eq=False)
class FrontEndOutput:
    """Everything the front end made from a batch of images.

    ``label_maps`` uint8 ``(B, H, W)``; ``graphs`` the packed scene graphs; ``probs``
    float32 ``(B, N)`` the GCN's ``P(c | view)``; ``x`` float32 ``(B, N)`` the k-hot RRF;
    ``seconds`` wall time per stage of :data:`STAGES`.
    """

    label_maps: np.ndarray
    graphs: PackedGraphs
    probs: np.ndarray
    x: np.ndarray
    seconds: dict[str, float] = field(default_factory=dict)


class FrontEnd:
    """Segmenter + scene graphs + embedding GCN + k-hot RRF (see the module docstring).

    Parameters
    ----------
    segmenter: any :class:`~owdl_mesh.perception.segment.Segmenter`.
    gcn: the fleet's embedding GCN (frozen; put in eval mode).
    k: the k of the k-hot RRF (the world's ``k``).
    """

    def __init__(self, segmenter: Segmenter, gcn: GCN, k: int) -> None:
        self.segmenter = segmenter
        self.gcn = gcn.eval()
        self.k = int(k)

    @classmethod
    def of_world(cls, world: World, segmenter: Segmenter) -> FrontEnd:
        """The front end whose features are ``world``'s (its GCN and ``k``)."""
        return cls(segmenter, world.gcn(), world.k)

    @property
    def n_classes(self) -> int:
        """The number of places the GCN tells apart: the RRF's length (``n_inputs``)."""
        return int(self.gcn.n_classes)

    def from_label_maps(self, label_maps: np.ndarray,
                        seconds: dict[str, float] | None = None) -> FrontEndOutput:
        """The stages after segmentation, for label maps ``(B, H, W)`` of trainIds."""
        import torch

        from owdl_mesh.perception.gcn import predict_probs

        sec = dict(seconds or {})
        t0 = time.perf_counter()
        graphs = build_scene_graphs(label_maps)
        t1 = time.perf_counter()
        # One thread: a scene graph has tens of nodes, and at that size a thread pool's
        # hand-offs cost more than the arithmetic (one graph: 0.9 ms on one thread, about
        # 100 ms on two of a busy 2-core box). The world's own features are made this way too.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            probs = predict_probs(self.gcn, graphs)
        finally:
            torch.set_num_threads(threads)
        t2 = time.perf_counter()
        x = khot_rrf(probs, self.k) if len(probs) else np.zeros_like(probs)
        t3 = time.perf_counter()
        sec.update(graphs=t1 - t0, gcn=t2 - t1, rrf=t3 - t2)
        return FrontEndOutput(label_maps, graphs, probs, x, sec)

    def __call__(self, images: np.ndarray) -> FrontEndOutput:
        """Run all four stages on RGB images ``(B, H, W, 3)`` (or one ``(H, W, 3)``).

        Raises :class:`~owdl_mesh.errors.ImageError` for images that are not RGB uint8 and
        :class:`~owdl_mesh.errors.SegmenterError` for a segmenter that fails or breaks its
        contract.
        """
        imgs = images[None] if isinstance(images, np.ndarray) and images.ndim == 3 else images
        imgs = check_images(imgs)
        t0 = time.perf_counter()
        maps = segment(self.segmenter, imgs)
        return self.from_label_maps(maps, {"segment": time.perf_counter() - t0})
