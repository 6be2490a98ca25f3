"""The student side of the mesh: discovery, a request/reply client, and :class:`ZenohTeacher`.

:class:`ZenohTeacher` implements :class:`~owdl_mesh.transfer.link.TeacherLink` over Zenoh,
so the continual-learning manager drives a remote teacher exactly like a
:class:`~owdl_mesh.service.LocalTeacher`. Like it, ``transfer`` never raises for a
failed transfer: the outcome (refusal, dead peer, timeout, bad reply) is in the returned
:class:`~owdl_mesh.transfer.runner.TransferResult` with its stable code, and is written to
the student's ledger.

How a reply stream ends (DESIGN.md §6; docs/protocol.md §5) and what the client makes of it:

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
import re
import threading
import time
import uuid
from collections.abc import Iterable
from typing import Any

import numpy as np

from owdl_mesh.errors import (
    DecodeError,
    DuplicateRobot,
    MeshTimeout,
    OwdlError,
    PeerUnavailable,
    WireError,
)
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.mesh import keys
from owdl_mesh.service.client import (
    RetryPolicy,
    new_transfer_id,
    run_localize,
    run_transfer,
    send_receipt,
)
from owdl_mesh.service.envelope import (
    MAX_SMALL_RESULT,
    REPLY_SLACK,
    Assembler,
    ErrorFrame,
    decode_frame,
    encode_request,
)
from owdl_mesh.service.inbox import Inbox, purchase_key
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.runner import TransferResult

__all__ = ["Discovery", "MeshClient", "ZenohTeacher", "alive_robots"]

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
    """

    def __init__(self, session: Any, fleet: str, requester: str, *, timeout: float = 30.0,
                 bind_requester: bool = True) -> None:
        self.session = session
        self.fleet = keys.check_id(fleet, "fleet")
        self.requester = keys.check_id(requester, "requester id")
        self.timeout = float(timeout)
        self.bind_requester = bind_requester

    def request(self, robot: str, op: str, body: dict[str, Any], *, timeout: float | None = None,
                max_bytes: int = MAX_SMALL_RESULT) -> Any:
        """The result document of ``op`` on ``robot``, or the error as an exception."""
        import zenoh

        if op == "transfer":
            hold_student_token(self.session, self.fleet, self.requester)

        rid = new_transfer_id()
        payload = encode_request(op, request_id=rid, requester=self.requester, body=body)
        key = keys.op_key(self.fleet, robot, op, self.requester if self.bind_requester else None)
        deadline = self.timeout if timeout is None else float(timeout)
        asm = Assembler(rid, max_bytes=max_bytes)
        timed_out = False
        other: list[str] = []
        frame_cap = max_bytes + REPLY_SLACK
        t0 = time.monotonic()
        repliers: set[str] = set()
        for reply in self.session.get(key, payload=payload, timeout=deadline,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            zid = getattr(reply, "replier_id", None)
            if zid is not None:
                repliers.add(str(zid))
                if len(repliers) > 1:
                    raise DuplicateRobot(
                        f"two peers answered one {op} request as robot {robot!r} (Zenoh ids "
                        f"{', '.join(sorted(repliers))}): two processes serve that robot id; "
                        f"stop one, or give it another --robot")
            if reply.ok is not None:
                asm.add(decode_frame(reply.ok.payload.to_bytes(), max_bytes=frame_cap))
                continue
            raw = reply.err.payload.to_bytes()
            try:
                frame = decode_frame(raw, max_bytes=frame_cap)
            except WireError:
                # zenoh's own errors are plain strings; "Timeout" is the deadline
                text = raw.decode("utf-8", "replace")[:200]
                if text == "Timeout":
                    timed_out = True
                else:
                    other.append(text)
                continue
            if not isinstance(frame, ErrorFrame):
                raise DecodeError(f"a {frame.type} frame came as an error reply from {key}")
            asm.add(frame)
        if asm.error is not None:
            raise asm.error.to_exception(robot)
        if asm.end is not None:
            return asm.document()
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


_LOAD_FIELDS = ("queued", "running", "workers", "drain_s", "recent")
_ADDRESS = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]{1,253}):[0-9]{1,5}$")


