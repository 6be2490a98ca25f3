"""The student side, shared by every transport (Zenoh or in memory).

A transport only knows how to move one request to one teacher and bring back its result
document (:class:`Transport`). Everything else a student does happens here, the same way for
every transport: :class:`StudentClient` fetches and checks the card, builds the request body,
answers a purchase from the inbox instead of buying it again, waits out busy and unreachable
teachers (:class:`RetryPolicy`), sends the deadline and the student token to teachers that
take them, checks the reply against what was asked, writes the student's ledger row, and
acknowledges the samples with a delivery receipt::

    client = StudentClient(transport, ledger=ledger, retry=RetryPolicy(), inbox=inbox)
    result = client.transfer(program, budget, seed=..., params=..., codec=...)

:class:`~owdl_mesh.mesh.ZenohTeacher` and :class:`~owdl_mesh.service.LocalTeacher` are this
client over their transports, so experiments and tests run the code a fleet student runs.
"""

from __future__ import annotations

import logging
import random
import re
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from owdl_mesh import faults, wire
from owdl_mesh.errors import ConfigError, DecodeError, LedgerError, OwdlError
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.service.envelope import MAX_SMALL_RESULT, REPLY_SLACK, request_bytes
from owdl_mesh.service.inbox import Inbox, purchase_key
from owdl_mesh.service.replies import LocalizeReply, TransferReply
from owdl_mesh.spec import RECEIPT_WINDOW_S
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.runner import TransferResult

__all__ = ["StudentClient", "Transport", "new_transfer_id", "transfer_body", "run_transfer",
           "run_localize", "send_receipt", "SendReceipt", "RetryPolicy", "NO_RETRY",
           "teacher_load", "metrics_address"]

log = logging.getLogger("owdl_mesh.service.client")


def run_localize(send: Callable[[dict[str, Any]], Any], x: Any, kind: str, *, card: Card,
                 teacher: str) -> np.ndarray:
    """The teacher's answers for ``x`` (float32 ``(n, N)`` or one row), checked against its card.

    ``send(body)`` delivers a localize request and returns the decoded result document,
    raising an :class:`OwdlError` on any failure (this call raises too).
    """
    q = np.ascontiguousarray(x, dtype=np.float32)
    if q.ndim == 1:
        q = q[None, :]
    doc = send({"x": wire.pack_array(q, view=True), "kind": kind})  # packed before q can change
    return LocalizeReply.from_doc(doc, teacher=teacher, kind=kind, n=q.shape[0],
                                  n_classes=card.n_classes, rank_depth=card.rank_depth).y


def new_transfer_id() -> str:
    """A fresh transfer id (the join key of both ledgers)."""
    return uuid.uuid4().hex


def transfer_body(program: QuestionerProgram, budget: Budget, *, transfer_id: str, seed: int = 0,
                  params: dict[str, Any] | None = None, codec: str = "plain",
                  deadline_s: float | None = None, student_token: str | None = None) -> dict[str, Any]:
    """The ``body`` map of a transfer request (protocol.md §4.3).

    ``deadline_s``: how long the student will wait, for a teacher whose card lists the
    ``deadline`` feature (left out otherwise: older teachers refuse unknown fields);
    ``student_token``: the sending session's token chunk, for a teacher with ``token``.
    """
    body = {"transfer_id": transfer_id, "questioner_source": program.source,
            "budget": budget.to_dict(), "seed": int(seed), "params": dict(params or {}),
            "codec": codec}
    if deadline_s is not None:
        body["deadline_s"] = float(deadline_s)
    if student_token is not None:
        body["student_token"] = student_token
    return body


#: Sends a delivery receipt ``(transfer_id, reply_sha256)``; raises OwdlError on failure.
SendReceipt = Callable[[str, str], None]


#: How long, in all, a student waits out ``mesh.busy`` answers to one receipt: well inside
#: the teacher's default receipt window, so a busy teacher still hears it in time.
RECEIPT_BUSY_WAIT_S = RECEIPT_WINDOW_S / 2


