"""Loading configuration: strict maps and TOML files, one way for every settings class.

Every settings object of the project (``Budget``, ``Card``, ``WorldConfig``,
``LearningConfig``, ``ExperimentConfig``, model metadata, mesh policies) is a frozen,
keyword-only dataclass or a pydantic model validated on construction. What they share is
how a decoded map or a TOML file becomes their keyword arguments: unknown keys are rejected
by name, with the known ones listed, and file problems become a
:class:`~owdl_mesh.errors.ConfigError` naming the file — never a traceback.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from owdl_mesh.errors import ConfigError, OwdlError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10
    tomllib = None

__all__ = ["known_fields", "read_toml"]


def known_fields(cls: type, data: Any, what: str, *,
                 error: type[OwdlError] = ConfigError) -> dict[str, Any]:
    """``data`` as keyword arguments for dataclass ``cls``, or ``error`` naming what is wrong.

    Parameters
    ----------
    cls: the dataclass whose field names are the accepted keys.
    data: the decoded map (from msgpack, JSON or TOML).
    what: the noun used in messages, e.g. ``"budget field"`` →
        ``"unknown budget field(s): max_fun (known: ...)"``.
    error: the exception class to raise (``ModelError`` for model files, say).

    Returns a shallow copy of ``data``; values are not converted or validated here — the
    class's own ``__post_init__`` does that.
    """
    if not isinstance(data, dict):
        raise error(f"{what}s must be a map (got {type(data).__name__})")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(map(str, data)) - known)
    if unknown:
        raise error(f"unknown {what}(s): {', '.join(unknown)} "
                    f"(known: {', '.join(sorted(known))})")
    return dict(data)


def read_toml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file is a ConfigError."""
    p = Path(path)
    if tomllib is None:  # pragma: no cover - 3.10
        raise ConfigError(f"reading {what} {p} needs Python >= 3.11 (tomllib)")
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read {what} {p}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p} is not valid TOML: {exc}") from None
