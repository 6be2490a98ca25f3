"""PlaceGrid and classes-in-charge (docs/design.md §2.1)."""

import numpy as np
import pytest

from owdl_mesh.errors import ConfigError, DataError
from owdl_mesh.places import PlaceGrid, draw_classes_in_charge


def test_class_of_is_row_major_and_vectorised():
    g = PlaceGrid.from_bounds(0, 0, 100, 50, rows=5, cols=10)
    assert g.n_classes == 50
    x = np.array([0.0, 9.99, 10.0, 99.9, 5.0, 95.0])
    y = np.array([0.0, 0.0, 0.0, 0.0, 49.9, 49.9])
    out = g.class_of(x, y)
    assert out.dtype == np.int64 and out.tolist() == [0, 0, 1, 9, 40, 49]
    # Broadcasting and clipping of points on/outside the boundary.
    assert g.class_of(np.array([[-5.0, 150.0]]), 25.0).tolist() == [[20, 29]]
    assert g.class_of(100.0, 50.0).item() == 49


def test_cell_center_round_trips():
    g = PlaceGrid.from_bounds(-10, 20, 30, 60, rows=4, cols=4)
    for c in range(g.n_classes):
        x, y = g.cell_center(c)
        assert g.class_of(x, y).item() == c
    assert g.cell_center(0) == (-5.0, 25.0)


def test_from_trajectories_bounds_all_points_and_ignores_nan():
    a = np.array([[0.0, 0.0], [10.0, 5.0], [np.nan, 3.0]])
    b = np.array([[-4.0, 2.0], [3.0, 20.0]])
    g = PlaceGrid.from_trajectories([a, b], rows=3, cols=2)
    assert g.x_min <= -4 and g.x_max >= 10 and g.y_min <= 0 and g.y_max >= 20
    c = g.class_of(np.array([-4.0, 10.0]), np.array([0.0, 20.0]))
    assert c.tolist() == [0, 5]


def test_bad_grids_and_points_raise():
    with pytest.raises(ConfigError, match="x_max > x_min"):
        PlaceGrid.from_bounds(0, 0, 0, 1)
    with pytest.raises(ConfigError, match="rows"):
        PlaceGrid.from_bounds(0, 0, 1, 1, rows=0)
    with pytest.raises(DataError, match="NaN"):
        PlaceGrid.from_bounds(0, 0, 1, 1).class_of(np.nan, 0.5)
    with pytest.raises(DataError, match="at least 2"):
        PlaceGrid.from_trajectories(np.array([[1.0, 2.0]]))


def test_classes_in_charge_are_seeded_sorted_and_may_overlap():
    pop = np.arange(100)
    a = draw_classes_in_charge(pop, n=10, seed=3)
    assert a.dtype == np.int64 and len(a) == 10 and np.all(np.diff(a) > 0)
    assert np.array_equal(a, draw_classes_in_charge(pop, n=10, seed=3))
    sets = [set(draw_classes_in_charge(pop, 10, seed=s).tolist()) for s in range(20)]
    assert any(sets[i] & sets[j] for i in range(20) for j in range(i))  # overlap allowed
    assert set(draw_classes_in_charge([5, 5, 7], n=2, seed=0).tolist()) == {5, 7}
    with pytest.raises(ConfigError, match="n must be in 1..2"):
        draw_classes_in_charge([5, 7], n=3)