def teacher_load(doc: Any) -> dict[str, float] | None:
    """The ``load`` a teacher announced beside its card (protocol.md §4.1), checked: each of
    ``queued``, ``running``, ``workers``, ``drain_s``, ``recent`` a finite number in
    [0, 10⁹]; anything else (absent, malformed, another type) is ``None``, i.e. unknown —
    a teacher cannot steer students by announcing nonsense, only by announcing load."""
    if not isinstance(doc, dict):
        return None
    out: dict[str, float] = {}
    for name in _LOAD_FIELDS:
        v = doc.get(name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1e9:
            return None  # NaN fails the range test too
        out[name] = float(v)
    return out


def metrics_address(value: Any) -> str | None:
    """A teacher's announced ``HOST:PORT`` metrics endpoint, or ``None`` when absent or not
    of that form (it ends up in a Prometheus targets file)."""
    if isinstance(value, str) and len(value) <= 260 and _ADDRESS.fullmatch(value):
        return value
    return None


_TOKENS: dict[tuple[int, str, str], tuple[Any, Any, str]] = {}
_TOKENS_LOCK = threading.Lock()


def hold_student_token(session: Any, fleet: str, requester: str) -> str:
    """Declare ``owdl/<fleet>/<requester>/student/<chunk>`` once per session (protocol.md
    §3) and return its random ``chunk``, which the session's transfer requests name
    (``student_token``). The token lives as long as the session, so a teacher sees it go
    when the student's session closes or dies, and stops that student's transfers instead
    of finishing them for nobody; a token of another session, even with this student's id,
    stops nothing (issue 20)."""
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


class ZenohTeacher:
    """A remote teacher as a :class:`~owdl_mesh.transfer.link.TeacherLink`.

    Parameters
    ----------
    session: an open ``zenoh.Session``.
    fleet, robot_id: the teacher's namespace and id.
    requester: this (student) robot's id.
    timeout: deadline for card/localize requests, and the slack added to a transfer's
        ``wall_time_s`` for its deadline (seconds). A transfer waits at most the smaller of
        the asked and the card's ``wall_time_s`` plus this, never a fixed long wait.
    ledger: the student's ledger; every transfer attempt is appended.
    retry: how transfers the teacher could not take (busy, unreachable, timed out) are
        retried (:class:`~owdl_mesh.service.client.RetryPolicy`; ``NO_RETRY`` for one try).
    inbox: keeps every delivered sample set on disk until :meth:`Inbox.forget`; a transfer
        whose purchase is already there (delivered, not yet learned: a restart) is answered
        from it without asking the teacher (:mod:`owdl_mesh.service.inbox`).
    """

    def __init__(self, session: Any, fleet: str, robot_id: str, *, requester: str,
                 timeout: float = 30.0, ledger: Ledger | None = None,
                 bind_requester: bool = True, retry: RetryPolicy | None = None,
                 inbox: Inbox | None = None) -> None:
        self._robot_id = keys.check_id(robot_id, "robot id")
        self.client = MeshClient(session, fleet, requester, timeout=timeout,
                                 bind_requester=bind_requester)
        self.timeout = float(timeout)
        self.ledger = ledger
        self.retry = RetryPolicy() if retry is None else retry
        self.inbox = inbox
        self._card: Card | None = None
        #: The load the teacher announced beside its card when it was last fetched
        #: (:func:`teacher_load`), and where it serves its metrics; ``None``: not announced.
        self.load: dict[str, float] | None = None
        self.metrics_address: str | None = None

    @property
    def robot_id(self) -> str:
        return self._robot_id

    def card(self, *, refresh: bool = False) -> Card:
        """The teacher's card (fetched once, then cached). Raises MeshError / WireError."""
        if self._card is None or refresh:
            doc = self.client.request(self._robot_id, "card", {})
            try:
                card = Card.from_dict(doc)
            except OwdlError as exc:
                raise DecodeError(f"card from {self._robot_id}: {exc}") from None
            if card.robot_id != self._robot_id:
                raise DecodeError(f"card from {self._robot_id} names robot {card.robot_id!r}")
            self._card = card
            self.load = teacher_load(doc.get("load"))
            self.metrics_address = metrics_address(doc.get("metrics"))
        return self._card

    def localize(self, x: np.ndarray, kind: str = "probs") -> np.ndarray:
        """The teacher's answers for ``x`` (float32 ``(n, N)``). Raises on any failure."""
        card = self.card()
        return run_localize(lambda body: self.client.request(self._robot_id, "localize", body), x,
                            kind, card=card, teacher=self._robot_id)

    def transfer(self, program: QuestionerProgram, budget: Budget, *, seed: int = 0,
                 params: dict[str, Any] | None = None, codec: str = "plain") -> TransferResult:
        """Run ``program`` on the teacher under ``budget``; never raises for its failure.

        With a teacher whose card lists them, the request carries the student's deadline
        (``deadline_s``: the teacher drops or cuts work nobody waits for any more) and the
        samples are acknowledged with a delivery receipt once they are in the ledger.
        """
        try:
            card: Card | None = self.card()
        except OwdlError:
            card = None  # the attempt itself reports the teacher's state
        # the teacher grants at most its card's wall time: do not wait for more than that
        wall = budget.wall_time_s if card is None else min(budget.wall_time_s, card.caps.wall_time_s)
        wait = wall + self.timeout
        features = card.features if card is not None else ()
        keep = None
        takes_receipts = "receipt" in features
        if self.inbox is not None and card is not None:
            inbox = self.inbox
            if takes_receipts:
                self.send_pending_receipts()
            key = purchase_key(teacher=self._robot_id, card_digest=card.digest(),
                               questioner_sha256=program.sha256, budget=budget, params=params,
                               codec=codec)
            kept = inbox.take(key)
            if kept is not None:
                log.info("student %s: %s's delivery %s is in the inbox (not learned before a "
                         "restart); using it instead of buying again", self.client.requester,
                         self._robot_id, kept.extra["transfer_id"])
                return kept

            def keep(result: TransferResult, row: LedgerEntry) -> None:
                inbox.put(key, result, teacher=self._robot_id, row=row, receipt=takes_receipts)

        def send(body: dict[str, Any]) -> Any:
            return self.client.request(self._robot_id, "transfer", body, timeout=wait,
                                       max_bytes=budget.max_reply_bytes + REPLY_SLACK)

        result = run_transfer(send, program, budget, seed=seed, params=params, codec=codec,
                              teacher=self._robot_id, n_inputs=lambda: self.card().n_inputs,
                              ledger=self.ledger, student=self.client.requester,
                              retry=self.retry,
                              deadline_s=wait if "deadline" in features else None,
                              student_token=(hold_student_token(self.client.session,
                                                                self.client.fleet,
                                                                self.client.requester)
                                             if "token" in features else None),
                              receipt=self._receipt if takes_receipts else None, keep=keep,
                              feature_space=lambda: self.card().feature_space)
        if self.inbox is not None and result.extra.get("receipt") == "acknowledged":
            self.inbox.acknowledged(result.extra["transfer_id"])
        return result

    def _receipt(self, transfer_id: str, sha: str) -> None:
        send_receipt(lambda body: self.client.request(self._robot_id, "receipt", body,
                                                      timeout=min(self.timeout, 10.0)),
                     transfer_id, sha, teacher=self._robot_id)

    def send_pending_receipts(self) -> int:
        """Send the receipts this student still owes this teacher; returns how many went.

        A student killed between its ``delivered`` row and its receipt (or before it heard
        the answer) restarts with the receipt ``pending`` in its inbox
        (:meth:`Inbox.pending_receipts`); each is sent once more, so the teacher's ledger
        ends ``delivered`` (a late receipt turns ``abandoned`` into ``delivered``; one the
        teacher had already taken is answered ``delivered`` again). One that fails stays
        pending for the next transfer with this teacher.
        """
        if self.inbox is None:
            return 0
        sent = 0
        for tid, sha in self.inbox.pending_receipts(self._robot_id):
            try:
                self._receipt(tid, sha)
            except OwdlError as exc:
                log.warning("student %s: the pending receipt for transfer %s did not reach %s "
                            "[%s]: %s", self.client.requester, tid, self._robot_id, exc.code, exc)
                continue
            self.inbox.acknowledged(tid)
            log.info("student %s: sent %s the receipt for transfer %s that an earlier run "
                     "owed it", self.client.requester, self._robot_id, tid)
            sent += 1
        return sent
