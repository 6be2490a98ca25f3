"""Running a questioner against a teacher: the handle it sees, the result, the runners.

Runners share one signature, so the sandboxed runner is a drop-in for the in-process one::

    result = runner.run(program, teacher_model, budget, seed=0, params=None)

and never raise for a failing questioner: the outcome is in :class:`TransferResult`
(``ok``, a stable ``error_code``, a message, and whatever was measured). Only programming
errors of the host itself propagate.

The handle a questioner's ``run(teacher, rng)`` receives (:class:`TeacherHandle`) is an
:class:`owdl_mesh.qkit.Teacher`; its docstring lists the members.
"""

from __future__ import annotations

import threading
import time
import types
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from owdl_mesh.errors import Cancelled, OwdlError, QuestionerCrashed, SandboxTimeout
from owdl_mesh.qkit import TeacherBase
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, parse_source
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel
from owdl_mesh.transfer.samples import SampleSet

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["TeacherHandle", "TransferResult", "SandboxReport", "Runner", "InProcessRunner",
           "result_fields"]


class TeacherHandle(TeacherBase):
    """:class:`owdl_mesh.qkit.Teacher` in-process: asks and replays go to the host's record.

    ``deadline`` (``time.monotonic()`` seconds) and ``cancel`` (set when the requester has
    gone) are checked at every ``ask``/``replay``.
    """

    def __init__(self, record: QuestionRecord, params: dict[str, Any], k: int,
                 deadline: float | None = None, cancel: threading.Event | None = None) -> None:
        super().__init__(record.budget, n_inputs=record.n_inputs, n_classes=record.n_classes,
                         rank_depth=record.rank_depth, k=k, params=params)
        self._record = record
        self._deadline = deadline
        self._cancel = cancel

    def _check_clock(self) -> None:
        if self._cancel is not None and self._cancel.is_set():
            raise Cancelled("the requester left; the transfer was stopped")
        if self._deadline is not None and time.monotonic() > self._deadline:
            raise SandboxTimeout(f"transfer exceeded wall_time_s={self.budget.wall_time_s}")

    def ask(self, x: ArrayLike) -> np.ndarray:
        self._check_clock()
        return self._record.ask(x)

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        return self._record.history()

    def replay(self, cls: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._check_clock()
        return self._record.replay(cls, n)

    @property
    def questions_left(self) -> int:
        return self._record.questions_left


def _part(default: Any = None, *, required: bool = False, wire: bool | str = False, summary: str | None = None,
          ledger: str | None = None, when_set: bool = False) -> Any:
    """A :class:`TransferResult` field and where it travels (its ``metadata``):

    ``wire``: in the ``transfer`` reply document (:class:`~owdl_mesh.service.TransferReply`
    is derived from these fields, one wire field each, under the field's name or the one
    given);
    ``summary``: the key of :meth:`TransferResult.summary` (the CLI's and the learner's
    JSON), left out when ``when_set`` and the value is ``None``/``False``; ``ledger``: the
    :class:`~owdl_mesh.ledger.LedgerEntry` field it is written to, and read back from by the
    inbox.
    """
    meta = {"wire": wire, "summary": summary, "ledger": ledger, "when_set": when_set}
    if required:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class SandboxReport:
    """What the sandbox runner measured of one run, for logs, benchmarks and ``owdl
    questioner``: the start kind (``warm``/``cold``), the child's pid, start-up and acquire
    times, notes on layers that did not take, the limits in force, ``serve_s`` (program
    handed over → selection received), the frames and asks exchanged, the rows the child
    made the teacher evaluate, the ask cycle (median/p90/mean seconds), and how the child
    ended (exit status, stderr bytes it wrote)."""

    start: str | None = None
    pid: int | None = None
    startup_s: float | None = None
    acquire_s: float | None = None
    layer_notes: dict[str, str] = field(default_factory=dict)
    limits: dict[str, Any] = field(default_factory=dict)
    serve_s: float | None = None
    asks: int = 0
    frames: int = 0
    rows_sent: int = 0
    replay_rows: int = 0
    ask_cycle_s: dict[str, float] | None = None
    exit: int | str | None = None
    stderr_bytes: int = 0


@dataclass
class TransferResult:
    """Outcome of one questioner run. ``samples`` is set only when ``ok``.

    ``budget`` is the granted budget, or the requested one when ``granted`` is False (the
    transfer was refused before the teacher granted anything).

    Every field is defined once, here, with where it travels (:func:`_part`): the reply
    document, the ledger row, the inbox's rebuilt result and :meth:`summary` are derived
    from these definitions, so a new field is one edit plus its tests
    (``tests/unit/test_result_fields.py`` fails where it is not).

    The delivery fields are the student's: ``transfer_id`` (the join key of both ledgers),
    ``attempts`` (tries, retries included), ``receipt`` (``"acknowledged"``, or why the
    teacher's ledger will not say delivered), ``from_inbox`` (the samples are a delivery
    kept from an earlier run, not bought by this transfer), ``retry_after_s`` and
    ``busy_position`` (a busy teacher's hint and place in line), ``keep_error`` (the inbox
    could not keep the samples) and ``ledger_error`` (the student's row could not be
    written: a failure callers must report). ``params_bytes`` is what the questioner's
    parameters weighed on the request.
    """

    ok: bool = _part(required=True, wire=True, summary="ok")
    questioner: str = _part(required=True, wire=True, summary="questioner", ledger="questioner")
    questioner_sha256: str = _part(required=True, wire="sha256", summary="sha256",
                                   ledger="questioner_sha256")
    budget: Budget = _part(required=True, summary="budget")
    granted: bool = _part(True)
    samples: SampleSet | None = _part(summary="samples")
    error_code: str | None = _part(wire=True, summary="error_code")
    error_message: str | None = _part(wire=True, summary="error_message", ledger="error_message")
    questions_used: int = _part(0, wire=True, summary="questions_used", ledger="questions_used")
    reply_bytes: int = _part(0, wire=True, summary="reply_bytes", ledger="bytes")
    wall_s: float = _part(0.0, wire=True, summary="wall_s")
    think_s: float = _part(0.0, wire=True, summary="think_s")
    model_s: float = _part(0.0, wire=True, summary="model_s")
    layers: tuple[str, ...] = _part((), wire=True, summary="layers", ledger="layers")
    stderr: str = _part("")
    transfer_id: str | None = _part(summary="transfer_id")
    reply_sha256: str | None = _part(summary="reply_sha256", ledger="reply_sha256", when_set=True)
    attempts: int | None = _part(summary="attempts", when_set=True)
    receipt: str | None = _part(summary="receipt", when_set=True)
    from_inbox: bool = _part(False, summary="from_inbox", when_set=True)
    retry_after_s: float | None = _part(summary="retry_after_s", when_set=True)
    busy_position: int | None = _part(summary="busy_position", when_set=True)
    keep_error: str | None = _part(summary="keep_error", when_set=True)
    ledger_error: str | None = _part(summary="ledger_error", when_set=True)
    params_bytes: int = _part(0)
    sandbox: SandboxReport | None = _part()

    def raise_for_error(self) -> SampleSet:
        """The samples, or the error as an exception of the right class."""
        if self.ok and self.samples is not None:
            return self.samples
        from owdl_mesh.errors import error_for_code

        raise error_for_code(self.error_code or "error", self.error_message or "transfer failed")

    @classmethod
    def failed(cls, program_name: str, program_sha256: str, budget: Budget, exc: OwdlError,
               **fields: Any) -> TransferResult:
        """A transfer that ended in ``exc`` before any grant (``granted`` False)."""
        return cls(ok=False, questioner=program_name, questioner_sha256=program_sha256,
                   budget=budget, granted=False, error_code=exc.code, error_message=str(exc),
                   **fields)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no arrays): what ledgers, the learner's events and CLIs print,
        one key per field that has a ``summary`` name (:func:`_part`)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            key = f.metadata.get("summary")
            if key is None:
                continue
            value = getattr(self, f.name)
            if f.metadata["when_set"] and (value is None or value is False):
                continue
            out[key] = _summary_value(value)
        s = self.samples
        out["per_class"] = s.per_class_counts() if s is not None else {}
        return out


