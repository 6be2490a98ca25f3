"""The student side of the mesh: discovery, a request/reply client, and :class:`ZenohTeacher`.

:class:`ZenohTeacher` is the transport-neutral
:class:`~owdl_mesh.service.client.StudentClient` over Zenoh, the same client a
:class:`~owdl_mesh.service.LocalTeacher` runs in memory, so the continual-learning manager
drives a remote teacher exactly like a local one. Only the transport lives here: the
request's key, its reply stream, and the student's liveliness token.

How a reply stream ends (docs/protocol.md §5) and what the client makes of it:

=============================================  ===========================================
stream                                          result
=============================================  ===========================================
data… end (counts and sha256 agree)            the result document
error frame                                    the remote code's exception (``error_for_code``)
no reply at all, before the deadline           :class:`PeerUnavailable` (dead, ACL, oversize)
frames but no end marker, deadline reached     :class:`MeshTimeout`
frames but no end marker, stream closed        :class:`PeerUnavailable`
undecodable frame                              :class:`DecodeError` / ``wire.*``
=============================================  ===========================================
"""

from __future__ import annotations

import logging
import random
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from typing import Any

from owdl_mesh.errors import (
    DecodeError,
    DuplicateRobot,
    MeshTimeout,
    PeerUnavailable,
    WireError,
)
from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import keys
from owdl_mesh.service.client import (
    RetryPolicy,
    StudentClient,
    metrics_address,
    new_transfer_id,
    teacher_load,
)
from owdl_mesh.service.envelope import (
    MAX_SMALL_RESULT,
    REPLY_SLACK,
    Assembler,
    ErrorFrame,
    decode_frame,
    encode_request,
)
from owdl_mesh.service.inbox import Inbox

__all__ = ["Discovery", "MeshClient", "ZenohTeacher", "alive_robots", "hold_student_token",
           "teacher_load", "metrics_address"]

log = logging.getLogger("owdl_mesh.mesh.student")


class Discovery:
    """Teachers of ``fleet`` currently alive, from their liveliness tokens.

    Declares a liveliness subscriber with history, so tokens declared before it are seen
    too. :meth:`wait_for` blocks on a condition (no polling) until robots appear.
    """

    def __init__(self, session: Any, fleet: str) -> None:
        self.fleet = keys.check_id(fleet, "fleet")
        self._alive: set[str] = set()
        self._cv = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_pattern(self.fleet), self._on_token, history=True)

    def _on_token(self, sample: Any) -> None:
        robot = keys.robot_of_alive(str(sample.key_expr))
        if robot is None:
            return
        import zenoh

        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(robot)
            else:
                self._alive.discard(robot)
            self._cv.notify_all()

    @property
    def alive(self) -> frozenset[str]:
        """The teachers whose liveliness token is seen now (a snapshot)."""
        with self._cv:
            return frozenset(self._alive)

    def wait_for(self, robots: Iterable[str] = (), *, count: int = 1, timeout: float = 30.0,
                 gone: bool = False) -> frozenset[str]:
        """Wait until every robot in ``robots`` (or at least ``count`` robots) is alive.

        With ``gone=True`` wait until every robot in ``robots`` has disappeared instead.
        Raises :class:`PeerUnavailable` on timeout, naming what is missing.
        """
        want = set(robots)

        def done() -> bool:
            if gone:
                return not (want & self._alive)
            return want <= self._alive if want else len(self._alive) >= count

        with self._cv:
            if not self._cv.wait_for(done, timeout=timeout):
                if gone:
                    raise PeerUnavailable(f"robots {sorted(want & self._alive)} still alive after {timeout} s")
                missing = sorted(want - self._alive) if want else f"{count - len(self._alive)} more"
                raise PeerUnavailable(f"no liveliness token from {missing} in fleet "
                                      f"{self.fleet!r} within {timeout} s (alive: {sorted(self._alive)})")
            return frozenset(self._alive)

    def wait_change(self, seen: frozenset[str], timeout: float) -> frozenset[str]:
        """The robots alive once the set differs from ``seen``, or after ``timeout`` seconds."""
        with self._cv:
            self._cv.wait_for(lambda: frozenset(self._alive) != seen, timeout=timeout)
            return frozenset(self._alive)

    def close(self) -> None:
        """Stop watching liveliness (undeclare the subscriber)."""
        self._sub.undeclare()

    def __enter__(self) -> Discovery:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def alive_robots(session: Any, fleet: str, timeout: float = 2.0) -> list[str]:
    """One-shot liveliness query: the robots of ``fleet`` alive now, sorted."""
    out = set()
    for reply in session.liveliness().get(keys.alive_pattern(fleet), timeout=timeout):
        if reply.ok is not None:
            robot = keys.robot_of_alive(str(reply.ok.key_expr))
            if robot:
                out.add(robot)
    return sorted(out)


