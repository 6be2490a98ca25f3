"""Lazy package exports: ``from owdl_mesh.x import Name`` without importing all of ``x`` up front.

Several packages must stay import-light (the sandboxed questioner runtime imports
``owdl_mesh`` and ``owdl_mesh.qkit``; the CLI should start fast), yet offer a curated
public API at the package level. A package lists ``name → module`` once and gets a module
``__getattr__`` that imports on first use::

    __all__ = ["Budget", "SampleSet"]
    __getattr__ = exports(__name__, {"Budget": "owdl_mesh.transfer.budget", ...})
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["exports"]


def exports(package: str, names: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` resolving each of ``names`` from its module on first access."""
    table = dict(names)

    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    return __getattr__
