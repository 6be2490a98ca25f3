"""Worlds (docs/design.md §2, §5): the synthetic campus and NCLT-format data, as per-session datasets.

``load_world(config)`` gives a :class:`World` whose ``features(session)`` is a
:class:`FeatureSet` (k-hot RRF ``x``, GCN ``probs``, class, pose). Import-light: torch is
imported only when a world is built or its GCN is loaded.
"""

from owdl_mesh.world.cache import FeatureSet, World, default_cache_dir
from owdl_mesh.world.config import WorldConfig
from owdl_mesh.world.dataset import cached_world, load_world, tiny_world
from owdl_mesh.world.nclt import NCLTConfig, load_nclt
from owdl_mesh.world.sessions import (
    ALL_SESSIONS,
    EMBEDDING_SESSION,
    TEST_SESSION,
    TRAINING_SESSIONS,
)

__all__ = [
    "WorldConfig", "World", "FeatureSet", "load_world", "load_nclt", "NCLTConfig",
    "cached_world", "default_cache_dir", "tiny_world", "ALL_SESSIONS", "EMBEDDING_SESSION", "TEST_SESSION",
    "TRAINING_SESSIONS",
]
