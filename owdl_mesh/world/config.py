"""World configuration: one frozen, keyword-only dataclass, loadable from TOML.

Every field enters :meth:`WorldConfig.cache_key`, so a changed setting never reads a stale
cache. Presets: :meth:`WorldConfig.default` (27 sessions × 100 classes × 100 views),
:meth:`WorldConfig.quick` (for ``owdl experiment --quick``) and :meth:`WorldConfig.tiny`
(for tests).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from owdl_mesh.config import known_fields, read_toml
from owdl_mesh.errors import ConfigError
from owdl_mesh.spec import RRF_K
from owdl_mesh.world.gcn_settings import GCNSettings
from owdl_mesh.world.sessions import ALL_SESSIONS

__all__ = ["WorldConfig", "FORMAT_VERSION"]

#: Bumped whenever rendering, graph building or the cache layout changes meaning.
FORMAT_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class WorldConfig(GCNSettings):
    """Settings of the synthetic campus world and its embedding.

    Parameters
    ----------
    seed:
        The world seed; every random draw derives from (seed, session, class, view).
    rows, cols:
        The place grid (``rows × cols`` classes).
    views_per_class:
        Views rendered per class and session.
    embedding_views_per_class:
        Views per class of the embedding session, which trains the GCN (default: the same
        as ``views_per_class``). :meth:`quick` renders 100 there so its GCN is the default
        world's exact GCN.
    difficulty:
        0..1. Scales viewpoint jitter, segmentation noise and how strongly the date changes
        the campus (foliage, snow, cars, construction, lighting). At the default the GCN
        trained on the embedding session reaches 40–80 % top-1 on the test session.
    resolution:
        ``(width, height)`` of the label maps, pixels. The scene-graph thresholds scale with
        the pixel count (docs/design.md §2.2).
    k:
        ``k`` of the k-hot RRF features.
    cell_size:
        Side of one grid cell, metres.
    fov_deg:
        Horizontal field of view of the camera, degrees.
    sessions:
        Session names to build (default: all 27). Must contain the embedding session.
    gcn_*:
        Embedding GCN settings and its training epochs and seed (:class:`GCNSettings`).
    """

    seed: int = 0
    rows: int = 10
    cols: int = 10
    views_per_class: int = 100
    embedding_views_per_class: int | None = None
    difficulty: float = 0.25
    resolution: tuple[int, int] = (64, 48)
    k: int = RRF_K
    cell_size: float = 40.0
    fov_deg: float = 90.0
    sessions: tuple[str, ...] = field(default=ALL_SESSIONS)

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ConfigError(msg)

        for name in ("seed", "rows", "cols", "views_per_class", "k"):
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool),
                 f"{name} must be an integer (got {v!r})")
        need(self.seed >= 0, f"seed must be >= 0 (got {self.seed})")
        self.check_gcn_settings()
        for name in ("rows", "cols", "views_per_class"):
            need(getattr(self, name) >= 1, f"{name} must be >= 1 (got {getattr(self, name)})")
        e = self.embedding_views_per_class
        need(e is None or (isinstance(e, int) and not isinstance(e, bool) and e >= 1),
             f"embedding_views_per_class must be an integer >= 1 or unset (got {e!r})")
        need(1 <= self.k <= self.rows * self.cols,
             f"k must be in 1..{self.rows * self.cols} (got {self.k})")
        need(isinstance(self.difficulty, (int, float)) and 0.0 <= self.difficulty <= 1.0,
             f"difficulty must be in 0..1 (got {self.difficulty!r})")
        res = tuple(self.resolution) if isinstance(self.resolution, (list, tuple)) else None
        need(res is not None and len(res) == 2 and all(isinstance(v, int) for v in res),
             f"resolution must be (width, height) integers (got {self.resolution!r})")
        need(16 <= res[0] <= 2048 and 12 <= res[1] <= 2048,
             f"resolution must be at least 16×12 and at most 2048×2048 (got {res})")
        object.__setattr__(self, "resolution", res)
        need(self.cell_size > 0, f"cell_size must be > 0 (got {self.cell_size})")
        need(20.0 <= self.fov_deg <= 150.0, f"fov_deg must be in 20..150 (got {self.fov_deg})")
        sessions = tuple(self.sessions)
        unknown = sorted(set(sessions) - set(ALL_SESSIONS))
        need(not unknown, f"unknown sessions {unknown} (expected NCLT dates of docs/design.md §5)")
        need(len(set(sessions)) == len(sessions), "sessions must not repeat")
        from owdl_mesh.world.sessions import EMBEDDING_SESSION
        need(EMBEDDING_SESSION in sessions,
             f"sessions must include the embedding session {EMBEDDING_SESSION}")
        object.__setattr__(self, "sessions", tuple(sorted(sessions)))

    # -- presets --------------------------------------------------------------------
    @classmethod
    def default(cls) -> WorldConfig:
        """27 sessions × 100 classes × 100 views (270,000 views)."""
        return cls()

    @classmethod
    def quick(cls) -> WorldConfig:
        """All 27 sessions and 100 classes, 20 views per class; 100 in the embedding session.

        For ``owdl experiment --quick`` (62,000 views, about a minute on 2 idle cores). Its
        embedding session and GCN settings equal the default world's, so its GCN is the
        default's exact GCN and every view it has is byte-identical to the default world's
        view of the same (session, class, view).
        """
        return cls(views_per_class=20, embedding_views_per_class=100)

    @classmethod
    def tiny(cls) -> WorldConfig:
        """4×4 classes, 16 views per class, 40×30 maps: builds in ~3 s on one core (tests).

        Its GCN still reaches about 50 % top-1 on the test session (chance: 6 %).
        """
        return cls(rows=4, cols=4, views_per_class=16, resolution=(40, 30), k=5,
                   gcn_width=64, gcn_epochs=20)

    # -- (de)serialisation ----------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every setting by name, TOML/JSON-ready (tuples as lists); ``from_dict`` of it
        gives an equal config, and :meth:`cache_key` hashes it."""
        d = dataclasses.asdict(self)
        d["resolution"] = list(self.resolution)
        d["sessions"] = list(self.sessions)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldConfig:
        """A config from a map of settings (lists accepted where a tuple is stored).

        Raises
        ------
        ConfigError
            A key is not a setting (named in the message), or a value is out of range.
        """
        kw = known_fields(cls, data, "world setting")
        for key in ("resolution", "sessions"):
            if key in kw and isinstance(kw[key], list):
                kw[key] = tuple(kw[key])
        try:
            return cls(**kw)
        except TypeError as exc:  # pragma: no cover - guarded by the check above
            raise ConfigError(str(exc)) from None

    @classmethod
    def from_toml(cls, path: str | Path) -> WorldConfig:
        """Read a TOML file: keys at top level or under a ``[world]`` table; unknown keys rejected."""
        p = Path(path)
        data = read_toml(p, "world config file")
        if "world" in data and isinstance(data["world"], dict):
            extra = sorted(set(data) - {"world"})
            if extra:
                raise ConfigError(f"unknown tables/keys {extra} next to [world] in {p}")
            data = data["world"]
        return cls.from_dict(data)

    def cache_key(self) -> str:
        """Hex digest of every setting and the format version (16 characters)."""
        d = self.to_dict()
        # Settings added after format 1 enter the key only when set, so existing caches
        # of worlds that do not use them stay valid.
        if d["embedding_views_per_class"] is None:
            del d["embedding_views_per_class"]
        blob = json.dumps({"format": FORMAT_VERSION, "world": d}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def n_classes(self) -> int:
        """C, the number of places the world will have: ``rows * cols``."""
        return self.rows * self.cols

    def views_in(self, session: str) -> int:
        """Views per class rendered in ``session``."""
        from owdl_mesh.world.sessions import EMBEDDING_SESSION

        if session == EMBEDDING_SESSION and self.embedding_views_per_class is not None:
            return self.embedding_views_per_class
        return self.views_per_class