def send_receipt(send: Callable[[dict[str, Any]], Any], transfer_id: str, reply_sha256: str, *,
                 teacher: str, attempts: int = 3, sleep: Callable[[float], None] = time.sleep,
                 busy_wait_s: float = RECEIPT_BUSY_WAIT_S) -> None:
    """Acknowledge the reply of ``transfer_id`` through ``send`` (a ``receipt`` request).

    Retried on ``mesh.unavailable``/``mesh.timeout`` (at most ``attempts`` tries; a receipt
    is idempotent on the teacher), and on ``mesh.busy`` after the teacher's
    ``retry_after_s`` hint (at least 0.25 s) until ``busy_wait_s`` have been waited in all:
    a teacher flooded with receipts still records this one inside its receipt window.
    Raises the last :class:`OwdlError` when it cannot be delivered.
    """
    failures = 0
    waited = 0.0
    while True:
        try:
            doc = send({"transfer_id": transfer_id, "reply_sha256": reply_sha256})
        except OwdlError as exc:
            if exc.code == "mesh.busy":
                hint = exc.detail.get("retry_after_s")
                wait = min(5.0, max(0.25, float(hint) if isinstance(hint, (int, float))
                                    and not isinstance(hint, bool) and hint >= 0 else 0.25))
                if waited + wait > busy_wait_s:
                    raise
                waited += wait
                sleep(wait)
                continue
            failures += 1
            if exc.code not in ("mesh.unavailable", "mesh.timeout") or failures >= attempts:
                raise
            sleep(0.25 * failures)
            continue
        if not isinstance(doc, dict) or doc.get("transfer_id") != transfer_id or \
                doc.get("state") != "delivered":
            raise DecodeError(f"receipt reply from {teacher} must be {{transfer_id: "
                              f"{transfer_id!r}, state: 'delivered'}} (got {str(doc)[:80]})")
        return


@dataclass(frozen=True, kw_only=True)
class RetryPolicy:
    """How a student retries a transfer the teacher could not take.

    Only failures where the teacher ran nothing for this attempt — ``mesh.busy`` (its
    queue was full), ``mesh.unavailable`` (no reply: gone, restarting, a router blip) —
    and ``mesh.timeout`` are retried, at most ``attempts`` tries in all, waiting
    ``min(max_s, base_s · 2^i)`` scaled by a random factor in ``[1 − jitter, 1 + jitter]``
    before try ``i + 2`` (so students refused together do not come back together) — or, when
    the refusal carries the teacher's ``retry_after_s`` hint (how long its queue takes to
    drain), that hint scaled by ``[1, 1 + jitter]`` if it is longer (at most ``max_hint_s``). Every
    attempt is its own transfer id and its own ledger row. A timeout may hide a transfer
    the teacher did serve; its row stays "served" on the teacher and failed on the
    student, which ``owdl audit --against`` lists.

    A busy refusal that gives the student a place in the teacher's waiting line
    (``detail["position"]``, protocol.md §5) is waited out as its hint says, jittered by at
    most 10 % and with no backoff: the place is held only a little longer than the hint.

    ``mesh.busy`` refusals cost the teacher almost nothing and say when to come back, so
    they do not use up ``attempts``: a student refused busy keeps coming back, as the hint
    says, until it has waited ``max_busy_wait_s`` in all (a fleet waking up together
    drains one teacher's queue in turns instead of giving up after four refusals).
    """

    attempts: int = 4
    base_s: float = 0.5
    max_s: float = 8.0
    jitter: float = 0.5
    retry_on: tuple[str, ...] = ("mesh.busy", "mesh.unavailable", "mesh.timeout")
    #: The longest wait a teacher's ``retry_after_s`` hint may ask for.
    max_hint_s: float = 60.0
    #: How long, in all, a student waits out ``mesh.busy`` refusals of one transfer.
    max_busy_wait_s: float = 120.0

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.base_s < 0 or self.max_s < 0 or not 0 <= self.jitter <= 1:
            raise ConfigError(f"retry policy needs attempts >= 1, times >= 0 and jitter in [0, 1] "
                              f"(got {self})")

    def delay(self, retry: int, rng: random.Random) -> float:
        """Seconds to wait before retry number ``retry`` (1, 2, …)."""
        d: float = min(self.max_s, self.base_s * 2.0 ** (retry - 1))
        return d * (1 + self.jitter * (2 * rng.random() - 1))


