"""Who a teacher takes and when: one fair queue per op, the waiting line, and the load a
teacher announces.

:class:`FairQueue` holds one op's waiting requests, one FIFO per requester served
round-robin, and (for transfers) a line of requesters refused for want of room, who get
the room that frees up in their turn. :class:`Admission` is the teacher's set of queues
with what it measures of them: how many requests run, the recent pace, and from that the
``retry_after_s`` hint of a busy refusal and the ``load`` beside the card.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from owdl_mesh.errors import Busy, ConfigError

__all__ = ["FairQueue", "Admission", "BUSY_RETRY_AFTER_S", "TICKET_RETRY_AFTER_S",
           "TRANSFER_LINE"]

#: The least wait a ``mesh.busy`` refusal suggests (its ``detail["retry_after_s"]``), seconds;
#: the hint itself is how long the queue ahead takes to drain at the recent pace.
BUSY_RETRY_AFTER_S = 0.5
#: The least wait a busy reply with a place in line suggests (seconds): a turn is near.
TICKET_RETRY_AFTER_S = 0.2
#: Requesters that can hold a place in line for a transfer worker (bounded memory).
TRANSFER_LINE = 256
#: Weight of the newest request in the running mean of service time per op.
_PACE_WEIGHT = 0.2


class FairQueue:
    """A bounded multi-requester queue served round-robin, with a waiting line. Thread-safe.

    ``put`` never blocks: it returns False when the queue holds ``capacity`` items or the
    requester already has ``per_requester`` waiting (the caller then answers busy).

    With ``tickets`` > 0, a requester refused for want of room takes a place in a FIFO
    waiting line of at most ``tickets`` requesters (:meth:`offer` says which): room that
    frees up goes to the line's head first, so a student refused under steady load is
    served in its turn instead of losing every race to whoever asks at the right moment
    (without the line, 32 students for 60 s got 1 to 18 transfers each, benchmarks/bench_contention.py). A place is held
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
        """:meth:`offer` without the waiting line's answer: whether ``item`` was queued."""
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


class Admission:
    """A teacher's queues (``localize``, ``transfer``, ``receipt``) and their pace. Thread-safe.

    ``teacher`` names the teacher in its refusals; ``workers`` is how many threads serve
    each op; ``transfer_line`` how many requesters may hold a place in line for the
    transfer queue.
    """

    #: The span of :meth:`load_doc`'s ``recent`` count, seconds.
    RECENT_S = 60.0

    def __init__(self, teacher: str, workers: dict[str, int], *, queue_size: int,
                 per_requester: int, transfer_line: int = TRANSFER_LINE) -> None:
        self.teacher = teacher
        self.queues = {op: FairQueue(queue_size, per_requester,
                                     tickets=transfer_line if op == "transfer" else 0)
                       for op in workers}
        self.workers = dict(workers)
        self._pace = {op: 0.0 for op in workers}  # running mean seconds per request
        self._running = {op: 0 for op in workers}
        self._started: deque[float] = deque()  # when recent transfers started (for load_doc)
        self._lock = threading.Lock()

    # -- admitting -------------------------------------------------------------------
    def offer(self, op: str, requester: str, item: Any) -> None:
        """Queue ``item`` for a worker of ``op``, or raise the busy refusal that says when to
        come back (its place in line, if it has one)."""
        q = self.queues[op]
        admitted, position = q.offer(requester, item, hold_s=self._hold_s(op))
        if admitted:
            return
        wait = self.drain_s(op, position)
        detail: dict[str, Any] = {"op": op, "queue": q.capacity, "per_requester": q.per_requester,
                                  "retry_after_s": wait}
        if position is not None:  # its place in line, held until it comes back
            detail.update(position=position, waiting=q.waiting)
        place = (f"; you are number {position + 1} in line, come back in {wait:g} s"
                 if position is not None else "; retry later")
        raise Busy(f"teacher {self.teacher!r} has no room for another {op} request (queue "
                   f"{q.capacity}, {q.per_requester} per requester){place}", detail=detail)

    def begin(self, op: str) -> float:
        """A worker of ``op`` starts a request; returns its start time."""
        t0 = time.monotonic()
        with self._lock:
            self._running[op] += 1
            if op == "transfer":
                self._started.append(t0)
                while self._started[0] < t0 - self.RECENT_S:  # bounded by a minute's starts
                    self._started.popleft()
        return t0

    def end(self, op: str, t0: float) -> None:
        """The request of ``op`` begun at ``t0`` is done: its time joins the pace."""
        with self._lock:
            self._running[op] -= 1
            old = self._pace[op]
            took = time.monotonic() - t0
            self._pace[op] = took if old == 0 else old + _PACE_WEIGHT * (took - old)

    def close(self) -> list[Any]:
        """Stop admitting; what still waited in every queue (the caller answers it busy)."""
        return [item for q in self.queues.values() for item in q.close()]

    # -- what it tells ---------------------------------------------------------------
    def load(self) -> dict[str, dict[str, int]]:
        """Per op: requests ``queued``, being served (``running``), and ``workers``."""
        with self._lock:
            running = dict(self._running)
        return {op: {"queued": len(q), "running": running[op], "workers": self.workers[op]}
                for op, q in self.queues.items()}

    def load_doc(self) -> dict[str, Any]:
        """The transfer load a teacher announces beside its card (protocol.md §4.1):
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
        queued = len(self.queues["transfer"])
        workers = self.workers["transfer"]
        ahead = max(0, queued + running - workers + 1)
        return {"queued": queued, "running": running, "workers": workers,
                "drain_s": round(ahead * pace / max(1, workers), 3), "recent": recent}

    def drain_s(self, op: str, position: int | None = None) -> float:
        """Seconds a refused requester should wait at the recent pace: until its turn comes
        (``position`` in the waiting line: that many ahead of it, and it) or, with no
        place, until the whole queue has drained."""
        with self._lock:
            pace = self._pace[op]
        workers = max(1, self.workers[op])
        if position is not None:
            return round(max(TICKET_RETRY_AFTER_S, (position + 1) * pace / workers), 3)
        waiting = self.queues[op].capacity  # refused because it is full (or the share is)
        return round(max(BUSY_RETRY_AFTER_S, waiting * pace / workers), 3)

    def _hold_s(self, op: str) -> Callable[[int], float]:
        """How long a place ``position`` in ``op``'s waiting line is held for a requester
        told to come back: twice the wait it was told, plus a second (a student that died
        holds up the line that long, once)."""
        return lambda position: 2 * self.drain_s(op, position) + 1.0
