"""Receipts for transfers a teacher is not waiting on: refused from memory, and rationed.

Such a receipt costs a dictionary lookup and never reaches a queue; :class:`ReceiptGuard`
decides which of them get an answer at all, so a flood is charged to the ids that sent it
and honest receipts (known ids) never wait behind it.
"""

from __future__ import annotations

import logging
import threading
import time

from owdl_mesh.errors import ReceiptUnknown

__all__ = ["ReceiptGuard", "UNKNOWN_RECEIPTS_PER_S", "UNKNOWN_RECEIPT_REQUESTERS",
           "RECEIPT_REPORT_S"]

log = logging.getLogger("owdl_mesh.mesh.teacher")

#: Receipts for transfers the teacher is not waiting on, answered per requester per second
#: (more are dropped unanswered), and how many requesters a second get answers at all.
UNKNOWN_RECEIPTS_PER_S = 20
UNKNOWN_RECEIPT_REQUESTERS = 256
#: How often a teacher logs the unknown receipts it refused, and from whom (seconds).
RECEIPT_REPORT_S = 10.0


class ReceiptGuard:
    """Which unknown receipts a teacher answers. Thread-safe.

    Each requester gets :data:`UNKNOWN_RECEIPTS_PER_S` refusals a second (and the teacher
    :data:`UNKNOWN_RECEIPT_REQUESTERS` requesters with any); the rest are dropped
    unanswered (the sender's query times out). Counted per requester and said in one log
    line every :data:`RECEIPT_REPORT_S` seconds.
    """

    def __init__(self, robot_id: str) -> None:
        self.robot_id = robot_id
        self.unknown = 0
        self.dropped = 0
        self._lock = threading.Lock()
        # per requester, this second / since the last report (both bounded)
        self._window: dict[str, int] = {}
        self._since = time.monotonic()
        self._by: dict[str, int] = {}
        self._reported = time.monotonic()

    def answer(self, requester: str) -> bool:
        """Count one unknown receipt from ``requester``; whether it gets a refusal."""
        now = time.monotonic()
        with self._lock:
            if now - self._since >= 1.0:
                self._window.clear()
                self._since = now
            n = self._window.get(requester, 0)
            answer = n < UNKNOWN_RECEIPTS_PER_S and (
                n > 0 or len(self._window) < UNKNOWN_RECEIPT_REQUESTERS)
            if n > 0 or answer:
                self._window[requester] = n + 1
            self.unknown += 1
            self.dropped += not answer
            if len(self._by) < UNKNOWN_RECEIPT_REQUESTERS or requester in self._by:
                self._by[requester] = self._by.get(requester, 0) + 1
            report = now - self._reported >= RECEIPT_REPORT_S
            if report:
                by, self._by = self._by, {}
                self._reported = now
        if report:
            top = sorted(by.items(), key=lambda kv: -kv[1])[:5]
            log.warning("teacher %s: %d receipt(s) for transfers it is not waiting on from %d "
                        "requester(s) in the last %g s (most: %s); refused from memory, %d "
                        "dropped unanswered in all", self.robot_id, sum(by.values()), len(by),
                        RECEIPT_REPORT_S, ", ".join(f"{r} {n}" for r, n in top), self.dropped)
        return answer

    def refusal(self, transfer_id: str, requester: str) -> ReceiptUnknown | None:
        """The refusal of an unknown receipt from ``requester`` (the one the service would
        give, without queueing or a ledger read), or ``None``: drop it unanswered."""
        if not self.answer(requester):
            return None
        return ReceiptUnknown(f"teacher {self.robot_id!r} is not waiting for a receipt for "
                              f"transfer {transfer_id!r} from {requester!r} (never served to "
                              f"it, or acknowledged long ago)")
