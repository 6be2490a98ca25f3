"""The teacher as a transport-neutral service: card, localize and transfer, and every ledger write.

One request's path through a teacher, whatever carries it::

    transport (Zenoh TeacherPeer | in-memory LocalTeacher)
      └── TeacherService.handle(request, ctx)
            ├── mods (policy: allow list, bound identity, batch cap, per-transfer caps, window)
            │     └── handler: card | localize | transfer        → Reply(doc=typed reply, usage)
            │            transfer: questioner checks → serve_transfer → runner (sandbox or in-process)
            │            receipt: the student has the reply        → delivered row
            └── ledger: one row per transfer request that reached the service
                        (served, refused by a mod or the handler, or failed), then
                        delivered (a matching receipt) or abandoned (none in the window)

The transport only decodes the envelope, builds the :class:`Context`, queues, and turns the
:class:`Reply` into bytes; what a teacher answers and records is decided here, once, so the
in-memory twin serves exactly what the mesh serves.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from owdl_mesh import faults, wire
from owdl_mesh.errors import (
    Cancelled,
    DataError,
    DecodeError,
    KindUnavailable,
    MeshTimeout,
    OversizeError,
    OwdlError,
    ReceiptMismatch,
    ReceiptUnknown,
)
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.localizers.base import validate_answers, validate_questions
from owdl_mesh.service.envelope import (
    MAX_REQUEST_BYTES,
    LocalizeBody,
    ReceiptBody,
    Request,
    TransferBody,
    request_bytes,
)
from owdl_mesh.service.policy import Context, Handler, LocalizeRows, Mod, Reply, Usage, compose
from owdl_mesh.service.replies import LocalizeReply, TransferReply
from owdl_mesh.service.serving import serve_transfer
from owdl_mesh.spec import FEATURES, MAX_PARAMS_BYTES, MAX_SOURCE_BYTES
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import Runner, TransferResult

__all__ = ["TeacherService"]

log = logging.getLogger("owdl_mesh.service.teacher")


class TeacherService:
    """Serve ``model`` as robot ``robot_id``: the handlers, the policy and the ledger.

    Parameters
    ----------
    robot_id: the teacher's id (card, ledger rows, messages).
    model: the localizer (and optional replay buffer) lent to transfers.
    caps: the most one transfer is granted (published on the card).
    runner: runs questioners; a foreign robot's code belongs in the sandbox runner.
    k, classes, codecs: published on the card (``classes=None``: undisclosed; ``codecs=None``:
        every codec this installation has).
    mods: policy around the handlers, outermost first (e.g. a
        :class:`~owdl_mesh.service.policy.BudgetPolicy`).
    ledger: where every transfer is recorded (``None``: not recorded).
    max_request_bytes: bounds the elements of a localize batch (``max_request_bytes // 4``).
    receipt_window_s: how long a served reply waits for its delivery receipt before
        :meth:`sweep` records it ``abandoned`` (seconds after it was served).

    Delivery (docs/protocol.md §4.5): a transfer that ends with samples is ledgered
    ``served`` with its reply's sha256 *before* the reply leaves; the student's ``receipt``
    request with that sha256 appends ``delivered``; a transport that could not send the
    reply calls :meth:`abandon`; :meth:`sweep` abandons replies whose receipt never came.

    :meth:`handle` is thread-safe when the runner, the mods and the localizer are (all
    built-in ones are).
    """

    #: Seconds kept back from a requester's deadline (``deadline_s``) for the reply's trip.
    DEADLINE_MARGIN_S = 1.0

    def __init__(self, robot_id: str, model: TeacherModel, caps: Budget, runner: Runner, *,
                 k: int = 10, classes: Sequence[int] | None = None,
                 codecs: Sequence[str] | None = None, mods: Sequence[Mod] = (),
                 ledger: Ledger | None = None, max_request_bytes: int = MAX_REQUEST_BYTES,
                 receipt_window_s: float = 60.0) -> None:
        self.robot_id = robot_id
        self.model = model
        self.caps = caps
        self.runner = runner
        self.mods = tuple(mods)
        self.card = Card.for_model(robot_id, model, caps, k=k, classes=classes, codecs=codecs,
                                   features=FEATURES,
                                   max_localize_rows=self._localize_rows(model, max_request_bytes),
                                   max_source_bytes=MAX_SOURCE_BYTES, max_params_bytes=MAX_PARAMS_BYTES)
        self.ledger = ledger
        self.max_request_bytes = max_request_bytes
        self.receipt_window_s = float(receipt_window_s)
        self._lock = threading.Lock()
        # served replies waiting for their receipt: transfer id → (served row, abandon after)
        self._pending: dict[str, tuple[LedgerEntry, float]] = {}
        # abandoned replies a late receipt may still turn delivered, and the newest
        # acknowledged ones (a repeated receipt is answered "delivered" again): both bounded,
        # so a receipt is judged from memory — one for an id in neither is refused without
        # reading the ledger (a flood of made-up ids costs a dictionary lookup each)
        self._late: OrderedDict[str, LedgerEntry] = OrderedDict()
        self._acknowledged: OrderedDict[str, tuple[str, str]] = OrderedDict()
        if ledger is not None:  # replies served before a restart get one more window
            until = time.monotonic() + self.receipt_window_s
            for e in ledger.states("teacher").values():
                if e.outcome == "served":
                    self._pending[e.transfer_id] = (e, until)
                elif e.outcome == "abandoned" and e.reply_sha256 is not None:
                    self._remember(self._late, e.transfer_id, e)
                elif e.outcome == "delivered" and e.reply_sha256 is not None:
                    self._remember(self._acknowledged, e.transfer_id,
                                   (e.student_id, e.reply_sha256))
        self._handlers: dict[str, Handler] = {
            op: compose(_refusing(h), self.mods) for op, h in
            (("card", self._card), ("localize", self._localize), ("transfer", self._transfer),
             ("receipt", self._receipt))}

    def _localize_rows(self, model: TeacherModel, max_request_bytes: int) -> int:
        """The card's ``max_localize_rows``: the size cap's rows, or a policy's lower cap
        (the default requester's; a per-requester limit may differ)."""
        rows = max(1, max_request_bytes // 4 // max(1, int(model.localizer.n_inputs)))
        for mod in self.mods:
            for m in getattr(mod, "mods", (mod,)):
                if isinstance(m, LocalizeRows):
                    rows = min(rows, m.config.limits_for("").max_localize_rows)
        return rows

    def handle(self, request: Request, ctx: Context) -> Reply:
        """Answer one decoded request. Never raises: every failure is a refusal ``Reply``.

        A transfer request leaves exactly one row in the ledger, whichever way it ends (a
        transfer id already in the ledger is refused and not written again).
        """
        try:
            reply = self._handlers[request.op](request, ctx)
        except MemoryError:  # what the request asked for does not fit: its fault, not a bug
            log.warning("teacher %s: out of memory serving %s from %s", self.robot_id,
                        request.op, ctx.requester)
            reply = Reply.refuse(OversizeError(
                f"teacher {self.robot_id!r} ran out of memory serving this {request.op} "
                f"request; ask for less (fewer rows, a smaller budget)"))
        except Exception as exc:  # a bug below must not take the teacher down
            log.exception("teacher %s: internal error on %s", self.robot_id, request.op)
            reply = Reply.refuse(OwdlError(f"teacher internal error: {type(exc).__name__}: {exc}"))
        if isinstance(request.body, TransferBody) and not reply.ok:
            try:
                self._record_refusal(request.body, ctx, reply.error)
            except OwdlError:  # the refusal still goes out; the log says the row is missing
                log.exception("teacher %s: could not record refused transfer %s", self.robot_id,
                              request.body.transfer_id)
        return reply

    # -- handlers ----------------------------------------------------------------------
    def _card(self, request: Request, ctx: Context) -> Reply:
        return Reply(doc=self.card)

    def _localize(self, request: Request, ctx: Context) -> Reply:
        body = request.body
        assert isinstance(body, LocalizeBody)  # noqa: S101 - narrows for mypy; dispatch by op guarantees it
        loc = self.model.localizer
        x = wire.unpack_array(body.x, "x", dtypes={"<f4"}, shape=(None, self.card.n_inputs),
                              finite=True, max_elements=self.max_request_bytes // 4)
        if body.kind not in loc.kinds:
            raise KindUnavailable(f"teacher {self.robot_id!r} does not answer kind {body.kind!r} "
                                  f"(offers {', '.join(self.card.kinds)})")
        if x.shape[0] == 0:
            raise DecodeError("x has no rows (send at least one question)")
        x = validate_questions(x, self.card.n_inputs)  # the value range, whatever the localizer
        # a private writable copy: the decoded view aliases the request buffer, and some
        # localizers (torch) warn on or keep read-only inputs
        with np.errstate(all="ignore"):  # any localizer: no numpy warnings (host paths) on stderr
            y = np.asarray(loc.answer(np.array(x), body.kind))
        try:  # the transfer path checks every answer the same way (QuestionRecord.ask)
            y = validate_answers(y, body.kind, x.shape[0], self.card.n_classes, self.card.rank_depth)
        except DataError as exc:
            raise DataError(f"teacher {self.robot_id!r} could not answer these questions: its "
                            f"model returned invalid {body.kind} ({exc})") from None
        return Reply(doc=LocalizeReply(body.kind, y), usage=Usage(questions=int(x.shape[0])))

    def _transfer(self, request: Request, ctx: Context) -> Reply:
        body = request.body
        assert isinstance(body, TransferBody)  # noqa: S101 - narrows for mypy; dispatch by op guarantees it
        if self.ledger is not None and self.ledger.has_transfer(body.transfer_id, "teacher"):
            # ids are the join key of reconciliation: a reused one would blur two transfers
            raise DecodeError(f"transfer_id {body.transfer_id!r} is already in this teacher's "
                              f"ledger; use a fresh id per transfer")
        result = self._serve(body, ctx)
        reply = TransferReply.from_result(result, transfer_id=body.transfer_id,
                                          teacher=self.robot_id, requested=body.budget,
                                          codec=body.codec)
        if reply.samples is not None:
            result.reply_sha256 = hashlib.sha256(reply.samples).hexdigest()
        faults.point("teacher.before_ledger")
        carried = request_bytes(body.questioner_source, body.params)
        if self.ledger is not None:
            row = self.ledger.append(LedgerEntry.from_result(
                result, role="teacher", transfer_id=body.transfer_id, robot_id=self.robot_id,
                teacher_id=self.robot_id, student_id=ctx.requester, requested=body.budget,
                feature_space=self.card.feature_space, request_bytes=carried))
            if row.outcome == "served":
                with self._lock:
                    self._pending[row.transfer_id] = (row, time.monotonic() + self.receipt_window_s)
        faults.point("teacher.after_served")
        n = len(result.samples) if result.ok and result.samples is not None else 0
        # bytes both ways count against the window: what the request carried and the reply
        return Reply(doc=reply, usage=Usage(questions=result.questions_used, samples=n,
                                            bytes=result.reply_bytes + carried))

    def _serve(self, body: TransferBody, ctx: Context) -> TransferResult:
        budget = body.budget
        if body.deadline_s is not None:  # never run past the moment the student stops waiting
            left = ctx.received + body.deadline_s - time.monotonic() - self.DEADLINE_MARGIN_S
            if left <= 0:
                raise MeshTimeout(f"transfer {body.transfer_id} waited past its requester's "
                                  f"deadline ({body.deadline_s:g} s) before it could start")
            if left < budget.wall_time_s:
                budget = dataclasses.replace(budget, wall_time_s=left)
        try:
            program = QuestionerProgram.from_source(body.questioner_source,
                                                    origin=f"remote:{ctx.requester}")
        except OwdlError as exc:
            return TransferResult.failed("?", _sha(body.questioner_source), body.budget, exc,
                                         layers=("refused",))
        if ctx.gone is not None and ctx.gone.is_set():
            raise Cancelled(f"requester {ctx.requester!r} left before transfer "
                            f"{body.transfer_id} started")
        return serve_transfer(self.model, self.caps, self.card, self.runner, program, budget,
                              seed=body.seed, params=dict(body.params), codec=body.codec,
                              cancel=ctx.gone)

    # -- delivery ------------------------------------------------------------------------
    #: How many abandoned replies (for late receipts) and acknowledged ones (for repeated
    #: receipts) a teacher remembers, each; the oldest go first (about 20 MB at most).
    RECEIPT_MEMORY = 50_000

    def awaits_receipt(self, transfer_id: str, requester: str) -> bool:
        """Whether a receipt from ``requester`` for ``transfer_id`` is one this teacher
        can take: a reply served to it that waits (or waited: abandoned, or acknowledged
        recently). Memory only, no ledger read: the transport answers the rest at once.
        Without a ledger every receipt is taken (there is nothing to confirm)."""
        if self.ledger is None:
            return True
        # No lock: this runs in the Zenoh callback, and the lock is held across ledger appends
        # (a sweep may write many). Each lookup is one atomic dictionary read; a receipt that
        # races its transfer's state change is judged again, under the lock, by the handler.
        waiting = self._pending.get(transfer_id)
        if waiting is not None:
            return waiting[0].student_id == requester
        late = self._late.get(transfer_id)
        if late is not None:
            return late.student_id == requester
        done = self._acknowledged.get(transfer_id)
        return done is not None and done[0] == requester

    def _remember(self, memory: OrderedDict[str, Any], key: str, value: Any) -> None:
        memory[key] = value
        memory.move_to_end(key)
        while len(memory) > self.RECEIPT_MEMORY:
            memory.popitem(last=False)

    def _receipt(self, request: Request, ctx: Context) -> Reply:
        body = request.body
        assert isinstance(body, ReceiptBody)  # noqa: S101 - narrows for mypy; dispatch by op guarantees it
        tid = body.transfer_id
        if self.ledger is None:  # nothing is recorded, so there is nothing to confirm
            return Reply(doc={"transfer_id": tid, "state": "delivered"})
        with self._lock:
            waiting = self._pending.get(tid)
            row = waiting[0] if waiting is not None else self._late.get(tid)
            done = self._acknowledged.get(tid)
        if row is None and done is not None and done[0] == ctx.requester:
            if body.reply_sha256 != done[1]:
                raise ReceiptMismatch(_mismatch(tid, self.robot_id))
            return Reply(doc={"transfer_id": tid, "state": "delivered"})  # a repeated receipt
        if row is None or row.student_id != ctx.requester or row.reply_sha256 is None:
            raise ReceiptUnknown(f"teacher {self.robot_id!r} is not waiting for a receipt for "
                                 f"transfer {tid!r} from {ctx.requester!r} (never served to it, "
                                 f"or acknowledged long ago)")
        if body.reply_sha256 != row.reply_sha256:
            raise ReceiptMismatch(_mismatch(tid, self.robot_id))
        with self._lock:  # one delivered row even when two receipts race
            held = self._pending.pop(tid, None)
            if held is not None:
                row = held[0]
            else:  # not waiting now: abandoned (perhaps by the sweep a moment ago), or taken
                row = self._late.pop(tid, None)
                if row is None:  # another receipt recorded it meanwhile
                    return Reply(doc={"transfer_id": tid, "state": "delivered"})
            late = row.outcome == "abandoned"
            faults.point("teacher.on_receipt")
            try:
                self.ledger.append(row.follow_up("delivered"))
            except BaseException:  # not recorded: it still waits for a receipt
                if held is not None:
                    self._pending[tid] = held
                else:
                    self._late[tid] = row
                raise
            self._remember(self._acknowledged, tid, (row.student_id, row.reply_sha256))
        if late:
            log.info("teacher %s: late receipt for abandoned transfer %s: now delivered",
                     self.robot_id, tid)
        return Reply(doc={"transfer_id": tid, "state": "delivered"})

    def abandon(self, transfer_id: str, reason: str, *, code: str = "delivery.failed") -> bool:
        """Record that the reply of ``transfer_id`` did not go out (the transport failed).

        Returns whether a waiting ``served`` row was abandoned (False: none was waiting).
        """
        with self._lock:
            waiting = self._pending.get(transfer_id)
            if waiting is None or self.ledger is None:
                return False
            row = waiting[0].follow_up("abandoned", error_code=code, error_message=reason)
            self._remember(self._late, transfer_id, row)  # first: a receipt is never unawaited
            del self._pending[transfer_id]
            self._append_quietly(row)
        return True

    def sweep(self, now: float | None = None) -> int:
        """Abandon served replies whose receipt window has passed; returns how many."""
        now = time.monotonic() if now is None else now
        with self._lock:
            due = [tid for tid, (_, until) in self._pending.items() if until <= now]
            for tid in due:
                row = self._pending[tid][0]
                late = row.follow_up(
                    "abandoned", error_code="receipt.missing",
                    error_message=f"no delivery receipt from {row.student_id!r} within "
                                  f"{self.receipt_window_s:g} s of serving")
                self._remember(self._late, tid, late)  # first: a receipt is never unawaited
                del self._pending[tid]
                self._append_quietly(late)
        return len(due)

    @property
    def awaiting_receipt(self) -> int:
        """Served replies still waiting for their receipt."""
        with self._lock:
            return len(self._pending)

    def _append_quietly(self, row: LedgerEntry) -> None:
        assert self.ledger is not None  # noqa: S101 - narrows for mypy; callers check it first
        try:
            self.ledger.append(row)
        except OwdlError:
            log.exception("teacher %s: could not record %s for transfer %s", self.robot_id,
                          row.outcome, row.transfer_id)

    def _record_refusal(self, body: TransferBody, ctx: Context, exc: OwdlError | None) -> None:
        if self.ledger is None or exc is None or self.ledger.has_transfer(body.transfer_id, "teacher"):
            return  # not recorded, or a reused id: the first row stands
        self.ledger.append(LedgerEntry(
            transfer_id=body.transfer_id, role="teacher", robot_id=self.robot_id,
            teacher_id=self.robot_id, student_id=ctx.requester, questioner="?",
            questioner_sha256=_sha(body.questioner_source), outcome="error",
            requested=body.budget.to_dict(), error_code=exc.code, error_message=str(exc),
            layers=("refused",), request_bytes=request_bytes(body.questioner_source, body.params)))


def _refusing(handler: Handler) -> Handler:
    """A handler whose deliberate errors become refusals (so mods see a Reply)."""

    def run(request: Request, ctx: Context) -> Reply:
        try:
            return handler(request, ctx)
        except OwdlError as exc:
            return Reply.refuse(exc)

    return run


def _mismatch(transfer_id: str, teacher: str) -> str:
    # never the hash of the reply sent: a receipt.mismatch must not tell a guesser the answer
    return (f"receipt for transfer {transfer_id} names a reply that is not the one teacher "
            f"{teacher!r} sent (the reply was altered in transit, or the receipt is for "
            f"another reply)")


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
