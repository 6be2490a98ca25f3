"""Who counts as a second teacher on one reply stream (``MeshClient.request``).

A reply that carries an owdl frame names the teacher's queryable; Zenoh's own error
replies (a timeout) name the runtime that made them, e.g. a router, with entity id 0. A
teacher stopped mid-transfer behind a router once read as ``mesh.duplicate`` — "two
processes serve that robot id" — because two such timeouts came from two Zenoh ids. The
session here is a stand-in: what is under test is the client's reading of a reply stream
that only a stalled router path produces.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from owdl_mesh.errors import DuplicateRobot, MeshTimeout
from owdl_mesh.mesh.student import MeshClient
from owdl_mesh.service.envelope import decode_request, encode_result


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


def _ok(data: bytes, zid: str):
    return SimpleNamespace(ok=SimpleNamespace(payload=_Payload(data)), err=None, replier_id=zid)


def _err(data: bytes, zid: str | None):
    return SimpleNamespace(ok=None, err=SimpleNamespace(payload=_Payload(data)), replier_id=zid)


class _Session:
    """Answers every get with the first frame of a real reply from ``teacher``, then what
    ``tail`` makes of the request id."""

    def __init__(self, tail) -> None:
        self.tail = tail

    def get(self, key, *, payload, timeout, consolidation):
        rid = decode_request(payload).request_id
        frames = list(encode_result(rid, {"blob": bytes(5000)}, chunk_bytes=1024))
        return [_ok(frames[0], "EntityGlobalId { zid: aa, eid: 6 }"), *self.tail(rid)]


def test_zenoh_timeouts_from_two_runtimes_are_a_timeout_not_a_second_robot():
    session = _Session(lambda rid: [_err(b"Timeout", "EntityGlobalId { zid: bb, eid: 0 }"),
                                    _err(b"Timeout", "EntityGlobalId { zid: cc, eid: 0 }")])
    client = MeshClient(session, "f", "s1")
    with pytest.raises(MeshTimeout, match="1 frame"):
        client.request("t1", "card", {})


def test_frames_from_two_queryables_are_still_two_robots():
    second = lambda rid: [_ok(list(encode_result(rid, {"blob": bytes(5000)}, chunk_bytes=1024))[1],  # noqa: E731
                              "EntityGlobalId { zid: dd, eid: 6 }")]
    client = MeshClient(_Session(second), "f", "s1")
    with pytest.raises(DuplicateRobot, match="two processes serve that robot id"):
        client.request("t1", "card", {})
