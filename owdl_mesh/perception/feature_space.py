"""Feature-space identity: a digest of what makes an input vector mean something.

Every localizer of a fleet reads the same kind of input: the k-hot reciprocal-rank feature
(RRF) of the shared embedding GCN's place probabilities. Two models answer in the same
feature space only if a vector means the same view to both, which holds exactly when these
agree (and so these, and only these, enter the digest):

- **the embedding GCN** — its hyper-parameters and every weight, bit for bit. The RRF is
  the ranking the GCN gives a view; another GCN (another world, another training run, an
  NCLT import) ranks the same view differently, so its vectors mean other things even
  where the shapes agree;
- **the RRF settings** — ``N`` (the number of places, the vector's length) and ``k``
  (how many ranks are kept): a 10-hot vector read as 5-hot is another input;
- **the place grid** — the bounds and rows × cols that give class id ``c`` its place on
  the ground: the same ranking over another grid names other places;
- **the scene-graph recipe** — the 7 categories and which Cityscapes trainIds they group,
  the 189-code node layout and the paper's region-size thresholds: the GCN's weights mean
  something only for the graphs it was trained on.

What does *not* enter: the sessions, views and models trained in the space (two robots of
one world, trained on different days, share it), the cache path, timings.

The digest is ``fs1-`` and the first 32 hex digits of a sha256 over a canonical encoding;
``fs1`` names this recipe, so a later recipe cannot collide with it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["FEATURE_SPACE_PREFIX", "feature_space_digest", "scene_graph_recipe"]

FEATURE_SPACE_PREFIX = "fs1-"


def scene_graph_recipe() -> dict[str, Any]:
    """The scene-graph settings a feature space depends on, as plain data."""
    from owdl_mesh.perception.labels import CATEGORIES, CATEGORY_OF_TRAIN_ID
    from owdl_mesh.perception.scene_graph import N_CODES, REFERENCE_PIXELS, Thresholds

    t = Thresholds.for_pixels(REFERENCE_PIXELS)
    return {"categories": list(CATEGORIES),
            "category_of_train_id": CATEGORY_OF_TRAIN_ID.tolist(),
            "n_codes": N_CODES, "thresholds_px_at_616x808": [t.noise, t.medium, t.large],
            "connectivity": 4, "bearing_grid": [3, 3]}


def feature_space_digest(*, gcn_hparams: Mapping[str, Any], gcn_state: Mapping[str, Any],
                         grid: Mapping[str, Any], k: int) -> str:
    """The digest of the feature space of one embedding (module docstring).

    Parameters
    ----------
    gcn_hparams:
        ``GCN.hparams()`` of the embedding GCN.
    gcn_state:
        Its state dict (tensors or arrays), hashed in name order as dtype, shape and bytes.
    grid:
        The place grid's ``x_min, y_min, x_max, y_max, rows, cols``.
    k:
        ``k`` of the k-hot RRF.
    """
    h = hashlib.sha256()
    head = {"recipe": "owdl.feature_space/1", "gcn": dict(gcn_hparams),
            "grid": {key: grid[key] for key in ("x_min", "y_min", "x_max", "y_max", "rows", "cols")},
            "rrf": {"n": int(grid["rows"]) * int(grid["cols"]), "k": int(k)},
            "scene_graph": scene_graph_recipe()}
    h.update(json.dumps(head, sort_keys=True, separators=(",", ":")).encode())
    for name in sorted(gcn_state):
        v = gcn_state[name]
        a = np.ascontiguousarray(v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v))
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return FEATURE_SPACE_PREFIX + h.hexdigest()[:32]
