"""Cityscapes trainIds and the scene-graph categories of docs/design.md §2.2.

A semantic label map is a 2-D (or, for batches, 3-D ``(B, H, W)``) integer array of
Cityscapes trainIds 0..18, with 255 meaning void. :func:`check_label_map` enforces that.
"""

from __future__ import annotations

import numpy as np

from owdl_mesh.errors import LabelMapError

__all__ = [
    "TRAIN_IDS", "VOID", "CATEGORIES", "CATEGORY_OF_TRAIN_ID", "category_map", "check_label_map",
]

#: Cityscapes trainId -> name.
TRAIN_IDS: dict[int, str] = {
    0: "road", 1: "sidewalk", 2: "building", 3: "wall", 4: "fence", 5: "pole",
    6: "traffic light", 7: "traffic sign", 8: "vegetation", 9: "terrain", 10: "sky",
    11: "person", 12: "rider", 13: "car", 14: "truck", 15: "bus", 16: "train",
    17: "motorcycle", 18: "bicycle",
}
VOID = 255

#: The 7 categories, in index order (the index enters the node code).
CATEGORIES: tuple[str, ...] = ("sky", "tree", "building", "pole", "road", "sign", "others")

_MEMBERS = {
    "sky": (10,), "tree": (8,), "building": (2,), "pole": (5,), "road": (0, 1),
    "sign": (6, 7), "others": (3, 4, 9, 11, 12, 13, 14, 15, 16, 17, 18),
}

#: Lookup table over all uint8 values: trainId -> category index, 255 for void/unknown.
CATEGORY_OF_TRAIN_ID = np.full(256, 255, dtype=np.uint8)
for _ci, _name in enumerate(CATEGORIES):
    CATEGORY_OF_TRAIN_ID[list(_MEMBERS[_name])] = _ci

_VALID = np.zeros(256, dtype=bool)
_VALID[list(TRAIN_IDS)] = True
_VALID[VOID] = True


def check_label_map(label_map: np.ndarray, *, batch: bool = False) -> np.ndarray:
    """Validate a label map and return it as ``uint8``.

    Raises
    ------
    LabelMapError
        Not a numpy array, not an integer dtype, wrong number of dimensions, an empty
        side, or ids other than 0..18 and 255 — the message names which and the values.
    """
    if not isinstance(label_map, np.ndarray):
        raise LabelMapError(f"label map must be a numpy array (got {type(label_map).__name__})")
    want = 3 if batch else 2
    if label_map.ndim != want:
        shape_txt = "(B, H, W)" if batch else "(H, W)"
        raise LabelMapError(
            f"label map must have shape {shape_txt} (got shape {label_map.shape})")
    if min(label_map.shape[-2:]) < 1:
        raise LabelMapError(f"label map has an empty side (got shape {label_map.shape})")
    if label_map.dtype == np.bool_ or not np.issubdtype(label_map.dtype, np.integer):
        raise LabelMapError(
            f"label map must have an integer dtype of Cityscapes trainIds (got dtype {label_map.dtype})")
    if label_map.dtype != np.uint8:
        lo, hi = int(label_map.min()), int(label_map.max())
        if lo < 0 or hi > 255:
            bad = np.unique(label_map[(label_map < 0) | (label_map > 255)])[:8]
            raise LabelMapError(
                f"label map has unknown labels {bad.tolist()} (expected trainIds 0..18 or 255)")
        label_map = label_map.astype(np.uint8)
    present = np.zeros(256, dtype=bool)
    present[np.unique(label_map)] = True
    bad_ids = np.flatnonzero(present & ~_VALID)
    if bad_ids.size:
        raise LabelMapError(
            f"label map has unknown labels {bad_ids[:8].tolist()} (expected trainIds 0..18 or 255)")
    return label_map


def category_map(label_map: np.ndarray) -> np.ndarray:
    """Category index per pixel (``uint8``; 255 = void). Input must be checked already."""
    categories: np.ndarray = CATEGORY_OF_TRAIN_ID[label_map]
    return categories
