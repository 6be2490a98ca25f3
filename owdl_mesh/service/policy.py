"""The teacher's policy: small composable mods around its handlers (docs/architecture.md).

A handler answers one decoded request; a mod wraps one::

    Handler = Callable[[Request, Context], Reply]
    Mod     = Callable[[Request, Context, CallNext], Reply]      # CallNext is a Handler

:func:`compose` nests mods around a handler (the first one is the outermost). A mod refuses
by returning :meth:`Reply.refuse` — an error frame with a stable code — never by letting an
exception escape. Each mod below does one thing and reads its settings from one typed
:class:`PolicyConfig`; :class:`BudgetPolicy` is the teacher's usual chain of all of them:

=====================  ======================================  ========================
mod (in chain order)   rule                                     refusal code
=====================  ======================================  ========================
:class:`AllowList`     requester in ``allow`` (when set)        ``mesh.denied``
:class:`RequireBound`  key carries the requester (when          ``mesh.denied``
                       ``require_bound``; see mesh.keys)
:class:`LocalizeRows`  ≤ ``max_localize_rows`` rows per batch   ``budget.refused``
:class:`PerTransfer`   the requested budget is clamped to       (clamps, never refuses)
                       ``per_transfer`` (only the fields set)
:class:`Window`        ≤ ``requests_per_window`` requests;      ``budget.exceeded``
                       localize rows + transfer questions,
                       transfer samples and bytes (request +
                       reply) within their ``*_per_window``
                       allowance; a transfer is clamped to
                       what is left
=====================  ======================================  ========================

Cards pass every mod except the identity checks. A localize row is a question like any
other: answers leave the teacher either way, so both count against the same window.
Windows slide (``window_s`` seconds). A transfer reserves its granted budget when admitted
and is charged its actual usage when done, so concurrent requests of one requester cannot
overrun the window.
"""

from __future__ import annotations

import dataclasses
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
from owdl_mesh.service.envelope import LocalizeBody, Request, TransferBody, request_bytes
from owdl_mesh.transfer.budget import Budget

__all__ = ["Context", "Usage", "Reply", "Handler", "CallNext", "Mod", "Middleware", "compose",
           "TransferCaps", "RequesterLimits", "PolicyConfig", "AllowList", "RequireBound",
           "LocalizeRows", "PerTransfer", "Window", "BudgetPolicy", "load_policy"]


@dataclass(frozen=True, kw_only=True)
class Context:
    """What the teacher knows about a request besides its envelope.

    ``requester`` is the id budgets are accounted against (the envelope's); ``bound`` is
    True when the query key carried it too (authenticated as far as an ACL on the TLS
    identity restricts that key; the in-memory teacher binds by construction).
    ``received`` is ``time.monotonic()`` at arrival; ``gone`` is set by a transport that
    learns the requester has left (its session closed) while the request waits or runs.
    """

    teacher_id: str
    requester: str
    bound: bool
    received: float = field(default_factory=time.monotonic)
    gone: threading.Event | None = None


@dataclass(frozen=True, kw_only=True)
class Usage:
    """What a request consumed: questions (rows answered), samples and bytes that left."""

    questions: int = 0
    samples: int = 0
    bytes: int = 0

    def __add__(self, other: Usage) -> Usage:
        return Usage(questions=self.questions + other.questions,
                     samples=self.samples + other.samples, bytes=self.bytes + other.bytes)


@dataclass(frozen=True)
class Reply:
    """A handler's answer: a result (``doc``), or a refusal (``error``) with its detail.

    ``doc`` is a typed reply (:class:`~owdl_mesh.service.replies.TransferReply`,
    :class:`~owdl_mesh.service.replies.LocalizeReply`, a
    :class:`~owdl_mesh.transfer.link.Card`) or any msgpack-able value; :meth:`document` is
    what travels.
    """

    doc: Any = None
    error: OwdlError | None = None
    detail: dict[str, Any] = field(default_factory=dict)
    usage: Usage = field(default_factory=Usage)

    @property
    def ok(self) -> bool:
        """True when the handler answered (no refusal)."""
        return self.error is None

    @classmethod
    def refuse(cls, exc: OwdlError, detail: dict[str, Any] | None = None) -> Reply:
        """A refusal with ``exc`` (its code travels) and optional ``detail`` for the error frame."""
        return cls(error=exc, detail=detail or {})

    def document(self) -> Any:
        """The msgpack-able result document of an ``ok`` reply (typed replies' ``to_doc()``)."""
        to_doc = getattr(self.doc, "to_doc", None)
        return to_doc() if callable(to_doc) else self.doc


