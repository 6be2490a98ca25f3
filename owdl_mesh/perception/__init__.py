"""Perception (docs/design.md §2.2–§2.4): camera images → label maps → scene graphs → GCN → RRF.

Import-light on purpose: sandboxed questioners import :mod:`owdl_mesh.perception.rrf`, so
this package imports nothing at import time (its exports resolve lazily); torch is imported
only by :mod:`owdl_mesh.perception.gcn`.
"""

from owdl_mesh._lazy import exports

__all__ = [
    "category_map", "check_label_map", "CATEGORIES",
    "SceneGraph", "Thresholds", "build_scene_graph", "build_scene_graphs",
    "GCN", "train_gcn", "predict_probs",
    "khot_rrf", "khot_from_ranking", "random_rr",
    "Segmenter", "segment", "load_segmenter", "FrontEnd",
]
# (the function ``rrf`` is not exported here: the name is its module's, ``perception.rrf``)

__getattr__ = exports(__name__, {
    **dict.fromkeys(["category_map", "check_label_map", "CATEGORIES"], "owdl_mesh.perception.labels"),
    **dict.fromkeys(["SceneGraph", "Thresholds", "build_scene_graph", "build_scene_graphs"],
                    "owdl_mesh.perception.scene_graph"),
    **dict.fromkeys(["GCN", "train_gcn", "predict_probs"], "owdl_mesh.perception.gcn"),
    **dict.fromkeys(["khot_rrf", "khot_from_ranking", "random_rr"], "owdl_mesh.perception.rrf"),
    **dict.fromkeys(["Segmenter", "segment", "load_segmenter"], "owdl_mesh.perception.segment"),
    "FrontEnd": "owdl_mesh.perception.frontend",
})
