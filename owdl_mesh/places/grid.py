"""The place grid, docs/design.md §2.1.

The workspace, in bird's-eye coordinates (metres), is cut into ``rows × cols`` equal cells;
each cell is one place class. Class ids run row-major from the cell at the minimum corner:
``class = row * cols + col`` with ``row`` along ``y`` and ``col`` along ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from owdl_mesh.errors import ConfigError, DataError

__all__ = ["PlaceGrid", "draw_classes_in_charge"]


@dataclass(frozen=True, kw_only=True)
class PlaceGrid:
    """``rows × cols`` cells over the box ``[x_min, x_max] × [y_min, y_max]`` (metres).

    Points on or outside the boundary are clipped into the nearest border cell, so every
    finite point has a class; NaN coordinates raise :class:`~owdl_mesh.errors.DataError`.
    """

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    rows: int = 10
    cols: int = 10

    def __post_init__(self) -> None:
        for name in ("rows", "cols"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1 (got {v!r})")
        vals = (self.x_min, self.y_min, self.x_max, self.y_max)
        if not all(np.isfinite(v) for v in vals):
            raise ConfigError(f"grid bounds must be finite (got {vals})")
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise ConfigError(
                "grid bounds must satisfy x_max > x_min and y_max > y_min "
                f"(got x {self.x_min}..{self.x_max}, y {self.y_min}..{self.y_max})")

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_bounds(cls, x_min: float, y_min: float, x_max: float, y_max: float,
                    rows: int = 10, cols: int = 10) -> PlaceGrid:
        """A grid over the given box."""
        return cls(x_min=float(x_min), y_min=float(y_min), x_max=float(x_max),
                   y_max=float(y_max), rows=rows, cols=cols)

    @classmethod
    def from_trajectories(cls, xy: np.ndarray | list[np.ndarray], rows: int = 10,
                          cols: int = 10, margin: float = 1e-6) -> PlaceGrid:
        """The grid whose box is the bounding box of trajectories.

        Parameters
        ----------
        xy:
            ``(n, 2)`` positions (metres), or a list of such arrays (one per session);
            rows with NaN are ignored.
        margin:
            Relative widening of the box so extreme points fall strictly inside.
        """
        parts = [np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in
                 (xy if isinstance(xy, (list, tuple)) else [xy])]
        pts = np.concatenate(parts, axis=0) if parts else np.zeros((0, 2))
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < 2:
            raise DataError(f"need at least 2 finite positions to bound a grid (got {len(pts)})")
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = np.maximum(hi - lo, 1e-9)
        lo, hi = lo - margin * span, hi + margin * span
        if not (hi > lo).all():
            raise DataError("trajectories span no area (all positions on one line)")
        return cls.from_bounds(lo[0], lo[1], hi[0], hi[1], rows=rows, cols=cols)

    # -- queries --------------------------------------------------------------------
    @property
    def n_classes(self) -> int:
        """``rows * cols``: class ids are ``0 .. n_classes - 1``, row-major from the cell
        at ``(x_min, y_min)``."""
        return self.rows * self.cols

    @property
    def cell_size(self) -> tuple[float, float]:
        """``(width along x, height along y)`` of one cell, metres."""
        return ((self.x_max - self.x_min) / self.cols, (self.y_max - self.y_min) / self.rows)

    def class_of(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Place class of each point, ``np.int64`` array of the broadcast shape of x, y."""
        xa = np.asarray(x, dtype=np.float64)
        ya = np.asarray(y, dtype=np.float64)
        if np.isnan(xa).any() or np.isnan(ya).any():
            raise DataError("class_of got NaN coordinates")
        w, h = self.cell_size
        col = np.clip(np.floor((xa - self.x_min) / w), 0, self.cols - 1).astype(np.int64)
        row = np.clip(np.floor((ya - self.y_min) / h), 0, self.rows - 1).astype(np.int64)
        return row * self.cols + col

    def row_col(self, c: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row, col)`` int64 arrays of class id(s) ``c`` (the inverse of the row-major
        numbering of :meth:`class_of`), of ``c``'s shape.

        Raises
        ------
        DataError
            An id is outside ``0 .. n_classes - 1``.
        """
        ca = np.asarray(c, dtype=np.int64)
        if ca.size and (ca.min() < 0 or ca.max() >= self.n_classes):
            raise DataError(f"class ids must be in 0..{self.n_classes - 1} (got {c})")
        return ca // self.cols, ca % self.cols

    def cell_center(self, c: int) -> tuple[float, float]:
        """Centre ``(x, y)`` of class ``c``'s cell, metres."""
        row, col = self.row_col(c)
        w, h = self.cell_size
        return (float(self.x_min + (col + 0.5) * w), float(self.y_min + (row + 0.5) * h))

    def cell_bounds(self, c: int) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` of class ``c``'s cell."""
        row, col = self.row_col(c)
        w, h = self.cell_size
        x0, y0 = self.x_min + col * w, self.y_min + row * h
        return (float(x0), float(y0), float(x0 + w), float(y0 + h))


def draw_classes_in_charge(populated_classes: np.ndarray | list[int], n: int = 10,
                           seed: int | np.random.SeedSequence = 0) -> np.ndarray:
    """A robot's classes-in-charge: ``n`` distinct classes drawn uniformly (seeded).

    Robots draw independently, so their sets may overlap (docs/design.md §2.1).

    Parameters
    ----------
    populated_classes:
        Class ids that have data (duplicates are ignored).
    n:
        How many to draw; must be ``1 <= n <= len(unique(populated_classes))``.
    seed:
        Seed of the draw; the same seed gives the same set.

    Returns
    -------
    Sorted ``np.int64`` array of shape ``(n,)``.
    """
    pool = np.unique(np.asarray(populated_classes, dtype=np.int64))
    if not 1 <= n <= len(pool):
        raise ConfigError(f"n must be in 1..{len(pool)} (the populated classes) (got {n})")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(pool, size=n, replace=False)).astype(np.int64)
