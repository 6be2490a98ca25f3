"""The teacher peer: a :class:`~owdl_mesh.service.TeacherService` served on a Zenoh session.

This module is plumbing only; what the teacher answers and records is the service's.
Threads and queues (DESIGN.md §6: a Zenoh callback must never block)::

    zenoh callback thread ── size cap, decode envelope, key/requester check ── card: answer inline
          │ (cheap, bounded)          receipt for an id not awaited: refuse inline, from memory
          │                                                                   else: FairQueue.offer
          ▼                                        full → mesh.busy (transfer: a place in line)
    FairQueue per op (localize | transfer | receipt): one FIFO per requester, served
          │  round-robin, at most ``queue_size`` waiting in all and ``per_requester`` per
          │  requester; the transfer queue's room goes to its waiting line's head first
          ▼
    worker threads (``localize_workers`` / ``transfer_workers``; one for receipts) ──
          service.handle ── reply frames (data…, end | error) ── query.drop() in ``finally``
    sweeper thread ── service.sweep(): served replies whose receipt never came → abandoned

Round-robin across requesters is what makes service fair: a student that floods the
teacher waits behind its own requests, not in front of everyone else's; the waiting line
makes admission fair too: a student refused under steady load is let in at its turn, not
whenever its retry happens to find room (issue 19). Receipts for transfers the teacher is
not waiting on cost a dictionary lookup each and never reach a queue.

Every transfer request that reaches the service is written to the teacher's ledger by the
service; requests that cannot even be decoded are not (they have no transfer id) and get a
``wire.*`` error frame.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from owdl_mesh import faults
from owdl_mesh.errors import (
    AccessDenied,
    Busy,
    ConfigError,
    DecodeError,
    OversizeError,
    OwdlError,
    ReceiptUnknown,
)
from owdl_mesh.ledger import Ledger
from owdl_mesh.mesh import keys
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
from owdl_mesh.spec import OPS
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import Runner

__all__ = ["FairQueue", "TeacherPeer", "tune_heap"]

log = logging.getLogger("owdl_mesh.mesh.teacher")

#: The least wait a ``mesh.busy`` refusal suggests (its ``detail["retry_after_s"]``), seconds;
#: the hint itself is how long the queue ahead takes to drain at the recent pace.
BUSY_RETRY_AFTER_S = 0.5
#: The least wait a busy reply with a place in line suggests (seconds): a turn is near.
TICKET_RETRY_AFTER_S = 0.2
#: Requesters that can hold a place in line for a transfer worker (bounded memory).
TRANSFER_LINE = 256
#: Weight of the newest request in the running mean of service time per op.
_PACE_WEIGHT = 0.2
#: Receipts for transfers the teacher is not waiting on, answered per requester per second
#: (more are dropped unanswered), and how many requesters a second get answers at all.
UNKNOWN_RECEIPTS_PER_S = 20
UNKNOWN_RECEIPT_REQUESTERS = 256
#: How often a teacher logs the unknown receipts it refused, and from whom (seconds).
RECEIPT_REPORT_S = 10.0


#: Allocations at least this large get their own mapping, returned to the system on free.
MMAP_THRESHOLD = 128 * 1024


def tune_heap() -> bool:
    """Pin glibc's mmap threshold for a long-serving process; returns whether it applied.

    glibc raises its threshold for giving an allocation its own mapping each time such a
    block is freed (up to 32 MiB); after a few large requests (a teacher decodes payloads
    up to 8 MiB, and answers and sample sets of every size, on ~25 threads) every later big
    buffer comes from the thread arenas and stays mapped once freed, so RSS climbs with the
    work done. Setting ``M_MMAP_THRESHOLD`` once fixes it at 128 KiB (glibc's default) and
    turns the adjustment off: measured with the soak's fuzzer for 90 s in one process, RSS
    grew +24 MB without it and +3 MB with it (issue 12). Process-wide, so the peer commands
    call it at start; a library user decides for their own process. No-op elsewhere than
    glibc.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, MMAP_THRESHOLD))  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


