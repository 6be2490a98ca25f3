"""Zenoh session settings in Zenoh's own vocabulary (the flags of ``zenohd`` and the examples).

``-m/--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--config`` (a JSON5 file), ``--cfg
KEY:VALUE`` (one JSON5 value at a config path, e.g. ``--cfg 'transport/link/tls/root_ca_certificate:"ca.pem"'``)
and ``--no-multicast-scouting``; plus ``--shared-memory``. Applied in that order of
increasing precedence: the file, then mode/endpoints/scouting/shared memory, then each
``--cfg``.

Shared memory is **off** unless asked for (``--shared-memory``, or ``--cfg
transport/shared_memory/enabled:true``, which wins): with Zenoh 1.10's default, every
same-host session that sends a few KB to a peer leaves a 16 MiB ``/dev/shm`` segment mapped
in that peer until it exits — a teacher serving many short student sessions grows without
bound (measured: +80 MB of RSS over 60 sessions; flat with it off). docs/deployment.md says
when turning it on pays.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from owdl_mesh.errors import ConfigError

__all__ = ["ZenohOptions", "add_zenoh_arguments", "open_session"]

MODES = ("peer", "client", "router")


@dataclass(frozen=True, kw_only=True)
class ZenohOptions:
    """How to open a Zenoh session. ``None`` fields leave Zenoh's (or the file's) value."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    cfg: tuple[str, ...] = ()
    multicast_scouting: bool = True
    shared_memory: bool = False

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)} (got {self.mode!r})")
        for item in self.cfg:
            if ":" not in item:
                raise ConfigError(f"--cfg takes KEY:VALUE with VALUE in JSON5 (got {item!r})")
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "cfg", tuple(self.cfg))

    @classmethod
    def loopback(cls, *, listen: list[str] | tuple[str, ...] = (),
                 connect: list[str] | tuple[str, ...] = (), mode: str = "peer") -> ZenohOptions:
        """Explicit endpoints and no multicast scouting: what tests and ``owdl demo`` use."""
        return cls(mode=mode, listen=tuple(listen), connect=tuple(connect), multicast_scouting=False)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohOptions:
        """The options given on a command line made by :func:`add_zenoh_arguments`."""
        return cls(mode=args.mode, connect=tuple(args.connect or ()), listen=tuple(args.listen or ()),
                   config_file=args.config, cfg=tuple(args.cfg or ()),
                   multicast_scouting=not args.no_multicast_scouting,
                   shared_memory=bool(getattr(args, "shared_memory", False)))

    def to_config(self) -> Any:
        """A ``zenoh.Config`` for these options (imports zenoh)."""
        import zenoh

        if self.config_file is not None:
            if not Path(self.config_file).is_file():
                raise ConfigError(f"zenoh config file {self.config_file!r} does not exist")
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises ZError with the parser's message
                raise ConfigError(f"cannot load zenoh config {self.config_file}: {exc}") from None
        else:
            conf = zenoh.Config()
        settings: list[tuple[str, str]] = []
        if self.mode is not None:
            settings.append(("mode", json.dumps(self.mode)))
        if self.connect:
            settings.append(("connect/endpoints", json.dumps(list(self.connect))))
        if self.listen:
            settings.append(("listen/endpoints", json.dumps(list(self.listen))))
        if not self.multicast_scouting:
            settings.append(("scouting/multicast/enabled", "false"))
        settings.append(("transport/shared_memory/enabled", "true" if self.shared_memory else "false"))
        for item in self.cfg:
            key, _, value = item.partition(":")
            settings.append((key.strip(), value))
        for key, value in settings:
            try:
                conf.insert_json5(key, value)
            except Exception as exc:
                raise ConfigError(f"zenoh config {key} = {value}: {exc}") from None
        return conf


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """Zenoh's standard session flags on ``p`` (see the module docstring)."""
    g = p.add_argument_group("zenoh session")
    g.add_argument("-m", "--mode", choices=MODES, default=None, help="zenoh mode (default: peer)")
    g.add_argument("-e", "--connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.168.1.2:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("-c", "--config", metavar="FILE", help="zenoh JSON5 configuration file")
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE",
                   help="set one zenoh config value (JSON5), e.g. 'scouting/gossip/enabled:false'")
    g.add_argument("--no-multicast-scouting", action="store_true",
                   help="disable multicast scouting (use explicit -e/-l endpoints)")
    g.add_argument("--shared-memory", action="store_true",
                   help="enable zenoh's shared-memory transport between same-host peers (off by "
                        "default: each client session leaves a 16 MiB segment mapped in the peer)")


def open_session(options: ZenohOptions) -> Any:
    """Open a zenoh session; close it with ``session.close()`` in a ``finally``."""
    import zenoh

    conf = options.to_config()
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise ConfigError(f"cannot open zenoh session: {exc}") from None
