"""The embedding GCN's settings, one definition for every kind of world.

Both the synthetic campus (:class:`~owdl_mesh.world.config.WorldConfig`) and NCLT-format data
(:class:`~owdl_mesh.world.nclt.NCLTConfig`) train their embedding GCN on the embedding
session (docs/design.md §2.3); both configs are :class:`GCNSettings`, so the fields, their
defaults and their checks exist once. The fields stay flat (``gcn_width``, not
``gcn.width``): they are keys of the configs' TOML and of their cache keys.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from owdl_mesh.errors import ConfigError

__all__ = ["GCNSettings"]


@dataclass(frozen=True, kw_only=True)
class GCNSettings:
    """Settings of the embedding GCN and of its training (the paper gives none; these follow
    the same lab's public code).

    Parameters
    ----------
    gcn_layers, gcn_width:
        Message-passing layers L and their width.
    gcn_self_loops:
        Add each node's own features to its neighbours' sum.
    gcn_lr, gcn_batch_size, gcn_epochs, gcn_seed:
        Adam step size, minibatch size, passes over the embedding session, seed.
    """

    gcn_layers: int = 2
    gcn_width: int = 256
    gcn_self_loops: bool = False
    gcn_lr: float = 1e-3
    gcn_batch_size: int = 32
    gcn_epochs: int = 15
    gcn_seed: int = 0

    def check_gcn_settings(self) -> None:
        """Raise :class:`~owdl_mesh.errors.ConfigError` naming the first bad ``gcn_*`` field."""
        for name in ("gcn_layers", "gcn_width", "gcn_batch_size", "gcn_epochs", "gcn_seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f"{name} must be an integer (got {v!r})")
            if name != "gcn_seed" and v < 1:
                raise ConfigError(f"{name} must be >= 1 (got {v})")
        if not self.gcn_lr > 0:
            raise ConfigError(f"gcn_lr must be > 0 (got {self.gcn_lr})")

    def gcn_training(self) -> dict[str, Any]:
        """The keyword arguments of :func:`~owdl_mesh.perception.gcn.train_gcn`."""
        return {"epochs": self.gcn_epochs, "width": self.gcn_width, "layers": self.gcn_layers,
                "self_loops": self.gcn_self_loops, "lr": self.gcn_lr,
                "batch_size": self.gcn_batch_size, "seed": self.gcn_seed}