Handler = Callable[[Request, Context], Reply]
CallNext = Handler
Mod = Callable[[Request, Context, CallNext], Reply]
#: The older name of :data:`Mod`.
Middleware = Mod


def compose(handler: Handler, mods: Sequence[Mod]) -> Handler:
    """``mods[0](req, ctx, mods[1](…, handler))``: the first is outermost."""
    h = handler
    for mod in reversed(mods):
        h = _bind(mod, h)
    return h


def _bind(mod: Mod, call_next: Handler) -> Handler:
    def handler(request: Request, ctx: Context) -> Reply:
        return mod(request, ctx, call_next)

    return handler


# -- settings -----------------------------------------------------------------------------

class TransferCaps(BaseModel):
    """Per-transfer caps of one requester: each field set caps that field of the request.

    Fields left out cap nothing (the teacher's card caps still apply afterwards).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    max_questions: int | None = Field(None, gt=0)
    max_per_class: int | None = Field(None, gt=0)
    max_total: int | None = Field(None, gt=0)
    max_replay_per_class: int | None = Field(None, ge=0)
    max_reply_bytes: int | None = Field(None, gt=0)
    wall_time_s: float | None = Field(None, gt=0)
    think_time_s: float | None = Field(None, gt=0)
    memory_mb: int | None = Field(None, gt=0)

    def apply(self, budget: Budget) -> Budget:
        """``budget`` with every set field lowered to its cap."""
        changes = {name: min(getattr(budget, name), cap)
                   for name, cap in self.model_dump(exclude_none=True).items()
                   if cap < getattr(budget, name)}
        return budget.replace(**changes) if changes else budget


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
    per_transfer: TransferCaps | None = None

    def transfer_caps(self) -> TransferCaps | None:
        """The caps clamped into each of this requester's transfers, or None for none."""
        return self.per_transfer

    @property
    def has_window_limit(self) -> bool:
        """Whether any sliding-window allowance applies (else the window tracks nothing)."""
        return any(v is not None for v in (self.requests_per_window, self.questions_per_window,
                                           self.samples_per_window, self.bytes_per_window))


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

    A requester named under ``requesters`` gets its own table instead of ``default``, whole
    (see :meth:`limits_for`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    allow: list[str] | None = None
    require_bound: bool = False
    default: RequesterLimits = RequesterLimits()
    requesters: dict[str, RequesterLimits] = {}

    def limits_for(self, requester: str) -> RequesterLimits:
        """``requesters[requester]`` when it is named there (whole, not merged with
        ``default``), else ``default``."""
        return self.requesters.get(requester, self.default)


def load_policy(path: str | Path) -> PolicyConfig:
    """Read ``[policy]`` from a TOML file (the whole file may be just that table)."""
    data = read_toml(path, "policy file")
    unknown = sorted(set(data) - {"policy"})
    if unknown:
        raise ConfigError(f"policy file {path}: unknown table(s) {', '.join(unknown)} (expected [policy])")
    try:
        return PolicyConfig.model_validate(data.get("policy", {}))
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ()))
        raise ConfigError(f"policy file {path}: {where}: {err.get('msg')}") from None


# -- the mods -----------------------------------------------------------------------------

@dataclass(frozen=True)
class AllowList:
    """Refuse (``mesh.denied``) requesters not in ``config.allow`` (when it is set)."""

    config: PolicyConfig

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        """The mod: refuse a requester outside the allow list, else hand the request on."""
        allow = self.config.allow
        if allow is not None and ctx.requester not in allow:
            return Reply.refuse(AccessDenied(f"requester {ctx.requester!r} is not allowed by "
                                             f"teacher {ctx.teacher_id!r}"))
        return call_next(request, ctx)


@dataclass(frozen=True)
class RequireBound:
    """Refuse (``mesh.denied``) requests whose key did not carry the requester id."""

    config: PolicyConfig

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        """The mod: refuse a request on the bare key when ``require_bound`` is set, else hand it on."""
        if self.config.require_bound and not ctx.bound:
            return Reply.refuse(AccessDenied(
                f"teacher {ctx.teacher_id!r} requires the requester id in the key "
                f"(…/{request.op}/<requester>); got the bare key"))
        return call_next(request, ctx)