#: No retries: one attempt.
NO_RETRY = RetryPolicy(attempts=1)


# keyword-only after `requested`: the settings of one transfer, each documented below
def run_transfer(send: Callable[[dict[str, Any]], Any], program: QuestionerProgram,  # noqa: PLR0913
                 requested: Budget, *, seed: int = 0, params: dict[str, Any] | None = None,
                 codec: str = "plain", teacher: str, n_inputs: Callable[[], int],
                 ledger: Ledger | None, student: str, retry: RetryPolicy = NO_RETRY,
                 sleep: Callable[[float], None] = time.sleep, rng: random.Random | None = None,
                 deadline_s: float | None = None,
                 receipt: SendReceipt | None = None,
                 keep: Callable[[TransferResult, LedgerEntry], None] | None = None,
                 student_token: str | None = None,
                 feature_space: Callable[[], str | None] | None = None) -> TransferResult:
    """Run one transfer through ``send``, retrying as ``retry`` says; never raises for its failure.

    ``send(body)`` delivers a transfer request with ``body`` (:func:`transfer_body`, a
    fresh transfer id) and returns the decoded result document, raising an
    :class:`OwdlError` for a refusal or a transport failure. ``n_inputs()`` gives the
    teacher's question width (its card), read only when samples arrive. The outcome —
    samples, refusal, dead peer, timeout, bad reply — is the returned result (its
    ``transfer_id`` and ``attempts`` set) and, when ``ledger`` is given, one student row per
    attempt.

    A student row that cannot be written (disk full, read-only file) does not raise either:
    the result keeps what arrived (its samples were sent and billed) and carries the
    :class:`LedgerError` message in ``ledger_error``, which callers must treat as
    a failure to report (the CLI exits non-zero).

    ``receipt`` (for a teacher whose card lists ``receipt``): called once the samples are
    checked and the student's ``delivered`` row is committed, to acknowledge them with their
    sha256; ``receipt`` is then ``"acknowledged"`` or why it is not (the samples
    are kept either way; the teacher's row stays "sent, not acknowledged"). No receipt is
    sent for samples the student could not record. ``deadline_s`` goes into the request
    (the teacher's ``deadline`` feature). ``keep`` is called with a delivered result and the
    student row about to be written for it, before anything is recorded (an
    :class:`~owdl_mesh.service.inbox.Inbox` keeps the samples and the row on disk there);
    if it raises, the delivery goes on and ``keep_error`` says why.
    ``student_token`` goes into the request too (the teacher's ``token`` feature).
    ``feature_space()`` gives the digest on the teacher's card, for the student's rows.
    ``rng`` draws the retry jitter (a fresh unseeded one by default; seed it to replay the
    same waits).
    """
    rng = rng if rng is not None else random.Random()  # noqa: S311 - retry jitter, not a secret
    attempt = failures = busy = 0
    busy_waited = 0.0
    while True:
        attempt += 1
        result = _attempt(send, program, requested, seed=seed, params=params, codec=codec,
                          teacher=teacher, n_inputs=n_inputs, ledger=ledger, student=student,
                          deadline_s=deadline_s, keep=keep, student_token=student_token,
                          feature_space=feature_space)
        result.attempts = attempt
        if result.ok and receipt is not None:
            _acknowledge(result, receipt, teacher=teacher, student=student)
        if result.ok or result.error_code not in retry.retry_on:
            return result
        is_busy = result.error_code == "mesh.busy"
        busy += is_busy
        failures += not is_busy
        # the teacher's hint (how long its queue takes to drain) when it gave one, jittered
        hint = float(result.retry_after_s or 0.0)
        if is_busy and result.busy_position is not None:
            # a place in the teacher's line, held a little over the hint: come back on time
            wait = min(retry.max_hint_s, hint * (1 + 0.1 * rng.random()))
        else:
            wait = max(retry.delay(max(1, failures if not is_busy else min(busy, 4)), rng),
                       min(retry.max_hint_s, hint * (1 + retry.jitter * rng.random())))
        if retry.attempts == 1 or failures >= retry.attempts or (
                is_busy and (busy >= retry.attempts and busy_waited + wait > retry.max_busy_wait_s)):
            return result
        if is_busy:
            busy_waited += wait
        log.warning("student %s: transfer from %s failed [%s] (attempt %d; %s); retrying in "
                    "%.2f s", student, teacher, result.error_code, attempt,
                    f"busy {busy}, waited {busy_waited:.1f} of {retry.max_busy_wait_s:g} s"
                    if is_busy else f"failure {failures} of {retry.attempts}", wait)
        sleep(wait)