class MeshClient:
    """Send one request and read its reply stream (the table in the module docstring).

    Parameters
    ----------
    session: an open ``zenoh.Session``.
    fleet: the fleet namespace.
    requester: this robot's id, sent in every request.
    timeout: default deadline of one request in seconds.
    bind_requester: put the requester id in the key (``…/<op>/<requester>``) so an ACL on
        the TLS identity can authorise it.

    Requests to a robot go out as envelope version 1 until its card has been read through
    this client; from then on as version 2 (one reply frame per answer up to 1 MiB) if the
    card lists ``wire2``, else still 1 (:attr:`wire`, docs/protocol.md §5.1).
    """

    def __init__(self, session: Any, fleet: str, requester: str, *, timeout: float = 30.0,
                 bind_requester: bool = True) -> None:
        self.session = session
        self.fleet = keys.check_id(fleet, "fleet")
        self.requester = keys.check_id(requester, "requester id")
        self.timeout = float(timeout)
        self.bind_requester = bind_requester
        #: The envelope version each robot is asked in, learnt from its last card read here.
        self.wire: dict[str, int] = {}

    def request(self, robot: str, op: str, body: dict[str, Any], *, timeout: float | None = None,
                max_bytes: int = MAX_SMALL_RESULT) -> Any:
        """The result document of ``op`` on ``robot``, or the error as an exception."""
        import zenoh

        if op == "transfer":
            hold_student_token(self.session, self.fleet, self.requester)

        rid = new_transfer_id()
        v = self.wire.get(robot, 1)
        payload = encode_request(op, request_id=rid, requester=self.requester, body=body, v=v)
        key = keys.op_key(self.fleet, robot, op, self.requester if self.bind_requester else None)
        deadline = self.timeout if timeout is None else float(timeout)
        asm = Assembler(rid, max_bytes=max_bytes, v=v)
        timed_out = False
        other: list[str] = []
        frame_cap = max_bytes + REPLY_SLACK
        t0 = time.monotonic()
        repliers: set[str] = set()
        for reply in self.session.get(key, payload=payload, timeout=deadline,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                _one_replier(repliers, reply, op, robot)
                asm.add(decode_frame(reply.ok.payload.to_bytes(), max_bytes=frame_cap))
                continue
            raw = reply.err.payload.to_bytes()
            try:
                frame = decode_frame(raw, max_bytes=frame_cap)
            except WireError:
                # zenoh's own errors are plain strings; "Timeout" is the deadline. They name
                # the runtime that made them (a router's, this session's), not a robot, so
                # they never count as a second teacher
                text = raw.decode("utf-8", "replace")[:200]
                if text == "Timeout":
                    timed_out = True
                else:
                    other.append(text)
                continue
            _one_replier(repliers, reply, op, robot)
            if not isinstance(frame, ErrorFrame):
                raise DecodeError(f"a {frame.type} frame came as an error reply from {key}")
            asm.add(frame)
        if asm.error is not None:
            raise asm.error.to_exception(robot)
        if asm.end is not None:
            doc = asm.document(views=op == "localize")  # an answer's array: a view, not a copy
            if op == "card":
                features = doc.get("features") if isinstance(doc, dict) else None
                self.wire[robot] = 2 if isinstance(features, list) and "wire2" in features else 1
            return doc
        waited = time.monotonic() - t0
        if timed_out:
            raise MeshTimeout(f"no end of reply from {key} within {deadline:g} s "
                              f"({asm.frames} frame(s) received)")
        if asm.frames == 0:
            raise PeerUnavailable(
                f"no reply from {key} after {waited:.2f} s: the teacher is gone, an ACL denied "
                f"the query, or the reply was too large{' (' + '; '.join(other) + ')' if other else ''}")
        raise PeerUnavailable(f"reply stream from {key} ended without an end marker "
                              f"({asm.frames} frame(s)); the teacher died mid-reply?")


def _one_replier(repliers: set[str], reply: Any, op: str, robot: str) -> None:
    """Note who sent ``reply`` (a frame of ours); raise :class:`DuplicateRobot` at a second
    sender. Only replies that carry an owdl frame are counted: Zenoh's own error replies
    (a timeout) come from the runtime that made them, e.g. a router, with entity id 0."""
    zid = getattr(reply, "replier_id", None)
    if zid is None:
        return
    repliers.add(str(zid))
    if len(repliers) > 1:
        raise DuplicateRobot(
            f"two peers answered one {op} request as robot {robot!r} (Zenoh ids "
            f"{', '.join(sorted(repliers))}): two processes serve that robot id; "
            f"stop one, or give it another --robot")


_TOKENS: dict[tuple[int, str, str], tuple[Any, Any, str]] = {}
_TOKENS_LOCK = threading.Lock()


def hold_student_token(session: Any, fleet: str, requester: str) -> str:
    """Declare ``owdl/<fleet>/<requester>/student/<chunk>`` once per session (protocol.md
    §3) and return its random ``chunk``, which the session's transfer requests name
    (``student_token``). The token lives as long as the session, so a teacher sees it go
    when the student's session closes or dies, and stops that student's transfers instead
    of finishing them for nobody; a token of another session, even with this student's id,
    stops nothing."""
    key = (id(session), fleet, requester)
    with _TOKENS_LOCK:
        for k in [k for k, (s, _, _) in _TOKENS.items() if _closed(s)]:
            del _TOKENS[k]  # closed sessions took their tokens with them
        held = _TOKENS.get(key)
        if held is not None and held[0] is session:
            return held[2]
        chunk = uuid.uuid4().hex
        token = session.liveliness().declare_token(keys.student_key(fleet, requester, chunk))
        _TOKENS[key] = (session, token, chunk)
        return chunk


def _closed(session: Any) -> bool:
    is_closed = getattr(session, "is_closed", None)
    return bool(is_closed()) if callable(is_closed) else False


class ZenohTeacher(StudentClient):
    """A remote teacher as a :class:`~owdl_mesh.transfer.link.TeacherLink`: the shared
    :class:`~owdl_mesh.service.client.StudentClient` over a Zenoh session.

    Parameters
    ----------
    session: an open ``zenoh.Session``.
    fleet, robot_id: the teacher's namespace and id.
    requester: this (student) robot's id.
    timeout, ledger, inbox: as for :class:`~owdl_mesh.service.client.StudentClient`.
    bind_requester: put the requester id in the key (:class:`MeshClient`).
    retry: how transfers the teacher could not take are retried (default
        :class:`~owdl_mesh.service.client.RetryPolicy`; ``NO_RETRY`` for one try).
    sleep, rng: how retries wait and draw their jitter (a test scripts them).
    """

    def __init__(self, session: Any, fleet: str, robot_id: str, *, requester: str,
                 timeout: float = 30.0, ledger: Ledger | None = None,
                 bind_requester: bool = True, retry: RetryPolicy | None = None,
                 inbox: Inbox | None = None, sleep: Callable[[float], None] = time.sleep,
                 rng: random.Random | None = None) -> None:
        self.client = MeshClient(session, fleet, requester, timeout=timeout,
                                 bind_requester=bind_requester)
        super().__init__(_ZenohTransport(self.client, keys.check_id(robot_id, "robot id")),
                         timeout=timeout, ledger=ledger,
                         retry=RetryPolicy() if retry is None else retry, inbox=inbox,
                         sleep=sleep, rng=rng)


class _ZenohTransport:
    """One teacher's requests through a :class:`MeshClient` (a :class:`Transport`)."""

    def __init__(self, client: MeshClient, teacher: str) -> None:
        self.client = client
        self.teacher = teacher

    @property
    def requester(self) -> str:
        return self.client.requester

    def request(self, op: str, body: dict[str, Any], *, timeout: float,
                max_bytes: int = MAX_SMALL_RESULT) -> Any:
        return self.client.request(self.teacher, op, body, timeout=timeout, max_bytes=max_bytes)

    def student_token(self) -> str | None:
        return hold_student_token(self.client.session, self.client.fleet, self.client.requester)
