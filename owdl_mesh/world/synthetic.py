"""The synthetic campus: geometry, per-session appearance and a vectorised label-map renderer.

Geometry (deterministic from the world seed)
--------------------------------------------
The workspace is ``cols × rows`` cells of ``cell_size`` metres. A road runs along the
centre line of every row of cells; the robot's route is a snake through them (row 0 east,
row 1 west, …, joined at the ends), so it visits every cell. Each cell has a persistent
*character*: a style for each side of the road (tall or low buildings, forest, a tree row,
open ground, a fence or wall, a parking lot), street poles at a spacing, signs and traffic
lights. Objects are axis-aligned boxes ``(x0, y0, x1, y1, z0, z1, trainId)``.

Sessions
--------
Each session (an NCLT date) changes the campus through :func:`~owdl_mesh.world.sessions.appearance_of`:
foliage (tree crowns shrink in winter), snow (roads and sidewalks read as terrain in patches),
parked cars, construction sites (fence + truck + scaffold in a few cells, growing with the
date) and lighting (more segmentation errors). ``difficulty`` scales all of that and the
viewpoint jitter and label noise.

Rendering
---------
A pin-hole camera 1.6 m above the ground on the route, looking along it (yaw jitter,
lateral offset, pitch as a horizon shift). Per image column one ray is cast against all boxes
(slab test); the nearest ``LAYERS`` hits are painted far to near over sky and the ground
(looked up per pixel in a ground raster). Then segmentation-like noise: blocks of the map
have their labels confused (vegetation↔terrain, building→wall, sky→building, …) or voided.

Seeds: every draw uses ``numpy.random.SeedSequence([seed, tag, session_index, class, view])``
so the same configuration gives byte-identical label maps on any machine with the same
numpy. ``session_index`` is the index in :data:`~owdl_mesh.world.sessions.ALL_SESSIONS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from owdl_mesh.places import PlaceGrid
from owdl_mesh.world.config import WorldConfig
from owdl_mesh.world.sessions import ALL_SESSIONS, Appearance, appearance_of

__all__ = ["Campus", "SessionScene", "render_views", "render_view", "sample_poses"]

# trainIds
ROAD, SIDEWALK, BUILDING, WALL, FENCE, POLE, LIGHT, SIGN, VEG, TERRAIN, SKY = range(11)
CAR, TRUCK = 13, 14
VOID = 255

TAG_CELL, TAG_SESSION_CELL, TAG_VIEW, TAG_SESSION, TAG_SITES = 1, 2, 3, 4, 5
CAM_HEIGHT = 1.6
LAYERS = 6
ROAD_HALF = 4.0
WALK_HALF = 6.5
GROUND_RES = 0.5  # metres per ground-raster cell
MAX_RANGE = 70.0

STYLES = ("tall_buildings", "low_buildings", "forest", "tree_row", "open", "fence", "parking")
_STYLE_P = np.array([0.17, 0.17, 0.16, 0.16, 0.10, 0.12, 0.12])

# Segmentation confusions (trainId -> trainId) applied inside noise blocks.
_CONFUSE = np.arange(256, dtype=np.uint8)
_CONFUSE[[VEG, TERRAIN, BUILDING, SKY, ROAD, SIDEWALK, POLE, SIGN, LIGHT, FENCE, WALL, CAR]] = [
    TERRAIN, VEG, WALL, BUILDING, TERRAIN, TERRAIN, VEG, POLE, POLE, VEG, BUILDING, BUILDING]


def _rng(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(k) for k in key])))


def _session_index(session: str) -> int:
    return ALL_SESSIONS.index(session)


@dataclass(frozen=True)
class _Knobs:
    """What ``difficulty`` means in numbers."""

    lateral_m: float
    yaw_deg: float
    pitch_px: float
    noise_p: float
    void_p: float
    change: float  # 0..1 how strongly dates change the campus

    @staticmethod
    def of(d: float) -> _Knobs:
        return _Knobs(lateral_m=0.4 + 1.6 * d, yaw_deg=2.0 + 14.0 * d, pitch_px=0.3 + 1.7 * d,
                      noise_p=0.01 + 0.10 * d, void_p=0.005 + 0.03 * d,
                      change=min(1.0, 0.2 + 1.2 * d))


class Campus:
    """The persistent geometry of the synthetic world (see module docstring)."""

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        cs = config.cell_size
        self.grid = PlaceGrid.from_bounds(0.0, 0.0, config.cols * cs, config.rows * cs,
                                          rows=config.rows, cols=config.cols)
        self.knobs = _Knobs.of(config.difficulty)
        self.styles: list[tuple[str, str]] = []
        self.static: list[np.ndarray] = []  # per cell, boxes (n, 7)
        self.trees: list[np.ndarray] = []   # per cell, (n, 5): x, y, crown half-size, z0, z1
        for c in range(self.grid.n_classes):
            st, obj, trees = self._cell(c)
            self.styles.append(st)
            self.static.append(obj)
            self.trees.append(trees)
        r = _rng(config.seed, TAG_SITES)
        n_sites = max(1, self.grid.n_classes // 12)
        self.construction_cells = np.sort(r.choice(self.grid.n_classes, n_sites, replace=False))
        self.ground = self._ground()

    # -- geometry -------------------------------------------------------------------
    def heading(self, c: int) -> float:
        """Route heading in cell ``c``: east (0) on even rows, west (π) on odd rows."""
        row = c // self.config.cols
        return 0.0 if row % 2 == 0 else math.pi

    def road_y(self, c: int) -> float:
        """The y (metres) of the road through cell ``c``: its centre line, along x."""
        return self.grid.cell_center(c)[1]

    # One generator seeded per cell draws every object of it in a fixed order, and the
    # world's content (its cache key's promise) depends on that order: the styles stay in
    # one function where the order is visible.
    def _cell(self, c: int) -> tuple[tuple[str, str], np.ndarray, np.ndarray]:  # noqa: PLR0915
        cfg = self.config
        r = _rng(cfg.seed, TAG_CELL, c)
        x0, y0, x1, y1 = self.grid.cell_bounds(c)
        yc = self.road_y(c)
        half = cfg.cell_size / 2
        north, south = r.choice(len(STYLES), 2, p=_STYLE_P)
        styles = (STYLES[north], STYLES[south])
        boxes: list[tuple[float, ...]] = []
        trees: list[tuple[float, ...]] = []

        def span(side: int, near: float, far: float) -> tuple[float, float]:
            a, b = yc + side * near, yc + side * far
            return (min(a, b), max(a, b))

        for side, style in zip((+1, -1), styles):
            if style in ("tall_buildings", "low_buildings"):
                tall = style == "tall_buildings"
                x = x0 + r.uniform(0, 4)
                while x < x1 - 4:
                    length = r.uniform(8, 22) if tall else r.uniform(6, 14)
                    setback = r.uniform(8, 12)
                    depth = r.uniform(8, min(16, half - setback))
                    h = r.uniform(12, 24) if tall else r.uniform(4.5, 8)
                    ya, yb = span(side, setback, setback + depth)
                    boxes.append((x, ya, min(x + length, x1), yb, 0.0, h, BUILDING))
                    x += length + r.uniform(3, 10)
            elif style in ("forest", "tree_row"):
                n = int(r.integers(10, 18)) if style == "forest" else int(cfg.cell_size // 8)
                for i in range(n):
                    if style == "forest":
                        tx = r.uniform(x0, x1)
                        ty = yc + side * r.uniform(7.5, half - 2)
                    else:
                        tx = x0 + (i + 0.5) * cfg.cell_size / n + r.uniform(-1, 1)
                        ty = yc + side * r.uniform(7.5, 8.5)
                    trees.append((tx, ty, r.uniform(1.6, 3.2), r.uniform(1.8, 2.8), r.uniform(6, 11)))
            elif style == "fence":
                ya, yb = span(side, 7.0, 7.3)
                boxes.append((x0, ya, x1, yb, 0.0, r.uniform(1.4, 2.4),
                              FENCE if r.random() < 0.6 else WALL))
                if r.random() < 0.5:
                    ya, yb = span(side, 14, 24)
                    boxes.append((x0 + 5, ya, x1 - 5, yb, 0.0, r.uniform(6, 14), BUILDING))
            elif style == "parking":
                for _ in range(int(r.integers(4, 10))):
                    cx = r.uniform(x0 + 2, x1 - 2)
                    cy = yc + side * r.uniform(8, 16)
                    boxes.append((cx - 2.2, cy - 0.9, cx + 2.2, cy + 0.9, 0.0, 1.5, CAR))
                for _ in range(int(r.integers(0, 3))):
                    trees.append((r.uniform(x0, x1), yc + side * r.uniform(17, half - 1),
                                  r.uniform(2, 3), 2.0, r.uniform(6, 9)))
            else:  # open
                for _ in range(int(r.integers(0, 3))):
                    trees.append((r.uniform(x0, x1), yc + side * r.uniform(12, half - 1),
                                  r.uniform(2, 3.5), 2.0, r.uniform(6, 12)))
        spacing = [0.0, 12.0, 20.0][int(r.integers(0, 3))]
        if spacing:
            pole_side = [+1, -1, 0][int(r.integers(0, 3))]
            for side in ((+1, -1) if pole_side == 0 else (pole_side,)):
                x = x0 + r.uniform(0, spacing)
                while x < x1:
                    py = yc + side * 5.8
                    boxes.append((x - 0.2, py - 0.2, x + 0.2, py + 0.2, 0.0, r.uniform(6, 8), POLE))
                    x += spacing
        for _ in range(int(r.integers(0, 3))):
            side = 1 if r.random() < 0.5 else -1
            sx, sy = r.uniform(x0, x1), yc + side * 5.2
            kind = SIGN if r.random() < 0.7 else LIGHT
            boxes.append((sx - 0.15, sy - 0.15, sx + 0.15, sy + 0.15, 0.0, 2.2, POLE))
            boxes.append((sx - 0.45, sy - 0.45, sx + 0.45, sy + 0.45, 2.2,
                          3.0 if kind == SIGN else 3.4, kind))
        obj = np.array(boxes, dtype=np.float64).reshape(-1, 7)
        return styles, obj, np.array(trees, dtype=np.float64).reshape(-1, 5)

    def _ground(self) -> np.ndarray:
        """Base ground raster (trainIds) at GROUND_RES metres; row = y, column = x."""
        g = self.grid
        ny = int(math.ceil((g.y_max - g.y_min) / GROUND_RES))
        nx = int(math.ceil((g.x_max - g.x_min) / GROUND_RES))
        ys = (np.arange(ny) + 0.5) * GROUND_RES + g.y_min
        xs = (np.arange(nx) + 0.5) * GROUND_RES + g.x_min
        ground = np.full((ny, nx), TERRAIN, dtype=np.uint8)
        cs = self.config.cell_size
        for row in range(self.config.rows):
            d = np.abs(ys - (row + 0.5) * cs)[:, None]
            ground[np.broadcast_to(d < WALK_HALF, ground.shape)] = SIDEWALK
            ground[np.broadcast_to(d < ROAD_HALF, ground.shape)] = ROAD
        # Connectors of the snake at alternating ends.
        for row in range(self.config.rows - 1):
            xc = (self.config.cols - 0.5) * cs if row % 2 == 0 else 0.5 * cs
            yr = ((ys >= (row + 0.5) * cs) & (ys <= (row + 1.5) * cs))[:, None]
            d = np.abs(xs - xc)[None, :]
            ground[yr & (d < WALK_HALF) & (ground == TERRAIN)] = SIDEWALK
            ground[yr & (d < ROAD_HALF)] = ROAD
        return ground

    def neighbours(self, c: int) -> list[int]:
        """Cell ``c`` and the up to 8 cells around it that are inside the grid, ascending."""
        row, col = divmod(c, self.config.cols)
        out = []
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = row + dr, col + dc
                if 0 <= rr < self.config.rows and 0 <= cc < self.config.cols:
                    out.append(rr * self.config.cols + cc)
        return out


@dataclass(frozen=True)
class SessionScene:
    """What one session looks like around one cell: boxes (n, 7) and the ground raster."""

    boxes: np.ndarray
    ground: np.ndarray
    appearance: Appearance


def _session_ground(campus: Campus, session: str, app: Appearance) -> np.ndarray:
    snow = app.snow * campus.knobs.change
    ground = campus.ground
    if snow <= 0:
        return ground
    r = _rng(campus.config.seed, TAG_SESSION, _session_index(session))
    # Patchy snow: a coarse random field upsampled to the raster (blocks of 8 m).
    ny, nx = ground.shape
    blk = int(8 / GROUND_RES)
    field = r.random((ny // blk + 1, nx // blk + 1))
    field = np.repeat(np.repeat(field, blk, 0), blk, 1)[:ny, :nx]
    out: np.ndarray = ground.copy()
    out[(ground == SIDEWALK) & (field < snow * 1.2)] = TERRAIN
    out[(ground == ROAD) & (field < snow * 0.7)] = TERRAIN
    return out


def session_scene(campus: Campus, session: str, c: int,
                  ground_cache: dict[str, np.ndarray] | None = None) -> SessionScene:
    """The boxes visible from cell ``c`` in ``session`` (its 3×3 neighbourhood)."""
    cfg = campus.config
    app = appearance_of(session)
    ch = campus.knobs.change
    si = _session_index(session)
    # Foliage relative to mid-season: difficulty pulls all dates towards the middle.
    foliage = 0.5 + (app.foliage - 0.5) * ch
    parts = []
    for n in campus.neighbours(c):
        parts.append(campus.static[n])
        t = campus.trees[n]
        if len(t):
            s = t[:, 2] * (0.35 + 0.65 * foliage)
            z1 = t[:, 3] + (t[:, 4] - t[:, 3]) * (0.6 + 0.4 * foliage)
            crown = np.stack([t[:, 0] - s, t[:, 1] - s, t[:, 0] + s, t[:, 1] + s,
                              t[:, 3], z1, np.full(len(t), VEG)], axis=1)
            trunk = np.stack([t[:, 0] - 0.25, t[:, 1] - 0.25, t[:, 0] + 0.25, t[:, 1] + 0.25,
                              np.zeros(len(t)), t[:, 3], np.full(len(t), VEG)], axis=1)
            parts += [crown, trunk]
        r = _rng(cfg.seed, TAG_SESSION_CELL, si, n)
        x0, _, x1, _ = campus.grid.cell_bounds(n)
        yc = campus.road_y(n)
        n_cars = r.poisson(6.0 * app.cars * ch)
        if n_cars:
            cx = r.uniform(x0, x1, n_cars)
            side = np.where(r.random(n_cars) < 0.5, 1.0, -1.0)
            cy = yc + side * r.uniform(4.6, 5.4, n_cars)
            parts.append(np.stack([cx - 2.2, cy - 0.9, cx + 2.2, cy + 0.9, np.zeros(n_cars),
                                   np.full(n_cars, 1.5), np.full(n_cars, CAR)], axis=1))
        prog = app.construction * ch
        if n in campus.construction_cells and prog > 0:
            rs = _rng(cfg.seed, TAG_SITES, n)
            site_side = 1.0 if rs.random() < 0.5 else -1.0
            xa = x0 + rs.uniform(2, 8)
            xb = xa + 8 + 20 * prog
            ya, yb = sorted((yc + site_side * 7.0, yc + site_side * 7.3))
            parts.append(np.array([[xa, ya, xb, yb, 0.0, 2.0, FENCE]]))
            ya, yb = sorted((yc + site_side * 10, yc + site_side * 18))
            parts.append(np.array([[xa + 2, ya, xa + 9, yb, 0.0, 3.5, TRUCK],
                                   [xa + 10, ya, xb, yb, 0.0, 4 + 12 * prog, BUILDING]]))
    boxes = np.concatenate(parts, axis=0) if parts else np.zeros((0, 7))
    if ground_cache is not None:
        if session not in ground_cache:
            ground_cache[session] = _session_ground(campus, session, app)
        ground = ground_cache[session]
    else:
        ground = _session_ground(campus, session, app)
    return SessionScene(boxes=boxes, ground=ground, appearance=app)


def sample_poses(campus: Campus, session: str, c: int, views: np.ndarray) -> tuple[
        np.ndarray, np.ndarray, list[np.random.Generator]]:
    """Poses ``(n, 3)`` = (x, y, yaw), horizon shifts ``(n,)`` px and each view's rng."""
    cfg, kn = campus.config, campus.knobs
    si = _session_index(session)
    x0, _, x1, _ = campus.grid.cell_bounds(c)
    yc, head = campus.road_y(c), campus.heading(c)
    poses = np.zeros((len(views), 3))
    pitch = np.zeros(len(views))
    rngs = []
    for i, v in enumerate(views):
        r = _rng(cfg.seed, TAG_VIEW, si, c, int(v))
        u = r.random()
        poses[i] = (x0 + u * (x1 - x0),
                    yc + float(np.clip(r.normal(0, kn.lateral_m), -3.5, 3.5)),
                    head + math.radians(r.normal(0, kn.yaw_deg)))
        pitch[i] = r.normal(0, kn.pitch_px)
        rngs.append(r)
    return poses, pitch, rngs


