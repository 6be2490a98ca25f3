"""Per-requester budget policy: middleware around the teacher's handlers (STYLE.md "mods").

A handler answers one decoded request; a middleware wraps one::

    Handler    = Callable[[Request, Context], Reply]
    Middleware = Callable[[Request, Context, CallNext], Reply]     # CallNext is a Handler

:func:`compose` nests middlewares around a handler (the first one is the outermost). A
middleware refuses by returning :meth:`Reply.refuse` — an error frame with a stable code —
never by letting an exception escape.

:class:`BudgetPolicy` is the teacher's per-requester policy, in the order it checks:

=====================  ======================================  ========================
check                  rule                                     refusal code
=====================  ======================================  ========================
allow list             requester in ``allow`` (when set)        ``mesh.denied``
bound identity         key carries the requester (when          ``mesh.denied``
                       ``require_bound``; see mesh.keys)
request rate           ≤ ``requests_per_window`` requests       ``budget.exceeded``
localize batch size    ≤ ``max_localize_rows`` rows             ``budget.refused``
questions / window     localize rows + transfer questions       ``budget.exceeded``
samples / window       samples returned by transfers            ``budget.exceeded``
bytes / window         encoded reply bytes of transfers         ``budget.exceeded``
per-transfer caps      the requested budget is clamped to       (clamps, never refuses)
                       ``per_transfer`` and to what is left of
                       the window
=====================  ======================================  ========================

A localize row is a question like any other: answers leave the teacher either way, so
both count against the same window. Windows slide (``window_s`` seconds). A transfer
reserves its granted budget when admitted and is charged its actual usage when done, so
concurrent requests of one requester cannot overrun the window.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from owdl_mesh.config import read_toml
from owdl_mesh.errors import AccessDenied, BudgetExceeded, BudgetRefused, ConfigError, OwdlError
from owdl_mesh.mesh.envelope import LocalizeBody, Request, TransferBody
from owdl_mesh.transfer.budget import Budget

__all__ = ["Context", "Usage", "Reply", "Handler", "CallNext", "Middleware", "compose",
           "RequesterLimits", "PolicyConfig", "BudgetPolicy", "load_policy"]


@dataclass(frozen=True, kw_only=True)
class Context:
    """What the teacher knows about a request besides its envelope.

    ``requester`` is the id budgets are accounted against (the envelope's); ``bound`` is
    True when the query key carried it too (authenticated as far as an ACL on the TLS
    identity restricts that key). ``received`` is ``time.monotonic()`` at arrival.
    """

    teacher_id: str
    requester: str
    bound: bool
    received: float = field(default_factory=time.monotonic)


@dataclass(frozen=True, kw_only=True)
class Usage:
    """What a request consumed: questions (rows answered), samples and bytes that left."""

    questions: int = 0
    samples: int = 0
    bytes: int = 0

    def __add__(self, other: "Usage") -> "Usage":
        return Usage(questions=self.questions + other.questions,
                     samples=self.samples + other.samples, bytes=self.bytes + other.bytes)


@dataclass(frozen=True)
class Reply:
    """A handler's answer: a result document, or a refusal (``error``) with its detail."""

    doc: Any = None
    error: OwdlError | None = None
    detail: dict[str, Any] = field(default_factory=dict)
    usage: Usage = field(default_factory=Usage)

    @property
    def ok(self) -> bool:
        return self.error is None

    @classmethod
    def refuse(cls, exc: OwdlError, detail: dict[str, Any] | None = None) -> "Reply":
        return cls(error=exc, detail=detail or {})


Handler = Callable[[Request, Context], Reply]
CallNext = Handler
Middleware = Callable[[Request, Context, CallNext], Reply]


def compose(handler: Handler, middlewares: Sequence[Middleware]) -> Handler:
    """``middlewares[0](req, ctx, middlewares[1](…, handler))``: the first is outermost."""
    h = handler
    for mw in reversed(middlewares):
        h = (lambda m, nxt: (lambda req, ctx: m(req, ctx, nxt)))(mw, h)
    return h


class RequesterLimits(BaseModel):
    """Limits for one requester (or the default). ``None`` = unlimited.

    ``per_transfer`` caps one transfer (clamped into the request, like the card's caps);
    the ``*_per_window`` fields cap the sums over the last ``window_s`` seconds.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    window_s: float = Field(3600.0, gt=0)
    requests_per_window: int | None = Field(None, ge=0)
    questions_per_window: int | None = Field(None, ge=0)
    samples_per_window: int | None = Field(None, ge=0)
    bytes_per_window: int | None = Field(None, ge=0)
    max_localize_rows: int = Field(4096, gt=0)
    per_transfer: dict[str, Any] | None = None

    def transfer_caps(self) -> Budget | None:
        if self.per_transfer is None:
            return None
        base = Budget().to_dict()
        base.update(self.per_transfer)
        return Budget.from_dict(base)


class PolicyConfig(BaseModel):
    """The ``[policy]`` table of a teacher config (TOML), unknown keys rejected::

        [policy]
        allow = ["student-a", "student-b"]      # optional allow list
        require_bound = false                   # requester id must be in the key (ACL/TLS)
        [policy.default]
        questions_per_window = 50000
        window_s = 3600
        [policy.default.per_transfer]
        max_per_class = 20
        [policy.requesters.student-b]
        samples_per_window = 100
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    allow: list[str] | None = None
    require_bound: bool = False
    default: RequesterLimits = RequesterLimits()
    requesters: dict[str, RequesterLimits] = {}


def load_policy(path: str | Path) -> PolicyConfig:
    """Read ``[policy]`` from a TOML file (the whole file may be just that table)."""
    data = read_toml(path, "policy file")
    unknown = sorted(set(data) - {"policy"})
    if unknown:
        raise ConfigError(f"policy file {path}: unknown table(s) {', '.join(unknown)} (expected [policy])")
    try:
        cfg = PolicyConfig.model_validate(data.get("policy", {}))
        for lim in [cfg.default, *cfg.requesters.values()]:
            lim.transfer_caps()
    except ValidationError as exc:
        raise ConfigError(f"policy file {path}: {exc.errors()[0].get('loc')}: "
                          f"{exc.errors()[0].get('msg')}") from None
    return cfg


class BudgetPolicy:
    """The per-requester middleware (see the module docstring). Thread-safe.

    Parameters
    ----------
    config: limits, allow list and identity binding.
    clock: seconds, monotonic (tests pass their own to move windows deterministically).
    """

    def __init__(self, config: PolicyConfig | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config or PolicyConfig()
        self._clock = clock
        self._lock = threading.Lock()
        # requester -> deque of [time, Usage, requests] entries (lists so a reservation can
        # be replaced by the actual usage in place).
        self._log: dict[str, deque[list[Any]]] = {}

    def limits_for(self, requester: str) -> RequesterLimits:
        return self.config.requesters.get(requester, self.config.default)

    def used(self, requester: str) -> tuple[Usage, int]:
        """Usage and request count of ``requester`` in its current window."""
        with self._lock:
            return self._window(requester, self.limits_for(requester))

    def _window(self, requester: str, lim: RequesterLimits) -> tuple[Usage, int]:
        log = self._log.setdefault(requester, deque())
        horizon = self._clock() - lim.window_s
        while log and log[0][0] < horizon:
            log.popleft()
        total = Usage()
        for entry in log:
            total = total + entry[1]
        return total, len(log)

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        cfg = self.config
        who = ctx.requester
        if cfg.allow is not None and who not in cfg.allow:
            return Reply.refuse(AccessDenied(f"requester {who!r} is not allowed by teacher "
                                             f"{ctx.teacher_id!r}"))
        if cfg.require_bound and not ctx.bound:
            return Reply.refuse(AccessDenied(
                f"teacher {ctx.teacher_id!r} requires the requester id in the key "
                f"(…/{request.op}/<requester>); got the bare key"))
        if request.op == "card":
            return call_next(request, ctx)
        lim = self.limits_for(who)
        with self._lock:
            used, n_req = self._window(who, lim)
            if lim.requests_per_window is not None and n_req >= lim.requests_per_window:
                return Reply.refuse(BudgetExceeded(
                    f"requester {who!r} made {n_req} requests in {lim.window_s:g} s "
                    f"(allowed {lim.requests_per_window})"))
            left_q = _left(lim.questions_per_window, used.questions)
            left_s = _left(lim.samples_per_window, used.samples)
            left_b = _left(lim.bytes_per_window, used.bytes)
            body = request.body
            if isinstance(body, LocalizeBody):
                rows = _rows_of(body)
                if rows > lim.max_localize_rows:
                    return Reply.refuse(BudgetRefused(
                        f"localize batch of {rows} rows exceeds max_localize_rows="
                        f"{lim.max_localize_rows}"))
                if left_q is not None and rows > left_q:
                    return Reply.refuse(BudgetExceeded(
                        f"requester {who!r} has {left_q} of {lim.questions_per_window} questions "
                        f"left in this {lim.window_s:g} s window (asked {rows})"))
                reserved = Usage(questions=rows)
            elif isinstance(body, TransferBody):
                for left, name in ((left_q, "questions"), (left_s, "samples"), (left_b, "bytes")):
                    if left is not None and left <= 0:
                        return Reply.refuse(BudgetExceeded(
                            f"requester {who!r} has no {name} left in this {lim.window_s:g} s "
                            f"window"))
                b = body.budget
                changes: dict[str, Any] = {}
                caps = lim.transfer_caps()
                if caps is not None:
                    for name in ("max_questions", "max_per_class", "max_total",
                                 "max_replay_per_class", "max_reply_bytes", "wall_time_s",
                                 "think_time_s", "memory_mb"):
                        changes[name] = min(getattr(b, name), getattr(caps, name))
                for name, left in (("max_questions", left_q), ("max_total", left_s),
                                   ("max_reply_bytes", left_b)):
                    if left is not None:
                        changes[name] = min(changes.get(name, getattr(b, name)), left)
                if changes:
                    b = b.replace(**changes)
                    request = request.model_copy(update={"body": body.model_copy(update={"budget": b})})
                reserved = Usage(questions=b.max_questions, samples=b.max_total,
                                 bytes=b.max_reply_bytes)
            else:  # pragma: no cover - the envelope admits no other op
                reserved = Usage()
            entry = [self._clock(), reserved]
            self._log.setdefault(who, deque()).append(entry)
        reply = call_next(request, ctx)
        with self._lock:
            entry[1] = reply.usage  # the reservation becomes what was really consumed
        return reply


def _left(cap: int | None, used: int) -> int | None:
    return None if cap is None else max(0, cap - used)


def _rows_of(body: LocalizeBody) -> int:
    shape = body.x.get("shape")
    if isinstance(shape, list) and shape and all(isinstance(d, int) for d in shape):
        return int(shape[0]) if len(shape) == 2 else 1
    return 0  # malformed; the handler's array check answers wire.decode


