"""Shared pieces of the integration tier: real Zenoh peers on tcp/127.0.0.1, multicast scouting off, free ports.

Sessions are closed in ``finally`` blocks; readiness is waited for by liveliness
(:class:`owdl_mesh.mesh.Discovery`), never by sleeping.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from owdl_mesh.localizers import PrototypeLocalizer, ReplayBuffer
from owdl_mesh.mesh import ZenohOptions, open_session
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import TeacherModel

FLEET = "itest"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@contextmanager
def session(*, listen: list[str] = (), connect: list[str] = ()) -> Iterator[Any]:  # type: ignore[assignment]
    s = open_session(ZenohOptions.loopback(listen=list(listen), connect=list(connect)))
    try:
        yield s
    finally:
        s.close()


def prototype_model(classes=(3, 7, 11, 19), seed: int = 0, replay: bool = True) -> TeacherModel:
    loc = PrototypeLocalizer.random(np.asarray(classes), n_classes=100, seed=seed)
    rb = None
    if replay:
        rng = np.random.default_rng(seed)
        x = np.repeat(loc.prototypes, 3, axis=0) + rng.normal(0, 0.01, (3 * len(classes), 100)).astype(np.float32)
        rb = ReplayBuffer(x.astype(np.float32), np.repeat(np.asarray(classes, np.int64), 3))
    return TeacherModel(loc, rb)


CAPS = Budget(max_questions=5000, max_per_class=10, max_total=200, max_replay_per_class=2,
              wall_time_s=30.0)