def render_views(campus: Campus, scene: SessionScene, poses: np.ndarray, pitch: np.ndarray,
                 rngs: list[np.random.Generator], chunk: int = 25) -> np.ndarray:
    """Label maps ``(n, H, W)`` uint8 of views from ``poses`` in one session scene.

    Works in chunks of ``chunk`` views so the per-ray arrays stay in cache; the result does
    not depend on ``chunk``.
    """
    w, h = campus.config.resolution
    out = np.empty((len(poses), h, w), dtype=np.uint8)
    for s in range(0, len(poses), chunk):
        e = min(s + chunk, len(poses))
        out[s:e] = _render_chunk(campus, scene, poses[s:e], pitch[s:e], rngs[s:e])
    return out


def _render_chunk(campus: Campus, scene: SessionScene, poses: np.ndarray, pitch: np.ndarray,
                  rngs: list[np.random.Generator]) -> np.ndarray:
    cfg = campus.config
    w, h = cfg.resolution
    f = (w / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
    a = np.arctan((np.arange(w) + 0.5 - w / 2) / f)            # (W,) right of centre > 0
    theta = poses[:, 2:3] - a[None, :]                           # (n, W)
    dx, dy = np.cos(theta), np.sin(theta)
    cos_a = np.cos(a)[None, :]
    horizon = h / 2 + pitch                                       # (n,)
    rows = (np.arange(h) + 0.5).astype(np.float32)

    # Ground and sky.
    below = rows[None, :] - horizon[:, None]                      # (n, H)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth_g = np.where(below > 0, f * CAM_HEIGHT / below, np.inf)
    t_g = np.minimum(depth_g[:, :, None] / cos_a[:, None, :], MAX_RANGE)  # (n, H, W)
    g = campus.grid
    ny, nx = scene.ground.shape
    ix = ((poses[:, 0, None, None] - g.x_min + t_g * dx[:, None, :]) / GROUND_RES).astype(np.int64)
    iy = ((poses[:, 1, None, None] - g.y_min + t_g * dy[:, None, :]) / GROUND_RES).astype(np.int64)
    np.clip(ix, 0, nx - 1, out=ix)
    np.clip(iy, 0, ny - 1, out=iy)
    img: np.ndarray = scene.ground[iy, ix]
    img[np.broadcast_to((below <= 0)[:, :, None], img.shape)] = SKY

    _draw_boxes(img, scene.boxes, poses, dx, dy, cos_a, horizon, rows, f)
    _segmentation_noise(img, campus, scene, rngs)
    return img


# The chunk's per-camera arrays, computed once by the one caller (the renderer) and read here.
def _draw_boxes(img: np.ndarray, b: np.ndarray, poses: np.ndarray, dx: np.ndarray,  # noqa: PLR0917
                dy: np.ndarray, cos_a: np.ndarray, horizon: np.ndarray, rows: np.ndarray,
                f: float) -> None:
    """Paint the scene's boxes into ``img`` ``(n, H, W)``, far to near, per column ray
    (``dx``, ``dy`` ``(n, W)``) of each camera of the chunk."""
    # Ray-box slab test, keep the nearest LAYERS hits per column. Boxes entirely behind
    # every camera of the chunk, or out of range of all of them, cannot be hit: drop them.
    if len(b):
        cx, cy = poses[:, 0], poses[:, 1]
        near_any = ((b[:, 2][:, None] > cx.min() - MAX_RANGE) & (b[:, 0][:, None] < cx.max() + MAX_RANGE)
                    & (b[:, 3][:, None] > cy.min() - MAX_RANGE) & (b[:, 1][:, None] < cy.max() + MAX_RANGE))[:, 0]
        hx, hy = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        # Signed distance of the box's farthest corner along each camera's heading.
        far_x = np.where(hx[None, :] > 0, b[:, 2:3], b[:, 0:1]) - cx[None, :]
        far_y = np.where(hy[None, :] > 0, b[:, 3:4], b[:, 1:2]) - cy[None, :]
        ahead = ((far_x * hx[None, :] + far_y * hy[None, :]) > -1.0).any(axis=1)
        b = b[near_any & ahead]
    if len(b):
        b32 = b.astype(np.float32)
        px = poses[:, 0:1, None].astype(np.float32)
        py = poses[:, 1:2, None].astype(np.float32)
        inv_x = (1.0 / np.where(np.abs(dx) < 1e-9, 1e-9, dx)).astype(np.float32)[:, :, None]
        inv_y = (1.0 / np.where(np.abs(dy) < 1e-9, 1e-9, dy)).astype(np.float32)[:, :, None]
        tx0 = (b32[None, None, :, 0] - px) * inv_x
        tx1 = (b32[None, None, :, 2] - px) * inv_x
        ty0 = (b32[None, None, :, 1] - py) * inv_y
        ty1 = (b32[None, None, :, 3] - py) * inv_y
        tn = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
        tf = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
        t = np.where((tf >= tn) & (tn > 0.5) & (tn < MAX_RANGE), tn, np.float32(np.inf))
        k = min(LAYERS, t.shape[2])
        if t.shape[2] > k:
            near = np.argpartition(t, k - 1, axis=2)[:, :, :k]
        else:
            near = np.broadcast_to(np.arange(t.shape[2]), t.shape).copy()
        tk = np.take_along_axis(t, near, axis=2)
        order = np.argsort(-tk, axis=2, kind="stable")             # far first
        near = np.take_along_axis(near, order, axis=2)
        tk = np.take_along_axis(tk, order, axis=2)
        for j in range(k):
            tj = tk[:, :, j]
            ok = np.isfinite(tj)
            if not ok.any():
                continue
            bj = b[near[:, :, j]]                                  # (n, W, 7)
            depth = np.where(ok, tj, 1.0) * cos_a
            y_top = np.where(ok, horizon[:, None] - f * (bj[:, :, 5] - CAM_HEIGHT) / depth, np.inf)
            y_bot = horizon[:, None] - f * (bj[:, :, 4] - CAM_HEIGHT) / depth
            cover = ((rows[None, :, None] >= y_top.astype(np.float32)[:, None, :])
                     & (rows[None, :, None] <= y_bot.astype(np.float32)[:, None, :]))
            np.copyto(img, bj[:, None, :, 6].astype(np.uint8), where=cover)



def _segmentation_noise(img: np.ndarray, campus: Campus, scene: SessionScene,
                        rngs: list[np.random.Generator]) -> None:
    """Confuse and void blocks of ``img`` in place, as a segmenter's errors would (one
    ``rng`` per view)."""
    n, h, w = img.shape
    kn = campus.knobs
    # Segmentation-like noise: confused and voided blocks (8 × 8 px at 64 × 48, scaled).
    bs = max(2, int(round(w / 8)))
    p_noise = min(0.6, kn.noise_p * (1.0 + 2.0 * scene.appearance.darkness))
    p_void = kn.void_p * (1.0 + 2.0 * scene.appearance.darkness)
    gh, gw = h // bs + 2, w // bs + 2
    blocks = np.zeros((n, gh, gw), dtype=np.uint8)
    offs = np.zeros((n, 2), dtype=np.int64)
    for i, r in enumerate(rngs):
        u = r.random((gh, gw))
        blocks[i] = np.where(u < p_noise, 1, np.where(u > 1.0 - p_void, 2, 0))
        offs[i] = r.integers(0, bs, 2)
    yy = (np.arange(h)[None, :] + offs[:, 0:1]) // bs             # (n, H)
    xx = (np.arange(w)[None, :] + offs[:, 1:2]) // bs             # (n, W)
    bm = blocks[np.arange(n)[:, None, None], yy[:, :, None], xx[:, None, :]]
    np.copyto(img, _CONFUSE[img], where=bm == 1)
    img[bm == 2] = VOID


def render_view(config: WorldConfig, session: str, c: int, view: int,
                campus: Campus | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One label map ``(H, W)`` uint8 and its pose ``(3,)``: class ``c``, view ``view``."""
    cp = campus or Campus(config)
    scene = session_scene(cp, session, c)
    poses, pitch, rngs = sample_poses(cp, session, c, np.array([view]))
    return render_views(cp, scene, poses, pitch, rngs)[0], poses[0]
