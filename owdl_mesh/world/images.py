"""Camera images of the synthetic campus: an RGB picture drawn from each view's label map.

The world renders label maps (:mod:`owdl_mesh.world.synthetic`); a robot's camera gives
RGB images. This module draws the second from the first, so the paper's whole front end
(image → segmenter → label map → scene graph → GCN → RRF) runs end to end on the synthetic
world without any download.

Styles
------
``flat``
    Every pixel is its label's Cityscapes colour (:data:`~owdl_mesh.perception.segment.PALETTE`;
    void is black). The ``palette`` segmenter inverts it exactly, so the image path gives
    the label-map path's features bit for bit (tests/unit/test_images.py).
``textured``
    What a segmenter has to work for. Per label, the palette colour is modulated by texture
    fields: fine grain, coarse blotches (foliage, terrain), a window grid on buildings, a
    vertical gradient in the sky. Per session, lighting: a gain that falls with the date's
    darkness, a colour cast, foliage that browns as leaves fall and terrain that whitens
    under snow. Per image, an exposure jitter, a vertical shading ramp and Gaussian sensor
    noise (stronger in the dark). Nearest-palette-colour on these images is wrong on a
    sizeable share of pixels; a small network trained on a few of them does well.

Seeds: a view's image uses ``SeedSequence([world seed, TAG_IMAGE, session index, class,
view])`` and the session's lighting ``SeedSequence([world seed, TAG_IMAGE, session index])``,
so the same world gives byte-identical images on any machine with the same numpy.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from owdl_mesh.errors import ConfigError
from owdl_mesh.perception.labels import check_label_map
from owdl_mesh.perception.segment import PALETTE
from owdl_mesh.world.sessions import ALL_SESSIONS, appearance_of

__all__ = ["STYLES", "render_images", "image_rng"]

Style = Literal["flat", "textured"]
STYLES: tuple[str, ...] = ("flat", "textured")
TAG_IMAGE = 6

ROAD, SIDEWALK, BUILDING, WALL, FENCE, POLE, LIGHT, SIGN, VEG, TERRAIN, SKY = range(11)
VOID = 255

# Texture amplitudes per trainId: fine grain, coarse blotches, window grid.
_GRAIN = np.full(256, 0.06)
_BLOTCH = np.zeros(256)
_WINDOWS = np.zeros(256)
_GRAIN[[ROAD, SIDEWALK, TERRAIN]] = 0.12
_GRAIN[SKY] = 0.02
_BLOTCH[[VEG]] = 0.35
_BLOTCH[[TERRAIN]] = 0.18
_BLOTCH[[WALL, FENCE]] = 0.10
_WINDOWS[BUILDING] = 0.45
_WINDOWS[WALL] = 0.15

_BASE = np.zeros((256, 3))
_BASE[: len(PALETTE)] = PALETTE
_BASE[VOID] = (24, 22, 20)  # void: unlabelled clutter, dark
_BROWN = np.array((128, 96, 48), dtype=np.float64)
_SNOW = np.array((235, 238, 242), dtype=np.float64)


def image_rng(seed: int, session: str, *key: int) -> np.random.Generator:
    """The generator of a view's image (``key`` = class, view) or of a session's lighting."""
    si = ALL_SESSIONS.index(session)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, TAG_IMAGE, si, *key])))


def _session_palette(seed: int, session: str) -> tuple[np.ndarray, float, float]:
    """(base colour per label (256, 3), gain, noise sigma) of one session's light."""
    app = appearance_of(session)
    r = image_rng(seed, session)
    base = _BASE.copy()
    # leaves brown as they fall; snow whitens terrain (the label map says terrain there)
    base[8] = base[8] * (0.45 + 0.55 * app.foliage) + _BROWN * (0.55 - 0.55 * app.foliage)
    base[9] = base[9] * (1 - 0.8 * app.snow) + _SNOW * 0.8 * app.snow
    cast = np.clip(r.normal(1.0, 0.07, 3), 0.8, 1.2)
    gain = float(np.clip(1.0 - 0.6 * app.darkness + r.normal(0, 0.04), 0.35, 1.1))
    sigma = 3.0 + 14.0 * app.darkness
    return base * cast[None, :], gain, sigma


def _blotches(r: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """A smooth-ish random field in -1..1 at ``cell`` pixels per knot (nearest upsampling of
    a coarse grid, then a 2-tap blur along each axis)."""
    gh, gw = h // cell + 2, w // cell + 2
    f = r.uniform(-1, 1, (gh, gw))
    f = np.repeat(np.repeat(f, cell, 0), cell, 1)
    oy, ox = (int(v) for v in r.integers(0, cell, 2))
    f = f[oy:oy + h, ox:ox + w]
    f = 0.5 * (f + np.roll(f, cell // 2, 0))
    out: np.ndarray = 0.5 * (f + np.roll(f, cell // 2, 1))
    return out


def render_images(label_maps: np.ndarray, *, seed: int, session: str,
                  rngs: list[np.random.Generator], style: Style = "textured") -> np.ndarray:
    """RGB images ``(n, H, W, 3)`` uint8 of label maps ``(n, H, W)`` seen in ``session``.

    ``rngs`` one generator per map (:func:`image_rng` with the view's class and index);
    ``flat`` draws no random numbers.

    Raises
    ------
    ConfigError
        An unknown style, or not one generator per map.
    LabelMapError
        The maps are not ``(n, H, W)`` trainIds.
    """
    lm = check_label_map(label_maps, batch=True)
    if style not in STYLES:
        raise ConfigError(f"image style must be one of {', '.join(STYLES)} (got {style!r})")
    n, h, w = lm.shape
    if style == "flat":
        lut = np.zeros((256, 3), dtype=np.uint8)
        lut[: len(PALETTE)] = PALETTE
        out_flat: np.ndarray = lut[lm]
        return out_flat
    if len(rngs) != n:
        raise ConfigError(f"render_images needs one generator per label map (got {len(rngs)} for {n})")
    base, gain, sigma = _session_palette(seed, session)
    rows = (np.arange(h)[:, None] + 0.5) / h
    period_x = max(3, w // 24)
    period_y = max(3, h // 14)
    yy, xx = np.mgrid[0:h, 0:w]
    windows = (((xx % period_x) >= period_x // 3) & ((yy % period_y) >= period_y // 3)).astype(np.float64)
    sky_ramp = 0.25 * (rows - 0.5)          # brighter at the top of the sky
    out = np.empty((n, h, w, 3), dtype=np.uint8)
    for i, r in enumerate(rngs):
        lab = lm[i]
        grain = r.normal(0, 1, (h, w))
        blotch = _blotches(r, h, w, max(2, w // 20))
        mult = (1.0 + _GRAIN[lab] * grain + _BLOTCH[lab] * blotch - _WINDOWS[lab] * windows
                - np.where(lab == SKY, sky_ramp, 0.0))
        exposure = gain * float(np.clip(r.normal(1.0, 0.08), 0.7, 1.3))
        shade = 1.0 + float(r.normal(0, 0.08)) * (rows - 0.5)   # light from above or below
        img = base[lab] * (mult * shade * exposure)[:, :, None]
        img += r.normal(0, sigma, (h, w, 3))
        out[i] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out