@dataclass(frozen=True)
class LocalizeRows:
    """Refuse (``budget.refused``) localize batches above ``max_localize_rows``."""

    config: PolicyConfig

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        """The mod: refuse a localize batch of more rows than the requester's
        ``max_localize_rows``; other ops pass untouched.
        """
        body = request.body
        if isinstance(body, LocalizeBody):
            cap = self.config.limits_for(ctx.requester).max_localize_rows
            rows = _rows_of(body)
            if rows > cap:
                return Reply.refuse(BudgetRefused(
                    f"localize batch of {rows} rows exceeds max_localize_rows={cap}"))
        return call_next(request, ctx)


@dataclass(frozen=True)
class PerTransfer:
    """Clamp a transfer's requested budget to the requester's ``per_transfer`` caps."""

    config: PolicyConfig

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        """The mod: hand a transfer on with its budget lowered to the requester's caps."""
        body = request.body
        caps = self.config.limits_for(ctx.requester).per_transfer
        if isinstance(body, TransferBody) and caps is not None:
            request = _with_budget(request, body, caps.apply(body.budget))
        return call_next(request, ctx)


class Window:
    """Sliding-window allowances per requester (see the module docstring). Thread-safe.

    Each requester with a ``*_per_window`` or ``requests_per_window`` limit has an account:
    its charges in time order and their running totals, so admitting a request costs the
    same whether the window holds one request or ten thousand. Requesters without such a
    limit are not tracked at all (no cost, no memory); :meth:`used` reports zero for them.

    Parameters
    ----------
    config: the limits.
    clock: seconds, monotonic (tests pass their own to move windows deterministically).
    """

    def __init__(self, config: PolicyConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._lock = threading.Lock()
        self._accounts: dict[str, _Account] = {}

    def used(self, requester: str) -> tuple[Usage, int]:
        """Usage and request count of ``requester`` in its current window."""
        lim = self.config.limits_for(requester)
        with self._lock:
            acct = self._accounts.get(requester)
            if acct is None:
                return Usage(), 0
            acct.expire(self._clock() - lim.window_s)
            return acct.total(), len(acct.charges)

    def total_used(self) -> tuple[Usage, int]:
        """Usage and request count in every tracked requester's current window, summed
        (a fleet-wide figure for metrics: no requester id in it)."""
        total, n = Usage(), 0
        with self._lock:
            for who, acct in self._accounts.items():
                acct.expire(self._clock() - self.config.limits_for(who).window_s)
                total, n = total + acct.total(), n + len(acct.charges)
        return total, n

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        """The mod: refuse a request the requester's window allowance cannot hold, else reserve
        its most usage, hand it on, and settle the reservation to what the reply used (a refused
        transfer still counts its request bytes). ``card`` and ``receipt`` are never charged.
        """
        lim = self.config.limits_for(ctx.requester)
        if request.op in ("card", "receipt") or not lim.has_window_limit:
            return call_next(request, ctx)
        with self._lock:
            admitted = self._admit(request, ctx.requester, lim)
            if isinstance(admitted, Reply):
                return admitted
            request, acct, charge = admitted
        reply = call_next(request, ctx)
        used = reply.usage
        body = request.body
        if not reply.ok and isinstance(body, TransferBody):  # refused: the request still came
            used = Usage(bytes=request_bytes(body.questioner_source, body.params))
        with self._lock:
            acct.settle(charge, used)  # the reservation becomes what was really consumed
        return reply

    def _admit(self, request: Request, who: str,
               lim: RequesterLimits) -> Reply | tuple[Request, _Account, _Charge]:
        """Refuse, or reserve the request's most usage (lock held)."""
        acct = self._accounts.setdefault(who, _Account())
        acct.expire(self._clock() - lim.window_s)
        n_req = len(acct.charges)
        if lim.requests_per_window is not None and n_req >= lim.requests_per_window:
            return Reply.refuse(BudgetExceeded(
                f"requester {who!r} made {n_req} requests in {lim.window_s:g} s "
                f"(allowed {lim.requests_per_window})"))
        left = {"questions": _left(lim.questions_per_window, acct.questions),
                "samples": _left(lim.samples_per_window, acct.samples),
                "bytes": _left(lim.bytes_per_window, acct.bytes)}
        body = request.body
        if isinstance(body, LocalizeBody):
            rows = _rows_of(body)
            if left["questions"] is not None and rows > left["questions"]:
                return Reply.refuse(BudgetExceeded(
                    f"requester {who!r} has {left['questions']} of {lim.questions_per_window} "
                    f"questions left in this {lim.window_s:g} s window (asked {rows})"))
            reserved = Usage(questions=rows)
        elif isinstance(body, TransferBody):
            carried = request_bytes(body.questioner_source, body.params)
            empty = [name for name, n in left.items() if n is not None and n <= 0]
            if not empty and left["bytes"] is not None and carried >= left["bytes"]:
                empty = ["bytes"]  # the request alone uses up what is left
            if empty:
                return Reply.refuse(BudgetExceeded(
                    f"requester {who!r} has no {empty[0]} left in this {lim.window_s:g} s window"
                    + (f" (this request carries {carried} bytes)" if empty[0] == "bytes" else "")))
            reply_left = None if left["bytes"] is None else left["bytes"] - carried
            b = TransferCaps(max_questions=left["questions"], max_total=left["samples"],
                             max_reply_bytes=reply_left).apply(body.budget)
            request = _with_budget(request, body, b)
            reserved = Usage(questions=b.max_questions, samples=b.max_total,
                             bytes=b.max_reply_bytes + carried)
        else:  # pragma: no cover - the envelope admits no other op
            reserved = Usage()
        return request, acct, acct.charge(self._clock(), reserved)


@dataclass
class _Charge:
    at: float
    usage: Usage


@dataclass
class _Account:
    """One requester's charges in arrival order, with their running totals."""

    charges: deque[_Charge] = field(default_factory=deque)
    questions: int = 0
    samples: int = 0
    bytes: int = 0

    def _add(self, u: Usage, sign: int) -> None:
        self.questions += sign * u.questions
        self.samples += sign * u.samples
        self.bytes += sign * u.bytes

    def charge(self, at: float, usage: Usage) -> _Charge:
        c = _Charge(at, usage)
        self.charges.append(c)
        self._add(usage, +1)
        return c

    def settle(self, c: _Charge, actual: Usage) -> None:
        self._add(c.usage, -1)
        c.usage = actual
        self._add(actual, +1)

    def expire(self, horizon: float) -> None:
        while self.charges and self.charges[0].at < horizon:
            self._add(self.charges.popleft().usage, -1)

    def total(self) -> Usage:
        return Usage(questions=self.questions, samples=self.samples, bytes=self.bytes)


class BudgetPolicy:
    """The teacher's usual policy: :class:`AllowList` → :class:`RequireBound` →
    :class:`LocalizeRows` → :class:`PerTransfer` → :class:`Window`, as one mod.

    Parameters
    ----------
    config: limits, allow list and identity binding (default: no limits).
    clock: seconds, monotonic, for the window (tests pass their own).
    """

    def __init__(self, config: PolicyConfig | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config or PolicyConfig()
        self.window = Window(self.config, clock=clock)
        self.mods: tuple[Mod, ...] = (AllowList(self.config), RequireBound(self.config),
                                      LocalizeRows(self.config), PerTransfer(self.config),
                                      self.window)

    def limits_for(self, requester: str) -> RequesterLimits:
        """The limits that apply to ``requester`` (see :meth:`PolicyConfig.limits_for`)."""
        return self.config.limits_for(requester)

    def used(self, requester: str) -> tuple[Usage, int]:
        """Usage and request count of ``requester`` in its current window."""
        return self.window.used(requester)

    def __call__(self, request: Request, ctx: Context, call_next: CallNext) -> Reply:
        """The mod: the request through every mod of the policy in order, then ``call_next``."""
        return compose(call_next, self.mods)(request, ctx)


def _left(cap: int | None, used: int) -> int | None:
    return None if cap is None else max(0, cap - used)


def _with_budget(request: Request, body: TransferBody, budget: Budget) -> Request:
    if budget is body.budget:
        return request
    return dataclasses.replace(request, body=body.model_copy(update={"budget": budget}))


def _rows_of(body: LocalizeBody) -> int:
    shape = body.x.get("shape")
    if isinstance(shape, list) and shape and all(isinstance(d, int) for d in shape):
        return int(shape[0]) if len(shape) == 2 else 1
    return 0  # malformed; the handler's array check answers wire.decode