def _summary_value(value: Any) -> Any:
    if isinstance(value, Budget):
        return value.to_dict()
    if isinstance(value, SampleSet):
        return len(value)
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, float):
        return round(value, 6)
    return value


def result_fields(where: str) -> dict[str, str]:
    """``{field: name there}`` of the :class:`TransferResult` fields that travel ``where``
    (``"wire"``, ``"summary"`` or ``"ledger"``)."""
    out = {}
    for f in fields(TransferResult):
        there = f.metadata.get(where)
        if there:
            out[f.name] = f.name if there is True else there
    return out


class Runner(Protocol):
    """Runs a questioner program against a teacher model under a granted budget.

    Built-in runners also take ``cancel=`` (a :class:`threading.Event`): once it is set the
    run stops as soon as it can and fails with ``mesh.cancelled``; callers pass it only when
    they have one, so runners without it keep working.
    """

    def run(self, program: QuestionerProgram, teacher: TeacherModel, budget: Budget, *,
            seed: int = 0, params: dict[str, Any] | None = None, k: int = 10,
            codec: str = "plain") -> TransferResult:
        ...


class InProcessRunner:
    """Runs a *trusted* questioner in this process (no isolation, no preemption).

    For the student's own previous model and for experiments. The budget's question and
    sample caps are enforced exactly as in the sandbox (by :class:`QuestionRecord`); time
    caps are checked at every ``ask``/``replay`` and at the end, not preemptively.
    """

    layers: tuple[str, ...] = ("in-process",)

    def __init__(self) -> None:
        self._code_cache: dict[str, types.CodeType] = {}

    def _compile(self, program: QuestionerProgram) -> types.CodeType:
        code = self._code_cache.get(program.sha256)
        if code is None:
            # a syntax error is one even for a program built without the static check
            code = compile(parse_source(program.source, program.origin), program.origin, "exec")
            self._code_cache[program.sha256] = code
        return code

    def run(self, program: QuestionerProgram, teacher: TeacherModel, budget: Budget, *,
            seed: int = 0, params: dict[str, Any] | None = None, k: int = 10,
            codec: str = "plain", cancel: threading.Event | None = None) -> TransferResult:
        t0 = time.monotonic()
        c0 = time.thread_time()
        result = TransferResult(ok=False, questioner=program.name,
                                questioner_sha256=program.sha256, budget=budget,
                                layers=self.layers)
        record: QuestionRecord | None = None
        try:
            record = QuestionRecord(teacher, budget, codec=codec)
            resolved = program.resolve_params(params)
            handle = TeacherHandle(record, resolved, k, deadline=t0 + budget.wall_time_s,
                                   cancel=cancel)
            namespace: dict[str, Any] = {"__name__": f"questioner_{program.name}"}
            code = self._compile(program)
            rng = np.random.default_rng(seed)
            try:
                exec(code, namespace)  # trusted code by contract
                selection = namespace["run"](handle, rng)
            except OwdlError:
                raise
            except Exception as exc:  # the questioner's own bug
                raise QuestionerCrashed(
                    f"questioner {program.name!r} raised {type(exc).__name__}: {exc}") from exc
            think = time.thread_time() - c0 - record.model_time_s
            if think > budget.think_time_s:
                raise SandboxTimeout(f"questioner thought for {think:.2f} s, more than "
                                     f"think_time_s={budget.think_time_s}")
            samples = record.build_reply(selection)
            result.ok = True
            result.samples = samples
            result.reply_bytes = samples.count_bytes(codec)
        except OwdlError as exc:
            result.error_code = exc.code
            result.error_message = str(exc)
        finally:
            result.wall_s = time.monotonic() - t0
            if record is not None:
                result.questions_used = record.questions_used
                result.model_s = record.model_time_s
                result.think_s = max(0.0, time.thread_time() - c0 - record.model_time_s)
        return result
