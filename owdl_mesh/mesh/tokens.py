"""Which transfers a student's session still waits for: its liveliness token.

A student's session declares ``owdl/<fleet>/<requester>/student/<chunk>`` (protocol.md §3)
and names the chunk in its transfer requests (``student_token``). :class:`StudentTokens`
tracks the transfers queued or running per token; when a token goes away and no session
holds it any more, their ``gone`` events are set and the teacher stops that work instead of
finishing it for nobody. A stranger that copies a token's key and withdraws its copy ends
nothing while the student's own is alive.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from owdl_mesh.mesh import keys
from owdl_mesh.service.envelope import Request, TransferBody

__all__ = ["StudentTokens"]

log = logging.getLogger("owdl_mesh.mesh.teacher")


class StudentTokens:
    """The student tokens a teacher's in-flight transfers named. Thread-safe.

    ``alive_check_s``: how long the check that a withdrawn token is held by no session
    waits for liveliness replies.
    """

    def __init__(self, session: Any, fleet: str, robot_id: str, *, alive_check_s: float) -> None:
        self.session, self.fleet, self.robot_id = session, fleet, robot_id
        self.alive_check_s = alive_check_s
        self._lock = threading.Lock()
        # transfers queued or running, per the student token their request named: set when
        # that token goes away (and no session holds it any more)
        self._inflight: dict[str, set[threading.Event]] = {}
        self._rechecking: set[str] = set()

    def declare(self) -> Any:
        """Subscribe to the fleet's student tokens (the declaration, to undeclare at close)."""
        return self.session.liveliness().declare_subscriber(keys.student_pattern(self.fleet),
                                                            self._on_student)

    def key_of(self, request: Request) -> str | None:
        """The student token a transfer request named (feature ``token``), else ``None``:
        such a transfer is never cancelled, whatever token comes or goes."""
        body = request.body
        if isinstance(body, TransferBody) and body.student_token is not None:
            return keys.student_key(self.fleet, request.requester, body.student_token)
        return None

    def track(self, token: str | None, event: threading.Event | None, *, add: bool) -> None:
        """Start (``add``) or stop tracking ``event`` of a transfer that named ``token``."""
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

    def tracking(self) -> bool:
        """Whether any in-flight transfer named a token."""
        with self._lock:
            return bool(self._inflight)

    def _on_student(self, sample: Any) -> None:
        """A student token went away: if transfers named it, check (off this callback) that no
        session holds it still, then stop them."""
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
            log.info("teacher %s: student token %s went away; stopping %d transfer(s)",
                     self.robot_id, key, len(gone), extra={"event": "student_left"})