def _acknowledge(result: TransferResult, receipt: SendReceipt, *, teacher: str,
                 student: str) -> None:
    tid, sha = result.transfer_id, result.reply_sha256
    if result.ledger_error is not None or sha is None or tid is None:
        result.receipt = "not sent: the delivery is not in the student's ledger"
        return
    faults.point("student.before_receipt")
    try:
        receipt(tid, sha)
    except OwdlError as exc:
        log.warning("student %s: receipt for transfer %s did not reach %s [%s]: %s; the "
                    "samples are kept, the teacher's ledger will say sent, not acknowledged",
                    student, tid, teacher, exc.code, exc)
        result.receipt = f"failed [{exc.code}]: {exc}"
        return
    result.receipt = "acknowledged"
    faults.point("student.after_receipt")


# run_transfer's settings, passed on by keyword
def _attempt(send: Callable[[dict[str, Any]], Any], program: QuestionerProgram,  # noqa: PLR0913
             requested: Budget, *, seed: int, params: dict[str, Any] | None, codec: str,
             teacher: str, n_inputs: Callable[[], int], ledger: Ledger | None,
             student: str, deadline_s: float | None,
             keep: Callable[[TransferResult, LedgerEntry], None] | None = None,
             student_token: str | None = None,
             feature_space: Callable[[], str | None] | None = None) -> TransferResult:
    transfer_id = new_transfer_id()
    body = transfer_body(program, requested, transfer_id=transfer_id, seed=seed, params=params,
                         codec=codec, deadline_s=deadline_s, student_token=student_token)
    t0 = time.monotonic()
    try:
        doc = send(body)
        result = TransferReply.from_doc(doc, teacher=teacher).to_result(
            program, requested, transfer_id=transfer_id, teacher=teacher, n_inputs=n_inputs())
    except OwdlError as exc:
        result = TransferResult.failed(program.name, program.sha256, requested, exc,
                                       wall_s=time.monotonic() - t0)
        hint = exc.detail.get("retry_after_s")
        if isinstance(hint, (int, float)) and not isinstance(hint, bool) and 0 <= hint < 3600:
            result.retry_after_s = float(hint)
        place = exc.detail.get("position")
        if isinstance(place, int) and not isinstance(place, bool) and place >= 0:
            result.busy_position = place
    result.transfer_id = transfer_id
    try:
        fs = feature_space() if feature_space is not None else None
    except OwdlError:  # a teacher that refuses its card too: the row says it declared none
        fs = None
    row = LedgerEntry.from_result(result, role="student", transfer_id=transfer_id,
                                  robot_id=student, teacher_id=teacher, student_id=student,
                                  requested=requested, feature_space=fs,
                                  request_bytes=request_bytes(program.source, body["params"]))
    if result.ok:
        faults.point("student.before_ledger")
        if keep is not None:
            try:
                keep(result, row)
            except (OSError, OwdlError) as exc:
                log.warning("student %s: could not keep transfer %s on disk: %s", student,
                            transfer_id, exc)
                result.keep_error = str(exc)
            faults.point("student.after_inbox")
    if ledger is not None:
        try:
            ledger.append(row)
        except LedgerError as exc:
            log.error("student %s: transfer %s from %s is not in its ledger: %s", student,
                      transfer_id, teacher, exc)
            result.ledger_error = str(exc)
    return result