class FairQueue:
    """A bounded multi-requester queue served round-robin, with a waiting line. Thread-safe.

    ``put`` never blocks: it returns False when the queue holds ``capacity`` items or the
    requester already has ``per_requester`` waiting (the caller then answers busy).

    With ``tickets`` > 0, a requester refused for want of room takes a place in a FIFO
    waiting line of at most ``tickets`` requesters (:meth:`offer` says which): room that
    frees up goes to the line's head first, so a student refused under steady load is
    served in its turn instead of losing every race to whoever asks at the right moment
    (issue 19: 32 students for 60 s got 1 to 18 transfers each). A place is held
    ``hold_s(position)`` seconds (the peer: the wait its busy reply suggests, twice over,
    plus a second) and renewed each time its requester asks again; one that lapses (a student
    that gave up or died) is dropped. Memory: at most ``tickets`` entries.
    """

    def __init__(self, capacity: int, per_requester: int, *, tickets: int = 0) -> None:
        if capacity <= 0 or per_requester <= 0 or tickets < 0:
            raise ConfigError(f"queue capacity and per-requester limit must be > 0, tickets "
                              f">= 0 (got {capacity}, {per_requester}, {tickets})")
        self.capacity = capacity
        self.per_requester = per_requester
        self.tickets = tickets
        self._queues: dict[str, deque[Any]] = {}
        self._order: deque[str] = deque()
        self._line: dict[str, float] = {}  # requester → when its place lapses (FIFO order)
        self._size = 0
        self._closed = False
        self._cv = threading.Condition()

    def put(self, requester: str, item: Any) -> bool:
        return self.offer(requester, item)[0]

    def offer(self, requester: str, item: Any, *,
              hold_s: Callable[[int], float] = lambda position: 5.0,
              now: float | None = None) -> tuple[bool, int | None]:
        """Queue ``item`` if there is room for ``requester`` now: ``(True, None)``; else
        ``(False, position)`` — its 0-based place in the waiting line, held
        ``hold_s(position)`` seconds, or None when it has no place (no line, the line is
        full, or the requester already has ``per_requester`` queued)."""
        now = time.monotonic() if now is None else now
        with self._cv:
            for who in [w for w, until in self._line.items() if until <= now]:
                del self._line[who]  # lapsed: its student gave up, or died
            q = self._queues.get(requester)
            if self._closed or (q is not None and len(q) >= self.per_requester):
                return False, None
            room = self.capacity - self._size
            ahead = list(self._line).index(requester) if requester in self._line \
                else len(self._line)
            if ahead < room:  # its turn (or room beyond everyone waiting)
                self._line.pop(requester, None)
                if q is None:
                    q = self._queues[requester] = deque()
                    self._order.append(requester)
                q.append(item)
                self._size += 1
                self._cv.notify()
                return True, None
            if requester not in self._line and len(self._line) >= self.tickets:
                return False, None
            self._line[requester] = now + hold_s(ahead)
            return False, ahead

    @property
    def waiting(self) -> int:
        """Requesters holding a place in the waiting line."""
        with self._cv:
            return len(self._line)

    def get(self) -> Any | None:
        """The next item, round-robin by requester; ``None`` once closed and drained."""
        with self._cv:
            while self._size == 0 and not self._closed:
                self._cv.wait()
            if self._size == 0:
                return None
            who = self._order.popleft()
            q = self._queues[who]
            item = q.popleft()
            self._size -= 1
            if q:
                self._order.append(who)
            else:
                del self._queues[who]
            return item

    def __len__(self) -> int:
        """Items waiting, all requesters together."""
        with self._cv:
            return self._size

    def close(self) -> list[Any]:
        """Stop accepting; return what was still waiting (the caller answers it)."""
        with self._cv:
            self._closed = True
            left = [item for q in self._queues.values() for item in q]
            self._queues.clear()
            self._order.clear()
            self._line.clear()
            self._size = 0
            self._cv.notify_all()
            return left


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

    def __init__(self, session: Any, *, fleet: str, robot_id: str, model: TeacherModel | None = None,
                 caps: Budget | None = None, runner: Runner | None = None, k: int = 10,
                 classes: Sequence[int] | None = None, middlewares: Sequence[Mod] = (),
                 ledger: Ledger | None = None, service: TeacherService | None = None,
                 localize_workers: int = 2, transfer_workers: int = 2, queue_size: int = 16,
                 per_requester: int = 4, max_request_bytes: int = MAX_REQUEST_BYTES,
                 chunk_bytes: int = CHUNK_BYTES, alive_check_s: float = 2.0,
                 receipt_window_s: float = 60.0, transfer_line: int = TRANSFER_LINE,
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
        self._queues = {"localize": FairQueue(queue_size, per_requester),
                        "transfer": FairQueue(queue_size, per_requester,
                                              tickets=transfer_line),
                        "receipt": FairQueue(queue_size, per_requester)}
        self._n_workers = {"localize": localize_workers, "transfer": transfer_workers, "receipt": 1}
        self._pace = {op: 0.0 for op in self._queues}  # running mean seconds per request
        self._running = {op: 0 for op in self._queues}
        self._started: deque[float] = deque()  # when recent transfers started (for load())
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._token: Any = None
        self._lock = threading.Lock()
        # transfers queued or running, per the student token their request named: set when
        # that token goes away (and no session holds it any more)
        self._inflight: dict[str, set[threading.Event]] = {}
        self.stats = {"served": 0, "refused": 0, "busy": 0, "bad": 0, "receipt_unknown": 0,
                      "receipt_dropped": 0}
        # receipts for transfers not waiting on one: per requester, this second / since the
        # last report (both bounded by UNKNOWN_RECEIPT_REQUESTERS)
        self._unknown_window: dict[str, int] = {}
        self._unknown_since = time.monotonic()
        self._unknown_by: dict[str, int] = {}
        self._unknown_reported = time.monotonic()
        self._rechecking: set[str] = set()

    @property
    def card(self) -> Card:
        return self.service.card

    @property
    def model(self) -> TeacherModel:
        return self.service.model

    @property
    def ledger(self) -> Ledger | None:
        return self.service.ledger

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
        for op, n in self._n_workers.items():
            for i in range(n):
                t = threading.Thread(target=self._work, args=(op,), daemon=True,
                                     name=f"owdl-{self.robot_id}-{op}-{i}")
                t.start()
                self._threads.append(t)
        sweeper = threading.Thread(target=self._sweep, daemon=True, name=f"owdl-{self.robot_id}-sweep")
        sweeper.start()
        self._threads.append(sweeper)
        # a student whose session closes takes its token with it: stop its work
        self._decls.append(self.session.liveliness().declare_subscriber(
            keys.student_pattern(self.fleet), self._on_student))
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

    def _on_student(self, sample: Any) -> None:
        """A student token went away: if transfers named it, check (off this callback) that no
        session holds it still, then stop them. A stranger that copies a token's key and
        withdraws its copy ends nothing while the student's own is alive (issue 20)."""
        import zenoh

        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        with self._lock:
            if key not in self._inflight or key in self._rechecking:
                return
            self._rechecking.add(key)
        threading.Thread(target=self._recheck, args=(key,), daemon=True,
                         name=f"owdl-{self.robot_id}-token").start()

    def _recheck(self, key: str) -> None:
        try:
            held = any(reply.ok is not None for reply in
                       self.session.liveliness().get(key, timeout=self.alive_check_s))
        except Exception:  # a closing session: nothing to stop any more
            held = True
        with self._lock:
            self._rechecking.discard(key)
            gone = [] if held else list(self._inflight.get(key, ()))
        for event in gone:
            event.set()
        if gone:
            log.info("teacher %s: student token %s went away; stopping %d transfer(s)", self.robot_id,
                     key, len(gone), extra={"event": "student_left"})

    def _token_key(self, request: Request) -> str | None:
        """The student token a transfer request named (feature ``token``), else ``None``:
        such a transfer is never cancelled, whatever token comes or goes."""
        body = request.body
        if isinstance(body, TransferBody) and body.student_token is not None:
            return keys.student_key(self.fleet, request.requester, body.student_token)
        return None

    def _track(self, token: str | None, event: threading.Event | None, *, add: bool) -> None:
        if event is None or token is None:
            return
        with self._lock:
            events = self._inflight.setdefault(token, set())
            if add:
                events.add(event)
            else:
                events.discard(event)
                if not events:
                    del self._inflight[token]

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
        for q in self._queues.values():
            for query, request, _ in q.close():
                self._send_error(query, request.request_id, Busy(f"teacher {self.robot_id!r} is shutting down"))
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
        if "*" in key and not self._answers_wildcard(key, op):
            query.drop()  # another of this teacher's queryables gives the one refusal
            return
        try:
            payload = query.payload
            size = len(payload) if payload is not None else 0
            if size > self.max_request_bytes:
                raise OversizeError(f"request of {size} bytes exceeds the cap of "
                                    f"{self.max_request_bytes} bytes")
            request = decode_request(payload.to_bytes() if payload is not None else None,
                                     max_bytes=self.max_request_bytes)
            request_id = request.request_id
            if self.observer is not None:
                self.observer.request(op, size)
            if "*" in key:
                raise DecodeError(f"request keys must name one robot and one op "
                                  f"(owdl/<fleet>/<robot>/<op>[/<requester>]); {key!r} is a wildcard")
            if request.op != op:
                raise DecodeError(f"request op {request.op!r} sent to the {op} key")
            ctx = self._context(key, op, request)
            if isinstance(request.body, ReceiptBody) and not self.service.awaits_receipt(
                    request.body.transfer_id, ctx.requester):
                self._unknown_receipt(query, request.request_id, request.body.transfer_id,
                                      ctx.requester)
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
            token = self._token_key(request)
            self._track(token, ctx.gone, add=True)
            q = self._queues[op]
            admitted, position = q.offer(request.requester, (query, request, ctx),
                                         hold_s=self._hold_s(op))
            if not admitted:
                self._track(token, ctx.gone, add=False)
                self._count("busy")
                if self.observer is not None:
                    self.observer.refused_busy(op)
                wait = self._drain_s(op, position)
                detail: dict[str, Any] = {"op": op, "queue": q.capacity,
                                          "per_requester": q.per_requester,
                                          "retry_after_s": wait}
                if position is not None:  # its place in line, held until it comes back
                    detail.update(position=position, waiting=q.waiting)
                raise Busy(f"teacher {self.robot_id!r} has no room for another {op} request "
                           f"(queue {q.capacity}, {q.per_requester} per requester)"
                           + (f"; you are number {position + 1} in line, come back in "
                              f"{wait:g} s" if position is not None else "; retry later"),
                           detail=detail)
            return  # the worker finishes the query
        except MemoryError:  # a payload that decodes into more than this process can hold
            self._count("bad")
            self._send_error(query, request_id, OversizeError(
                f"teacher {self.robot_id!r} ran out of memory decoding this request; send a "
                f"smaller one (it was not served and is not in the teacher's ledger)"))
        except OwdlError as exc:
            if exc.code.startswith("wire") or isinstance(exc, AccessDenied):
                self._count("bad")
            self._send_error(query, request_id, exc)
        except Exception as exc:  # a bug here must not kill the session's callback thread
            self._send_error(query, request_id, OwdlError(f"teacher internal error: "
                                                          f"{type(exc).__name__}: {exc}"))

    def _unknown_receipt(self, query: Any, request_id: str, transfer_id: str,
                         requester: str) -> None:
        """Refuse a receipt for a transfer not waiting for one, from memory and inline.

        Each requester gets :data:`UNKNOWN_RECEIPTS_PER_S` such refusals a second (and the
        teacher :data:`UNKNOWN_RECEIPT_REQUESTERS` requesters with any); the rest are
        dropped unanswered (the sender's query times out). Counted per requester and said
        in one log line every :data:`RECEIPT_REPORT_S` seconds: the flood is charged to
        the ids that sent it, and honest receipts (known ids) never wait behind it.
        """
        now = time.monotonic()
        with self._lock:
            if now - self._unknown_since >= 1.0:
                self._unknown_window.clear()
                self._unknown_since = now
            n = self._unknown_window.get(requester, 0)
            answer = n < UNKNOWN_RECEIPTS_PER_S and (
                n > 0 or len(self._unknown_window) < UNKNOWN_RECEIPT_REQUESTERS)
            if n > 0 or answer:
                self._unknown_window[requester] = n + 1
            self.stats["receipt_unknown"] += 1
            self.stats["receipt_dropped"] += not answer
            if len(self._unknown_by) < UNKNOWN_RECEIPT_REQUESTERS or requester in self._unknown_by:
                self._unknown_by[requester] = self._unknown_by.get(requester, 0) + 1
            report = now - self._unknown_reported >= RECEIPT_REPORT_S
            if report:
                by, self._unknown_by = self._unknown_by, {}
                self._unknown_reported = now
        if report:
            top = sorted(by.items(), key=lambda kv: -kv[1])[:5]
            log.warning("teacher %s: %d receipt(s) for transfers it is not waiting on from %d "
                        "requester(s) in the last %g s (most: %s); refused from memory, %d "
                        "dropped unanswered in all", self.robot_id, sum(by.values()), len(by),
                        RECEIPT_REPORT_S, ", ".join(f"{r} {n}" for r, n in top),
                        self.stats["receipt_dropped"])
        if not answer:
            query.drop()
            return
        try:  # the same refusal the service would give, without queueing or a ledger read
            self._send_error(query, request_id, ReceiptUnknown(
                f"teacher {self.robot_id!r} is not waiting for a receipt for transfer "
                f"{transfer_id!r} from {requester!r} (never served to it, or acknowledged "
                f"long ago)"))
        except Exception:  # a gone querier: nothing to answer
            pass

    @staticmethod
    def _answers_wildcard(key: str, op: str) -> bool:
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

    def _context(self, key: str, op: str, request: Request) -> Context:
        bound = False
        if "*" not in key:
            try:
                chunk = keys.requester_of_key(key, self.fleet, self.robot_id, op)
            except ConfigError as exc:
                raise DecodeError(str(exc)) from None
            if chunk is not None:
                if chunk != request.requester:
                    raise AccessDenied(f"the key names requester {chunk!r} but the request "
                                       f"says {request.requester!r}")
                bound = True
        return Context(teacher_id=self.robot_id, requester=request.requester, bound=bound,
                       gone=threading.Event() if op == "transfer" else None)

    # -- workers -----------------------------------------------------------------------
    def _work(self, op: str) -> None:
        q = self._queues[op]
        while True:
            item = q.get()
            if item is None:
                return
            query, request, ctx = item
            t0 = time.monotonic()
            with self._lock:
                self._running[op] += 1
                if op == "transfer":
                    self._started.append(t0)
                    while self._started[0] < t0 - self.RECENT_S:  # bounded by a minute's starts
                        self._started.popleft()
            try:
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
            except Exception as exc:  # keep serving whatever one request did
                self._send_error(query, request.request_id,
                                 OwdlError(f"teacher internal error: {type(exc).__name__}: {exc}"))
            finally:
                query.drop()
                self._track(self._token_key(request), ctx.gone, add=False)
                with self._lock:
                    self._running[op] -= 1
                    old = self._pace[op]
                    took = time.monotonic() - t0
                    self._pace[op] = took if old == 0 else old + _PACE_WEIGHT * (took - old)

    def _sweep(self) -> None:
        """Abandon served replies whose receipt window has passed, about once a second."""
        period = min(1.0, max(0.05, self.service.receipt_window_s / 4))
        while not self._stop.wait(period):
            try:
                self.service.sweep()
            except Exception:  # keep sweeping whatever one pass hit
                log.exception("teacher %s: receipt sweep failed", self.robot_id)

    #: The span of :meth:`load_doc`'s ``recent`` count, seconds.
    RECENT_S = 60.0

    def load(self) -> dict[str, dict[str, int]]:
        """Per op: requests ``queued``, being served (``running``), and ``workers``."""
        with self._lock:
            running = dict(self._running)
        return {op: {"queued": len(q), "running": running[op], "workers": self._n_workers[op]}
                for op, q in self._queues.items()}

    def load_doc(self) -> dict[str, Any]:
        """The transfer load this teacher announces beside its card (protocol.md §4.1):
        ``queued`` and ``running`` transfers, ``workers``, ``drain_s`` (seconds until a new
        transfer would start at the recent pace) and ``recent`` (transfers started in the
        last :attr:`RECENT_S` seconds). Students break ties between equal teachers by it."""
        now = time.monotonic()
        with self._lock:
            while self._started and self._started[0] < now - self.RECENT_S:
                self._started.popleft()
            recent = len(self._started)
            running = self._running["transfer"]
            pace = self._pace["transfer"]
        queued = len(self._queues["transfer"])
        workers = self._n_workers["transfer"]
        ahead = max(0, queued + running - workers + 1)
        return {"queued": queued, "running": running, "workers": workers,
                "drain_s": round(ahead * pace / max(1, workers), 3), "recent": recent}

    def _drain_s(self, op: str, position: int | None = None) -> float:
        """Seconds a refused requester should wait at the recent pace: until its turn comes
        (``position`` in the waiting line: that many ahead of it, and it) or, with no
        place, until the whole queue has drained."""
        with self._lock:
            pace = self._pace[op]
        workers = max(1, self._n_workers[op])
        if position is not None:
            return round(max(TICKET_RETRY_AFTER_S, (position + 1) * pace / workers), 3)
        waiting = self._queues[op].capacity  # refused because it is full (or the share is)
        return round(max(BUSY_RETRY_AFTER_S, waiting * pace / workers), 3)

    def _hold_s(self, op: str) -> Callable[[int], float]:
        """How long a place ``position`` in ``op``'s waiting line is held for a requester
        told to come back: twice the wait it was told, plus a second (a student that died
        holds up the line that long, once)."""
        return lambda position: 2 * self._drain_s(op, position) + 1.0

    def _answer(self, query: Any, request: Request, reply: Reply) -> None:
        if reply.error is not None:
            self._count("refused")
            self._send_error(query, request.request_id, reply.error, reply.detail)
            return
        self._count("served")
        key = self._reply_key(query, request.op)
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

    def _reply_key(self, query: Any, op: str) -> str:
        k = str(query.key_expr)
        return k if "*" not in k else keys.op_key(self.fleet, self.robot_id, op)

    def _send_error(self, query: Any, request_id: str, exc: OwdlError,
                    detail: dict[str, Any] | None = None) -> None:
        try:
            query.reply_err(error_frame(request_id, exc, detail or exc.detail))
        finally:
            query.drop()

    def _count(self, what: str) -> None:
        with self._lock:
            self.stats[what] += 1
