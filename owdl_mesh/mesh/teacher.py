"""The teacher peer: a :class:`~owdl_mesh.service.TeacherService` served on a Zenoh session.

This module is plumbing only; what the teacher answers and records is the service's.
Threads and queues (docs/design.md, "Zenoh facts": a Zenoh callback must never block)::

    zenoh callback thread ── size cap, decode envelope, key/requester check ── card: answer inline
          │ (cheap, bounded)          receipt for an id not awaited: refuse inline, from memory
          │                                       (ReceiptGuard)              else: Admission.offer
          ▼                                        full → mesh.busy (transfer: a place in line)
    FairQueue per op (localize | transfer | receipt): one FIFO per requester, served
          │  round-robin, at most ``queue_size`` waiting in all and ``per_requester`` per
          │  requester; the transfer queue's room goes to its waiting line's head first
          ▼
    worker threads (``localize_workers`` / ``transfer_workers``; one for receipts) ──
          service.handle ── reply frames (data…, end | error) ── query.drop() in ``finally``
    sweeper thread ── service.sweep(): served replies whose receipt never came → abandoned
    token subscriber ── a student's session gone → its queued and running transfers stop
                        (StudentTokens)

Round-robin across requesters is what makes service fair: a student that floods the
teacher waits behind its own requests, not in front of everyone else's; the waiting line
makes admission fair too: a student refused under steady load is let in at its turn, not
whenever its retry happens to find room (:mod:`owdl_mesh.mesh.admission`).

Every transfer request that reaches the service is written to the teacher's ledger by the
service; requests that cannot even be decoded are not (they have no transfer id) and get a
``wire.*`` error frame.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import threading
import time
from collections.abc import Sequence
from typing import Any

from owdl_mesh import faults
from owdl_mesh.errors import (
    AccessDenied,
    Busy,
    ConfigError,
    DecodeError,
    OversizeError,
    OwdlError,
)
from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import keys
from owdl_mesh.mesh.admission import TRANSFER_LINE, Admission, FairQueue
from owdl_mesh.mesh.heap import tune_heap
from owdl_mesh.mesh.receipt_guard import ReceiptGuard
from owdl_mesh.mesh.tokens import StudentTokens
from owdl_mesh.service.envelope import (
    CHUNK_BYTES,
    MAX_REQUEST_BYTES,
    ReceiptBody,
    Request,
    TransferBody,
    decode_request,
    encode_result,
    error_frame,
)
from owdl_mesh.service.policy import Context, Mod, Reply
from owdl_mesh.service.teacher import TeacherService
from owdl_mesh.spec import OPS, RECEIPT_WINDOW_S, RRF_K
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import Runner

__all__ = ["FairQueue", "TeacherPeer", "tune_heap", "answers_wildcard"]

log = logging.getLogger("owdl_mesh.mesh.teacher")


class TeacherPeer:
    """Serve a :class:`TeacherService` as robot ``robot_id`` of ``fleet`` on a Zenoh ``session``.

    Parameters
    ----------
    session: an open ``zenoh.Session`` (owned by the caller, closed after this peer).
    fleet, robot_id: key namespace ``owdl/<fleet>/<robot_id>/…`` (see :mod:`.keys`).
    model, caps, runner, k, classes, middlewares, ledger: the teacher, as for
        :class:`TeacherService` (``middlewares`` are its ``mods``); or pass ``service``.
    service: an existing service to serve instead (then leave the teacher arguments out).
    localize_workers, transfer_workers: threads per op (two transfer workers by default, so
        one slow or hung questioner does not hold every student; each runs in its own
        sandbox child, and the policy's window reserves a transfer's most usage before it
        runs, so concurrent transfers cannot overspend an allowance).
    queue_size, per_requester: bounds of each op's :class:`FairQueue`.
    transfer_line: how many requesters refused for want of room may hold a place in line
        for the transfer queue (``0``: none; :class:`FairQueue`).
    max_request_bytes: requests larger than this are refused before decoding.
    chunk_bytes: bytes of the result document per data frame.
    receipt_window_s: how long a served reply waits for the student's delivery receipt
        before the ledger records it ``abandoned`` (:class:`TeacherService`).
    alive_check_s: at most how long :meth:`start` waits for liveliness replies when it
        checks that no other teacher serves ``robot_id`` (seconds; replies from connected
        peers come at once).
    observer: told of every request as it is served (``request(op, nbytes)``,
        ``refused_busy(op)``, ``served(op, seconds, reply, requester)``); a
        :class:`~owdl_mesh.mesh.metrics.TeacherMetrics` counts them for Prometheus.
    metrics_address: ``HOST:PORT`` of this peer's Prometheus endpoint, announced beside
        the card (``owdl peers --format prometheus-sd`` turns it into scrape targets).

    Use as a context manager, or call :meth:`start` then :meth:`close` in a ``finally``.
    """

    # keyword-only, each one a documented setting of the peer with a default
    def __init__(self, session: Any, *, fleet: str, robot_id: str, model: TeacherModel | None = None,  # noqa: PLR0913
                 caps: Budget | None = None, runner: Runner | None = None, k: int = RRF_K,
                 classes: Sequence[int] | None = None, middlewares: Sequence[Mod] = (),
                 ledger: Ledger | None = None, service: TeacherService | None = None,
                 localize_workers: int = 2, transfer_workers: int = 2, queue_size: int = 16,
                 per_requester: int = 4, max_request_bytes: int = MAX_REQUEST_BYTES,
                 chunk_bytes: int = CHUNK_BYTES, alive_check_s: float = 2.0,
                 receipt_window_s: float = RECEIPT_WINDOW_S, transfer_line: int = TRANSFER_LINE,
                 observer: Any = None, metrics_address: str | None = None) -> None:
        self.session = session
        self.observer = observer
        self.metrics_address = metrics_address
        self.fleet = keys.check_id(fleet, "fleet")
        self.robot_id = keys.check_id(robot_id, "robot id")
        if service is None:
            if model is None or caps is None or runner is None:
                raise ConfigError("TeacherPeer needs a service, or model, caps and runner")
            service = TeacherService(robot_id, model, caps, runner, k=k, classes=classes,
                                     mods=middlewares, ledger=ledger,
                                     max_request_bytes=max_request_bytes,
                                     receipt_window_s=receipt_window_s)
        elif service.robot_id != robot_id:
            raise ConfigError(f"service is robot {service.robot_id!r}, peer is {robot_id!r}")
        self.service = service
        self.max_request_bytes = max_request_bytes
        self.chunk_bytes = chunk_bytes
        self.alive_check_s = alive_check_s
        self.admission = Admission(self.robot_id, {"localize": localize_workers,
                                                   "transfer": transfer_workers, "receipt": 1},
                                   queue_size=queue_size, per_requester=per_requester,
                                   transfer_line=transfer_line)
        self.tokens = StudentTokens(session, self.fleet, self.robot_id, alive_check_s=alive_check_s)
        self.receipts = ReceiptGuard(self.robot_id)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._token: Any = None
        self._lock = threading.Lock()
        self._stats = {"served": 0, "refused": 0, "busy": 0, "bad": 0}

    @property
    def card(self) -> Card:
        """The card the service publishes (it changes with the model)."""
        return self.service.card

    @property
    def model(self) -> TeacherModel:
        """The model the service answers with now."""
        return self.service.model

    @property
    def ledger(self) -> Ledger | None:
        """The service's audit ledger, or None when it keeps none."""
        return self.service.ledger

    @property
    def stats(self) -> dict[str, int]:
        """Requests ``served``, ``refused``, refused ``busy``, ``bad`` (undecodable or
        denied), and receipts for transfers not awaited (``receipt_unknown``; of them
        ``receipt_dropped`` unanswered)."""
        with self._lock:
            out = dict(self._stats)
        out.update(receipt_unknown=self.receipts.unknown, receipt_dropped=self.receipts.dropped)
        return out

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> TeacherPeer:
        """Serve: refuse a robot id already alive, then workers, queryables, token.

        Raises
        ------
        ConfigError
            When a liveliness token ``owdl/<fleet>/<robot_id>/alive`` is already visible
            from this session: another teacher serves this id (two would split every
            reply stream and bill requests twice). Only peers this session reaches are
            seen; two teachers started at the same instant can both pass.
        """
        self._refuse_duplicate()
        for op, n in self.admission.workers.items():
            for i in range(n):
                t = threading.Thread(target=self._work, args=(op,), daemon=True,
                                     name=f"owdl-{self.robot_id}-{op}-{i}")
                t.start()
                self._threads.append(t)
        sweeper = threading.Thread(target=self._sweep, daemon=True, name=f"owdl-{self.robot_id}-sweep")
        sweeper.start()
        self._threads.append(sweeper)
        # a student whose session closes takes its token with it: stop its work
        self._decls.append(self.tokens.declare())
        for op in OPS:
            self._decls.append(self.session.declare_queryable(
                keys.queryable_key(self.fleet, self.robot_id, op), self._callback(op)))
        # The token goes last: whoever sees it can already reach every queryable.
        self._token = self.session.liveliness().declare_token(keys.alive_key(self.fleet, self.robot_id))
        return self

    def _refuse_duplicate(self) -> None:
        key = keys.alive_key(self.fleet, self.robot_id)
        for reply in self.session.liveliness().get(key, timeout=self.alive_check_s):
            if reply.ok is not None:
                raise ConfigError(
                    f"robot id {self.robot_id!r} is already served in fleet {self.fleet!r} (its "
                    f"liveliness token {key} is alive on this network); start this teacher with "
                    f"another robot id, or stop the other one (a teacher that just died lapses "
                    f"within Zenoh's lease, 10 s by default)")

    def _callback(self, op: str) -> Any:
        def on_query(query: Any) -> None:
            self._on_query(op, query)

        return on_query

    def close(self) -> None:
        """Withdraw the token and queryables, refuse what waits, stop the workers."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for d in self._decls:
            d.undeclare()
        self._decls.clear()
        for query, request, _ in self.admission.close():
            _send_error(query, request.request_id, Busy(f"teacher {self.robot_id!r} is shutting down"))
        self._stop.set()
        for t in self._threads:
            t.join(timeout=60)
        self._threads.clear()

    def __enter__(self) -> TeacherPeer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the zenoh callback: cheap work only -------------------------------------------
    def _on_query(self, op: str, query: Any) -> None:
        request_id = "-"
        key = str(query.key_expr)
        if "*" in key and not answers_wildcard(key, op):
            query.drop()  # another of this teacher's queryables gives the one refusal
            return
        try:
            request, size = _decode(query, self.max_request_bytes)
            request_id = request.request_id
            if self.observer is not None:
                self.observer.request(op, size)
            if "*" in key:
                raise DecodeError(f"request keys must name one robot and one op "
                                  f"(owdl/<fleet>/<robot>/<op>[/<requester>]); {key!r} is a wildcard")
            if request.op != op:
                raise DecodeError(f"request op {request.op!r} sent to the {op} key")
            ctx = _context(key, op, request, self.fleet, self.robot_id)
            if isinstance(request.body, ReceiptBody) and not self.service.awaits_receipt(
                    request.body.transfer_id, ctx.requester):
                refusal = self.receipts.refusal(request.body.transfer_id, ctx.requester)
                if refusal is None:
                    query.drop()
                else:
                    _send_error(query, request.request_id, refusal)
                return
            if op == "card":
                reply = self.service.handle(request, ctx)
                if reply.ok:  # the load rides beside the card: not in it, so not in its digest
                    extra: dict[str, Any] = {"load": self.load_doc()}
                    if self.metrics_address is not None:
                        extra["metrics"] = self.metrics_address
                    reply = dataclasses.replace(reply, doc={**reply.document(), **extra})
                self._answer(query, request, reply)
                query.drop()
                return
            token = self.tokens.key_of(request)
            self.tokens.track(token, ctx.gone, add=True)
            try:
                self.admission.offer(op, request.requester, (query, request, ctx))
            except Busy:
                self.tokens.track(token, ctx.gone, add=False)
                self._count("busy")
                if self.observer is not None:
                    self.observer.refused_busy(op)
                raise
            return  # the worker finishes the query
        except MemoryError:  # a payload that decodes into more than this process can hold
            self._count("bad")
            _send_error(query, request_id, OversizeError(
                f"teacher {self.robot_id!r} ran out of memory decoding this request; send a "
                f"smaller one (it was not served and is not in the teacher's ledger)"))
        except OwdlError as exc:
            if exc.code.startswith("wire") or isinstance(exc, AccessDenied):
                self._count("bad")
            _send_error(query, request_id, exc)
        except Exception as exc:  # a bug here must not kill the session's callback thread
            _send_error(query, request_id, OwdlError(f"teacher internal error: "
                                                          f"{type(exc).__name__}: {exc}"))

    # -- workers -----------------------------------------------------------------------
    def _work(self, op: str) -> None:
        q = self.admission.queues[op]
        while True:
            item = q.get()
            if item is None:
                return
            query, request, ctx = item
            t0 = self.admission.begin(op)
            try:
                self._serve(op, query, request, ctx, t0)
            except Exception as exc:  # keep serving whatever one request did
                _send_error(query, request.request_id,
                                 OwdlError(f"teacher internal error: {type(exc).__name__}: {exc}"))
            finally:
                query.drop()
                self.tokens.track(self.tokens.key_of(request), ctx.gone, add=False)
                self.admission.end(op, t0)

    def _serve(self, op: str, query: Any, request: Request, ctx: Context, t0: float) -> None:
        tid = request.body.transfer_id if isinstance(request.body, TransferBody) else None
        if tid is not None:
            log.info("transfer %s from %s started", tid, ctx.requester,
                     extra={"event": "transfer_started", "transfer_id": tid,
                            "requester": ctx.requester})
        reply = self.service.handle(request, ctx)
        if tid is not None:
            code = reply.error.code if reply.error is not None else getattr(reply.doc, "error_code", None)
            log.info("transfer %s from %s finished: %s", tid, ctx.requester,
                     "sent" if reply.error is None else reply.error.code,
                     extra={"event": "transfer_finished", "transfer_id": tid,
                            "requester": ctx.requester, "code": code})
        self._answer(query, request, reply)
        if self.observer is not None:
            self.observer.served(op, time.monotonic() - t0, reply, ctx.requester)

    def _sweep(self) -> None:
        """Abandon served replies whose receipt window has passed, about once a second."""
        period = min(1.0, max(0.05, self.service.receipt_window_s / 4))
        while not self._stop.wait(period):
            try:
                self.service.sweep()
            except Exception:  # keep sweeping whatever one pass hit
                log.exception("teacher %s: receipt sweep failed", self.robot_id)

    def load(self) -> dict[str, dict[str, int]]:
        """Per op: requests ``queued``, being served (``running``), and ``workers``."""
        return self.admission.load()

    def load_doc(self) -> dict[str, Any]:
        """The transfer load this teacher announces beside its card
        (:meth:`Admission.load_doc`)."""
        return self.admission.load_doc()

    def _answer(self, query: Any, request: Request, reply: Reply) -> None:
        if reply.error is not None:
            self._count("refused")
            _send_error(query, request.request_id, reply.error, reply.detail)
            return
        self._count("served")
        k = str(query.key_expr)
        key = k if "*" not in k else keys.op_key(self.fleet, self.robot_id, request.op)
        try:
            blob = getattr(reply.doc, "samples", None)  # a transfer reply's sample set
            several = isinstance(blob, bytes) and len(blob) > self.chunk_bytes
            for i, frame in enumerate(encode_result(request.request_id, reply.document(),
                                                    chunk_bytes=self.chunk_bytes, v=request.v)):
                if i == 1 and several:  # the first data frame has left, more are to come
                    faults.point("teacher.mid_reply")
                query.reply(key, frame)
        except Exception as exc:
            if isinstance(request.body, TransferBody):  # its served row must not stand as sent
                self.service.abandon(request.body.transfer_id,
                                     f"the reply could not be sent: {type(exc).__name__}: {exc}")
            raise

    def _count(self, what: str) -> None:
        with self._lock:
            self._stats[what] += 1


def answers_wildcard(key: str, op: str) -> bool:
    """Which one of this teacher's queryables refuses a wildcard query: the first op (card,
    localize, transfer) that the key's op chunk can match, so exactly one error frame goes
    back (``…/*``: card; ``…/lo$*``: localize; a key with too few chunks: card)."""
    chunks = key.split("/")
    pattern = chunks[3] if len(chunks) > 3 else "**"
    if pattern in ("*", "**"):
        matched = list(OPS)
    else:  # "$*" within a chunk matches any run of characters
        rx = re.compile(".*".join(re.escape(part) for part in pattern.split("$*")))
        matched = [o for o in OPS if rx.fullmatch(o)]
    return bool(matched) and matched[0] == op


def _context(key: str, op: str, request: Request, fleet: str, robot_id: str) -> Context:
    """The context of a request that came on ``key``: bound when the key names its requester."""
    bound = False
    if "*" not in key:
        try:
            chunk = keys.requester_of_key(key, fleet, robot_id, op)
        except ConfigError as exc:
            raise DecodeError(str(exc)) from None
        if chunk is not None:
            if chunk != request.requester:
                raise AccessDenied(f"the key names requester {chunk!r} but the request "
                                   f"says {request.requester!r}")
            bound = True
    return Context(teacher_id=robot_id, requester=request.requester, bound=bound,
                   gone=threading.Event() if op == "transfer" else None)


def _send_error(query: Any, request_id: str, exc: OwdlError,
                detail: dict[str, Any] | None = None) -> None:
    """Answer ``query`` with the error frame of ``exc`` (its detail, or ``detail``), then end it."""
    try:
        query.reply_err(error_frame(request_id, exc, detail or exc.detail))
    finally:
        query.drop()


def _decode(query: Any, max_bytes: int) -> tuple[Request, int]:
    """The request a query carries and its size, refused (``wire.*``) when over ``max_bytes``
    or undecodable."""
    payload = query.payload
    size = len(payload) if payload is not None else 0
    if size > max_bytes:
        raise OversizeError(f"request of {size} bytes exceeds the cap of {max_bytes} bytes")
    return decode_request(payload.to_bytes() if payload is not None else None,
                          max_bytes=max_bytes), size
