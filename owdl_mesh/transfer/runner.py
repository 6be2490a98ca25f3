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
from dataclasses import dataclass, field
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

__all__ = ["TeacherHandle", "TransferResult", "Runner", "InProcessRunner"]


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


@dataclass
class TransferResult:
    """Outcome of one questioner run. ``samples`` is set only when ``ok``.

    ``budget`` is the granted budget, or the requested one when ``granted`` is False (the
    transfer was refused before the teacher granted anything).
    """

    ok: bool
    questioner: str
    questioner_sha256: str
    budget: Budget
    granted: bool = True
    samples: SampleSet | None = None
    error_code: str | None = None
    error_message: str | None = None
    questions_used: int = 0
    reply_bytes: int = 0
    wall_s: float = 0.0
    think_s: float = 0.0
    model_s: float = 0.0
    layers: tuple[str, ...] = ()
    stderr: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def raise_for_error(self) -> SampleSet:
        """The samples, or the error as an exception of the right class."""
        if self.ok and self.samples is not None:
            return self.samples
        from owdl_mesh.errors import error_for_code

        raise error_for_code(self.error_code or "error", self.error_message or "transfer failed")

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no arrays): what ledgers and CLIs print.

        ``receipt`` (a student's result from a teacher that takes delivery receipts):
        ``"acknowledged"``, or why the teacher's ledger will not say delivered.
        ``from_inbox``: ``True`` when the samples are a delivery the student kept from an
        earlier run (:mod:`owdl_mesh.service.inbox`), not bought by this transfer.
        """
        extra: dict[str, Any] = {k: self.extra[k] for k in ("receipt", "reply_sha256", "from_inbox")
                                 if k in self.extra}
        return {**extra,
            "ok": self.ok, "questioner": self.questioner, "sha256": self.questioner_sha256,
            "error_code": self.error_code, "error_message": self.error_message,
            "questions_used": self.questions_used,
            "samples": len(self.samples) if self.samples is not None else 0,
            "per_class": self.samples.per_class_counts() if self.samples is not None else {},
            "reply_bytes": self.reply_bytes, "wall_s": round(self.wall_s, 6),
            "think_s": round(self.think_s, 6), "model_s": round(self.model_s, 6),
            "layers": list(self.layers), "budget": self.budget.to_dict(),
        }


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
