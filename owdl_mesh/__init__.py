"""owdl_mesh: teaching robots unfamiliar places through other robots.

Data flows through the subpackages in this order (see docs/architecture.md)::

    places → world → perception → localizers → transfer ⇄ sandbox → learning → experiment
                                                   └── mesh (Zenoh) ── ledger

This module stays import-light on purpose: sandboxed questioners import
``owdl_mesh.qkit``, which must not pull in torch, zenoh or anything with side effects.
"""

from owdl_mesh.spec import PROTOCOL_VERSION

__version__ = "0.1.0"
