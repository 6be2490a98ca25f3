"""Scene graphs per docs/design.md §2.2, on hand-drawn label maps whose graphs are known exactly."""

import numpy as np
import pytest

from owdl_mesh.errors import LabelMapError
from owdl_mesh.perception.scene_graph import (
    SceneGraph,
    Thresholds,
    build_scene_graph,
    build_scene_graphs,
)

SKY, VEG, BLD, POLE, ROAD, WALK, SIGN, TERRAIN, CAR = 10, 8, 2, 5, 0, 1, 7, 9, 13


def campus_map():
    """48 × 64 (3,072 px: noise < 6.17 px, medium >= 308.6 px, large > 925.9 px)."""
    m = np.zeros((48, 64), dtype=np.uint8)
    m[:16, :] = SKY                      # 1024 px
    m[16:32, :20] = BLD                  # 320 px
    m[16:32, 20:30] = TERRAIN            # others A, 160 px
    m[16:32, 30:32] = POLE               # 32 px
    m[16:32, 32:44] = TERRAIN            # others B, 192 px (split from A by the pole)
    m[16:32, 44:] = VEG                  # 320 px
    m[32:, :] = ROAD
    m[32:, :10] = WALK                   # same category as road: one region
    m[40:42, 50:52] = SIGN               # 4 px: noise, dropped
    m[36:39, 24:27] = CAR                # 9 px: kept, others
    m[44:, 60:] = 255                    # void: never a node
    return m


def test_hand_drawn_campus_graph_is_exact():
    g = build_scene_graph(campus_map())
    # category·27 + bearing·3 + size; bearing = 3·row + col of the centroid on a 3×3 grid.
    assert g.node_codes.tolist() == [
        0 * 27 + 1 * 3 + 2,   # 0 sky, top, large
        1 * 27 + 5 * 3 + 1,   # 1 tree, right, medium
        2 * 27 + 3 * 3 + 1,   # 2 building, left, medium
        3 * 27 + 4 * 3 + 0,   # 3 pole, centre, small
        4 * 27 + 7 * 3 + 2,   # 4 road (+sidewalk), bottom, large (995 px)
        6 * 27 + 4 * 3 + 0,   # 5 terrain A, centre, small
        6 * 27 + 4 * 3 + 0,   # 6 terrain B, centre, small
        6 * 27 + 7 * 3 + 0,   # 7 car, bottom, small
    ]
    assert g.edges.tolist() == [
        [0, 1], [0, 2], [0, 3], [0, 5], [0, 6], [1, 4], [1, 6], [2, 4], [2, 5],
        [3, 4], [3, 5], [3, 6], [4, 5], [4, 6], [4, 7]]
    assert g.node_codes.dtype == np.int64 and g.edges.dtype == np.int64
    assert g.describe()[0] == "sky@top/large"


def test_four_connectivity_dropped_regions_and_void_do_not_join():
    th = Thresholds(noise=5, medium=20, large=40)
    m = np.full((10, 10), SKY, dtype=np.uint8)
    m[:5, :3] = BLD                      # building A (15 px)
    m[5:, 3:6] = BLD                     # building B: touches A only at a corner
    m[:5, 3] = SIGN                      # 5 px sign: kept (>= noise)
    m[:5, 4] = 255                       # void column between the sign and the tree
    m[:5, 5:] = VEG                      # tree (25 px)
    m[9, 9] = POLE                       # 1 px pole: dropped
    g = build_scene_graph(m, th)
    # The building B column splits the sky into two regions (left, right).
    assert g.describe() == ["sky@bottom-left/small", "sky@bottom-right/small",
                            "tree@top-right/medium", "building@top-left/small",
                            "building@bottom/small", "sign@top/small"]
    # No (3, 4): buildings touching at a corner only are not 4-adjacent.
    # No (2, 5): the void column separates the sign and the tree.
    assert g.edges.tolist() == [[0, 3], [0, 4], [1, 2], [1, 4], [2, 4], [3, 5], [4, 5]]


def test_paper_thresholds_at_616x808():
    m = np.full(616 * 808, SKY, dtype=np.uint8)
    spans = [(BLD, 150_001), (VEG, 150_000), (ROAD, 50_000), (CAR, 49_999),
             (POLE, 1_000), (SIGN, 999)]
    i = 0
    for lab, n in spans:
        m[i:i + n] = lab
        i += n
    g = build_scene_graph(m.reshape(616, 808))
    sizes = {name.split("@")[0]: name.split("/")[1] for name in g.describe()}
    assert sizes == {"sky": "medium", "tree": "medium", "building": "large", "pole": "small",
                     "road": "medium", "others": "small"}  # sky 95,729 px; the 999 px sign is noise


def test_batch_equals_single_and_empty_map():
    rng = np.random.default_rng(0)
    maps = rng.integers(0, 19, (6, 48, 64)).astype(np.uint8)
    maps = np.repeat(np.repeat(maps[:, ::8, ::8], 8, 1), 8, 2)
    maps[3] = 255
    packed = build_scene_graphs(maps)
    assert len(packed) == 6
    for i in range(6):
        assert packed.graph(i) == build_scene_graph(maps[i])
    assert packed.graph(3).n_nodes == 0 and packed.graph(3).edges.shape == (0, 2)
    assert packed.select(np.array([1, 4])).graph(1) == packed.graph(4)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((4, 4), dtype=np.float32), "integer dtype"),
    (np.zeros((4, 4), dtype=bool), "integer dtype"),
    (np.zeros((2, 4, 4), dtype=np.uint8), r"shape \(H, W\)"),
    (np.zeros((0, 4), dtype=np.uint8), "empty side"),
    (np.array([[0, 19], [40, 255]], dtype=np.uint8), r"unknown labels \[19, 40\]"),
    (np.array([[0, -1]], dtype=np.int32), r"unknown labels \[-1\]"),
    ([[0, 1]], "numpy array"),
])
def test_bad_label_maps_name_what_is_wrong(bad, match):
    with pytest.raises(LabelMapError, match=match):
        build_scene_graph(bad)


def test_wider_int_dtype_is_accepted():
    m = campus_map()
    assert build_scene_graph(m.astype(np.int64)) == build_scene_graph(m)


def test_scene_graph_validates_indices():
    with pytest.raises(Exception, match="edges must index"):
        SceneGraph(np.array([1, 2]), np.array([[0, 2]]))
