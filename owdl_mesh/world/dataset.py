"""The public entry to the synthetic world: :func:`load_world`, :func:`cached_world`.

::

    load_world(config)
    ├── cache hit?  → World over <cache>/world-<config.cache_key()>/      (seconds)
    └── build.build_world_dir into <cache>/.world-<key>.tmp-…, then cache.publish_dir
        (a temp dir, then rename: atomic; a concurrent builder's result is kept)

The cache layout and its reader and writer are :mod:`owdl_mesh.world.cache`; rendering,
scene graphs and GCN training are :mod:`owdl_mesh.world.build`. The reader's types are
re-exported here and from :mod:`owdl_mesh.world`.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from owdl_mesh.errors import WorldError
from owdl_mesh.world.build import build_world_dir
from owdl_mesh.world.cache import FeatureSet, World, cache_root, default_cache_dir, publish_dir
from owdl_mesh.world.config import WorldConfig

__all__ = ["FeatureSet", "World", "load_world", "cached_world", "default_cache_dir", "tiny_world"]


def load_world(config: WorldConfig | None = None, cache_dir: str | Path | None = None,
               progress: bool = True, workers: int | None = None) -> World:
    """The synthetic world for ``config``: loaded from the cache, built first if missing.

    Parameters
    ----------
    config: default :meth:`WorldConfig.default`.
    cache_dir: default :func:`default_cache_dir` (``$OWDL_CACHE`` or ``~/.cache/owdl_mesh``).
    progress: a tqdm bar on stderr while building.
    workers: processes for rendering (spawn context); default all cores.
    """
    cfg = config or WorldConfig.default()
    if not isinstance(cfg, WorldConfig):
        raise WorldError(f"config must be a WorldConfig (got {type(cfg).__name__})")
    root = cache_root(cache_dir)
    final = root / f"world-{cfg.cache_key()}"
    if not (final / "meta.json").exists():
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise WorldError(f"cannot create cache directory {root}: {exc}") from None
        tmp = root / f".world-{cfg.cache_key()}.tmp-{os.getpid()}-{time.time_ns()}"
        try:
            build_world_dir(cfg, tmp, progress=progress, workers=workers)
            publish_dir(tmp, final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return World(final, cfg)


def cached_world(config: WorldConfig, cache_dir: str | Path | None = None) -> World | None:
    """The world for ``config`` if it is in the cache, else ``None`` (never builds)."""
    root = cache_root(cache_dir)
    final = root / f"world-{config.cache_key()}"
    return World(final, config) if (final / "meta.json").exists() else None


def tiny_world(cache_dir: str | Path | None = None) -> World:
    """The :meth:`WorldConfig.tiny` world (built in-process in a few seconds; for tests)."""
    return load_world(WorldConfig.tiny(), cache_dir=cache_dir, progress=False, workers=1)