class Transport(Protocol):
    """How a student's requests reach one teacher: Zenoh, or a service in memory.

    ``request`` returns the decoded result document of ``op`` or raises the teacher's
    refusal or the transport's failure as an :class:`OwdlError` (``mesh.busy``,
    ``mesh.unavailable``, ``mesh.timeout``, …). ``student_token`` is the token chunk the
    student's session holds for a teacher with the ``token`` feature (``None``: none).
    """

    @property
    def teacher(self) -> str:
        """The robot id of the teacher the requests go to."""

    @property
    def requester(self) -> str:
        """The id the requests are sent as."""

    def request(self, op: str, body: dict[str, Any], *, timeout: float,
                max_bytes: int = MAX_SMALL_RESULT) -> Any:
        """Send ``op`` with ``body`` and return the decoded result document, at most
        ``max_bytes`` of it within ``timeout`` s; refusals and failures raise (see above)."""

    def student_token(self) -> str | None:
        """The token chunk named in transfer requests, or None."""


class StudentClient:
    """One teacher as a student sees it, over any :class:`Transport`; a
    :class:`~owdl_mesh.transfer.link.TeacherLink`.

    Parameters
    ----------
    transport:
        Carries the requests to the teacher.
    timeout:
        Deadline of card, localize and receipt requests, and the slack added to a
        transfer's ``wall_time_s`` for its deadline (seconds): a transfer waits at most the
        smaller of the asked and the card's ``wall_time_s`` plus this.
    ledger:
        The student's ledger; every transfer attempt is appended.
    retry:
        How transfers the teacher could not take (busy, unreachable, timed out) are retried.
    inbox:
        Keeps every delivered sample set on disk until :meth:`Inbox.forget`; a transfer
        whose purchase is already there (delivered, not yet learned: a restart) is answered
        from it without asking the teacher (:mod:`owdl_mesh.service.inbox`).
    sleep, rng:
        How retries wait and draw their jitter (a test scripts them).

    ``transfer`` never raises for a failed transfer: the outcome (refusal, dead peer,
    timeout, bad reply) is in the returned :class:`TransferResult` with its stable code, and
    in the student's ledger.
    """

    def __init__(self, transport: Transport, *, timeout: float = 30.0,
                 ledger: Ledger | None = None, retry: RetryPolicy = NO_RETRY,
                 inbox: Inbox | None = None, sleep: Callable[[float], None] = time.sleep,
                 rng: random.Random | None = None) -> None:
        self.transport = transport
        self.timeout = float(timeout)
        self.ledger = ledger
        self.retry = retry
        self.inbox = inbox
        self.sleep = sleep
        self.rng = rng
        self._card: Card | None = None
        #: The load the teacher announced beside its card when it was last fetched
        #: (:func:`teacher_load`), and where it serves its metrics; ``None``: not announced.
        self.load: dict[str, float] | None = None
        self.metrics_address: str | None = None

    @property
    def robot_id(self) -> str:
        """The teacher's robot id (the transport's)."""
        return self.transport.teacher

    @property
    def requester(self) -> str:
        """The id this student asks as (the transport's)."""
        return self.transport.requester

    def card(self, *, refresh: bool = False) -> Card:
        """The teacher's card (fetched once, then cached). Raises MeshError / WireError."""
        if self._card is None or refresh:
            doc = self.transport.request("card", {}, timeout=self.timeout)
            try:
                card = Card.from_dict(doc)
            except OwdlError as exc:
                raise DecodeError(f"card from {self.robot_id}: {exc}") from None
            if card.robot_id != self.robot_id:
                raise DecodeError(f"card from {self.robot_id} names robot {card.robot_id!r}")
            self._card = card
            self.load = teacher_load(doc.get("load"))
            self.metrics_address = metrics_address(doc.get("metrics"))
        return self._card

    def localize(self, x: np.ndarray, kind: str = "probs") -> np.ndarray:
        """The teacher's answers for ``x`` (float32 ``(n, N)``). Raises on any failure."""
        card = self.card()
        return run_localize(lambda body: self.transport.request("localize", body,
                                                                timeout=self.timeout),
                            x, kind, card=card, teacher=self.robot_id)

    def transfer(self, program: QuestionerProgram, budget: Budget, *, seed: int = 0,
                 params: dict[str, Any] | None = None, codec: str = "plain") -> TransferResult:
        """Run ``program`` on the teacher under ``budget``; never raises for its failure.

        With a teacher whose card lists them, the request carries the student's deadline
        (``deadline_s``: the teacher drops or cuts work nobody waits for any more) and its
        token, and the samples are acknowledged with a delivery receipt once they are in
        the ledger.
        """
        try:
            card: Card | None = self.card()
        except OwdlError:
            card = None  # the attempt itself reports the teacher's state
        # the teacher grants at most its card's wall time: do not wait for more than that
        wall = budget.wall_time_s if card is None else min(budget.wall_time_s, card.caps.wall_time_s)
        wait = wall + self.timeout
        features = card.features if card is not None else ()
        takes_receipts = "receipt" in features
        keep = None
        if self.inbox is not None and card is not None:
            inbox = self.inbox
            if takes_receipts:
                self.send_pending_receipts()
            key = purchase_key(teacher=self.robot_id, card_digest=card.digest(),
                               questioner_sha256=program.sha256, budget=budget, params=params,
                               codec=codec)
            kept = inbox.take(key)
            if kept is not None:
                log.info("student %s: %s's delivery %s is in the inbox (not learned before a "
                         "restart); using it instead of buying again", self.requester,
                         self.robot_id, kept.transfer_id)
                return kept

            def keep(result: TransferResult, row: LedgerEntry) -> None:
                inbox.put(key, result, teacher=self.robot_id, row=row, receipt=takes_receipts)

        def send(body: dict[str, Any]) -> Any:
            return self.transport.request("transfer", body, timeout=wait,
                                          max_bytes=budget.max_reply_bytes + REPLY_SLACK)

        result = run_transfer(send, program, budget, seed=seed, params=params, codec=codec,
                              teacher=self.robot_id, n_inputs=lambda: self.card().n_inputs,
                              ledger=self.ledger, student=self.requester, retry=self.retry,
                              sleep=self.sleep, rng=self.rng,
                              deadline_s=wait if "deadline" in features else None,
                              student_token=(self.transport.student_token()
                                             if "token" in features else None),
                              receipt=self._receipt if takes_receipts else None, keep=keep,
                              feature_space=lambda: self.card().feature_space)
        if self.inbox is not None and result.receipt == "acknowledged" and result.transfer_id:
            self.inbox.acknowledged(result.transfer_id)
        return result

    def _receipt(self, transfer_id: str, sha: str) -> None:
        send_receipt(lambda body: self.transport.request("receipt", body,
                                                         timeout=min(self.timeout, 10.0)),
                     transfer_id, sha, teacher=self.robot_id, sleep=self.sleep)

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
        for tid, sha in self.inbox.pending_receipts(self.robot_id):
            try:
                self._receipt(tid, sha)
            except OwdlError as exc:
                log.warning("student %s: the pending receipt for transfer %s did not reach %s "
                            "[%s]: %s", self.requester, tid, self.robot_id, exc.code, exc)
                continue
            self.inbox.acknowledged(tid)
            log.info("student %s: sent %s the receipt for transfer %s that an earlier run "
                     "owed it", self.requester, self.robot_id, tid)
            sent += 1
        return sent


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
