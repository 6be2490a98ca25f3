"""SandboxRunner: the drop-in for InProcessRunner that runs a *foreign* questioner safely.

::

    SandboxRunner.run(program, teacher, budget, seed=, params=, k=, codec=) -> TransferResult
    ├── QuestionRecord(teacher, budget)         the host's authoritative record
    ├── child = pool.acquire() | cold start     locked down before it sees any code
    ├── child.lower_limits(budget)              prlimit: address space, CPU backstop
    ├── → start {source, params, seed, …}; arm the think-time watchdog
    ├── loop over the child's frames
    │     every frame, every row: charged to the work allowance (_Work), refused or not
    │     ask x      → validate (dtype, shape, NaN) → record.ask(x) → answer y | refused
    │     replay c,n → record.replay(c, n)       → replay ids, x, y | refused
    │     result     → selection of ids          → record.build_reply(selection)
    │     error      → the child's own report (its code is believed only from a short list)
    └── kill the child (always), reap it, keep the stderr tail

It never raises for anything the questioner does: every outcome is a
:class:`~owdl_mesh.transfer.runner.TransferResult` with a stable ``error_code``:

=========================  ==============================================================
code                       when
=========================  ==============================================================
``sandbox.violation``      stopped by seccomp (a forbidden system call: files, sockets,
                           processes, …; named, "forbidden system call: socket (41)",
                           when the trap report holds it) or by a signal the host did
                           not send
``sandbox.timeout``        think time (the child's own CPU time) or wall time ran out
``sandbox.memory``         the address-space cap was hit (MemoryError in the child)
``sandbox.protocol``       garbage, oversize or out-of-turn frames, more frames than the
                           budget allows (:class:`_Work`), or the child exited
``sandbox.unavailable``    seccomp (or the child) could not be set up: fail closed
``budget.exceeded``        asked past ``max_questions`` / sent more question rows than it,
                           refused ones included / re-read replay past n_classes × R /
                           reply over ``max_reply_bytes``
``questioner.selection``   unknown/duplicate ids, NaN, wrong shape, too many per class
``questioner.crashed``     the questioner raised (traceback in ``error_message``)
``data``                   a malformed ``ask`` (NaN, wrong width) caught in the child
=========================  ==============================================================

Times: ``wall_s`` is the whole call (start-up included); ``wall_time_s`` of the budget is
enforced from the moment the program is sent. ``think_s`` is the child's CPU time after
it received the program (the model's time is spent in the host and not counted);
``model_s`` is the host's time in the localizer. ``sandbox`` (a
:class:`~owdl_mesh.transfer.runner.SandboxReport`) has the start kind
(``warm``/``cold``), the start-up time, the child's pid and exit status, notes on layers
that did not take, the limits in force, and ``serve_s`` / ``asks`` / ``frames``: the time
from handing over the program to receiving the selection, and what was exchanged.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from owdl_mesh import wire
from owdl_mesh.errors import (
    BudgetExceeded,
    Cancelled,
    ConfigError,
    DataError,
    DecodeError,
    KindUnavailable,
    OversizeError,
    OwdlError,
    QuestionerCrashed,
    SandboxMemory,
    SandboxProtocolError,
    SandboxTimeout,
    SandboxViolation,
    SelectionError,
    error_for_code,
)
from owdl_mesh.sandbox import seccomp, syscalls
from owdl_mesh.sandbox.config import SandboxConfig
from owdl_mesh.sandbox.pipes import ChildDied
from owdl_mesh.sandbox.pool import SandboxPool
from owdl_mesh.sandbox.process import CHILD_ENV, ChildProcess, child_paths
from owdl_mesh.spec import RRF_K
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import ALLOWED_IMPORTS, QuestionerProgram, parse_source
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel
from owdl_mesh.transfer.runner import SandboxReport, TransferResult

__all__ = ["SandboxRunner", "CHILD_CODES"]

log = logging.getLogger("owdl_mesh.sandbox")

#: Error codes a child may report about itself; anything else becomes questioner.crashed.
CHILD_CODES: frozenset[str] = frozenset({
    "questioner.crashed", "questioner.selection", "questioner.kind", "questioner.check",
    "sandbox.memory", "budget.exceeded", "data",
})
_SELECTION_DTYPES = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<i8", "<u8",
                               "<f2", "<f4", "<f8", "|b1"})


class SandboxRunner:
    """Runs a questioner in a locked-down child process; same ``run`` as InProcessRunner.

    Parameters
    ----------
    pool_size: children to keep started and locked down ahead of transfers (0 = start
        one per transfer; a started child costs ~0.1–0.2 s, mostly importing numpy).
    pool: share an existing :class:`SandboxPool` instead (``pool_size`` is then ignored).
    config: the sandbox's own limits (:class:`SandboxConfig`).
    allow_unconfined: run even where seccomp cannot be installed — loudly (a warning on
        every run) and with ``"seccomp"`` missing from ``TransferResult.layers``. Off by
        default: without seccomp the runner refuses with ``sandbox.unavailable``.
    _skip_layers: layers the children leave out on purpose — fault injection for the tests
        of the fail-closed path; never needed in production.

    Thread-safe: concurrent ``run`` calls each get their own child.
    """

    def __init__(self, *, pool_size: int = 0, pool: SandboxPool | None = None,
                 config: SandboxConfig | None = None, allow_unconfined: bool = False,
                 _skip_layers: tuple[str, ...] = ()) -> None:
        if pool is not None and config is not None and pool.config != config:
            raise ConfigError("give either pool= or config=, not both with different limits")
        self.allow_unconfined = bool(allow_unconfined)
        if self.allow_unconfined:
            log.warning("SandboxRunner(allow_unconfined=True): foreign questioners will run "
                        "even where the seccomp filter cannot be installed")
        self._own_pool = pool is None
        self.pool = pool or SandboxPool(pool_size, config=config,
                                        allow_unconfined=self.allow_unconfined,
                                        skip=tuple(_skip_layers))
        self.config = self.pool.config

    # -- lifecycle ---------------------------------------------------------------------
    def close(self) -> None:
        """Kill the idle pre-started children of this runner's own pool."""
        if self._own_pool:
            self.pool.close()

    def __enter__(self) -> SandboxRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def layers(self) -> tuple[str, ...]:
        """Layers a child gets here (starts and kills one child to find out)."""
        child = self.pool.start_child()
        try:
            return child.layers
        finally:
            child.kill()

    # -- one transfer ------------------------------------------------------------------
    def _acquire(self, budget: Budget) -> tuple[ChildProcess, bool, dict[str, Any]]:
        """A child whose limits are the budget's: warm when the host can lower a pool child's
        to them, else a cold one that locks down with them.

        A host without CAP_SYS_RESOURCE (root in most containers) cannot ``prlimit`` a child
        that already dropped to nobody; a warm child would then keep the pool's larger
        memory limit while the ledger records the smaller one granted.
        """
        child, warm = self.pool.acquire(memory_mb=budget.memory_mb, think_time_s=budget.think_time_s)
        limits = child.lower_limits(memory_mb=budget.memory_mb, think_time_s=budget.think_time_s)
        if warm and limits["memory_mb"] > budget.memory_mb:
            child.kill(wait=False)
            cpu = int(math.ceil(budget.think_time_s + 1.0))
            child, warm = self.pool.start_child(memory_mb=budget.memory_mb, cpu_s=cpu), False
            limits = child.lower_limits(memory_mb=budget.memory_mb, think_time_s=budget.think_time_s)
            limits["cold_because"] = "the host cannot lower a warm child's memory limit"
        return child, warm, limits

    # One transfer's life in one try/finally: what it takes (the child, the cancel watch)
    # is released by the same finally, whichever step failed; split, the release would
    # have to follow the pieces around.
    def run(self, program: QuestionerProgram, teacher: TeacherModel, budget: Budget, *,  # noqa: PLR0915
            seed: int = 0, params: dict[str, Any] | None = None, k: int = RRF_K,
            codec: str = "plain", cancel: threading.Event | None = None) -> TransferResult:
        """Run ``program`` in a sandbox child. ``cancel``: when set (the requester left), the
        child is killed at once and the result fails with ``mesh.cancelled``."""
        t0 = time.monotonic()
        report = SandboxReport()
        result = TransferResult(ok=False, questioner=program.name,
                                questioner_sha256=program.sha256, budget=budget, sandbox=report)
        record: QuestionRecord | None = None
        child: ChildProcess | None = None
        cpu0 = 0.0
        watch: _CancelWatch | None = None
        try:
            record = QuestionRecord(teacher, budget, codec=codec)
            resolved = program.resolve_params(params)
            parse_source(program.source, program.origin)  # in the child a syntax error kills it
            if cancel is not None and cancel.is_set():
                raise Cancelled("the requester left before its transfer started")
            child, warm, limits = self._acquire(budget)
            if cancel is not None:
                watch = _CancelWatch(cancel, child)
            result.layers = child.layers
            report.start, report.pid = ("warm" if warm else "cold"), child.pid
            report.startup_s = round(child.ready_s, 6)
            report.acquire_s = round(time.monotonic() - t0, 6)
            report.layer_notes = dict(child.notes)
            if "seccomp" not in child.layers:
                log.warning("questioner %r runs WITHOUT seccomp (allow_unconfined=True)",
                            program.name)
            report.limits = limits
            child.frame_cap = self._frame_cap(budget, record)
            deadline = time.monotonic() + budget.wall_time_s
            child.send({"t": "start", "source": program.source, "origin": program.origin,
                        "name": program.name, "seed": int(seed), "params": resolved, "k": int(k),
                        "budget": budget.to_dict(), "n_inputs": record.n_inputs,
                        "n_classes": record.n_classes, "rank_depth": record.rank_depth,
                        "questions_left": record.questions_left,
                        "allowed": sorted(ALLOWED_IMPORTS), "frame_cap": child.frame_cap},
                       deadline, stage="sending the program")
            cpu0 = child.start_watch(budget.think_time_s)
            t_serve = time.perf_counter()
            selection = self._serve(child, record, deadline, report)
            report.serve_s = round(time.perf_counter() - t_serve, 6)
            result.think_s = max(0.0, child.cpu_s() - cpu0)
            child.kill(wait=False)  # dead now; the reaper tears it down off this path
            samples = record.build_reply(selection)
            result.ok = True
            result.samples = samples
            result.reply_bytes = samples.count_bytes(codec)
        except ChildDied as died:
            exc = self._death(died, child)
            if cancel is not None and cancel.is_set():
                exc = Cancelled("the requester left; its questioner was stopped")
            result.error_code, result.error_message = exc.code, str(exc)
        except OwdlError as exc:
            result.error_code, result.error_message = exc.code, str(exc)
        finally:
            if watch is not None:
                watch.end()
            if child is not None:
                if result.think_s == 0.0 and child.returncode is None:
                    result.think_s = max(0.0, child.cpu_s() - cpu0) if cpu0 else 0.0
                child.kill()  # no-op when already handed to the reaper
                result.stderr = child.stderr_text()
                report.exit = ("killed after the result" if child.returncode is None
                               else child.returncode)
                report.stderr_bytes = child.stderr_total
            if result.error_message is not None:
                log.info("questioner %r failed (%s): %s", program.name, result.error_code,
                         result.error_message)  # the full text stays in the teacher's log
                result.error_message = _outgoing(result.error_message, budget)
                result.reply_bytes = len(result.error_message.encode("utf-8"))
            result.wall_s = time.monotonic() - t0
            if record is not None:
                result.questions_used = record.questions_used
                result.model_s = record.model_time_s
        return result

    def _frame_cap(self, budget: Budget, record: QuestionRecord) -> int:
        """Bytes of the largest frame this budget can need, never more than the config's.

        The largest valid frames are an ask of every question the budget allows
        (``max_questions`` × N float32) and a selection of ``max_total`` ids per key (int64);
        64 KiB is room for the fields around them and an error message.
        """
        need = max(budget.max_questions * record.n_inputs * 4, 2 * budget.max_total * 8)
        return min(self.config.max_frame_bytes, need + (64 << 10))

    # -- the conversation --------------------------------------------------------------
    def _serve(self, child: ChildProcess, record: QuestionRecord, deadline: float,
               stats: SandboxReport) -> dict[str, Any]:
        """Answer the child's frames until it sends a result; return the decoded selection.

        ``stats`` gets ``asks`` and ``frames`` (counts), the rows sent, and ``ask_cycle_s``
        (median, p90, mean of the time from one answer written to the next: the questioner's
        round trip plus whatever it computes between asks), for logs and benchmarks.
        """
        n_inputs = record.n_inputs
        work = _Work.of(record)
        stats.asks = stats.frames = 0
        cycles: list[float] = []
        last_answer: float | None = None
        try:
            while True:
                msg = child.recv(deadline)
                stats.frames += 1
                work.frame()
                if msg["t"] == "ask":
                    stats.asks += 1
                    result = self._frame(child, record, msg, n_inputs, deadline, work)
                    now = time.perf_counter()
                    if last_answer is not None:
                        cycles.append(now - last_answer)
                    last_answer = now
                else:
                    result = self._frame(child, record, msg, n_inputs, deadline, work)
                    last_answer = None
                if result is not None:
                    return result
        finally:
            stats.rows_sent, stats.replay_rows = work.rows, work.replay_rows
            if cycles:
                cycles.sort()
                stats.ask_cycle_s = {"median": round(cycles[len(cycles) // 2], 7),
                                        "p90": round(cycles[int(len(cycles) * 0.9)], 7),
                                        "mean": round(sum(cycles) / len(cycles), 7)}

    def _frame(self, child: ChildProcess, record: QuestionRecord, msg: dict[str, Any],
               n_inputs: int, deadline: float, work: _Work) -> dict[str, Any] | None:
        """Handle one frame; the decoded selection when it was the result, else None."""
        t = msg["t"]
        if t == "ask":
            _keys(msg, {"t", "x"})
            # no element cap beyond the frame's: the frame cap bounds the allocation, and
            # every row sent is charged to the work allowance, answered or refused
            x = _array(msg["x"], "ask.x", dtypes={"<f4"}, shape=(None, n_inputs))
            work.ask(int(x.shape[0]))
            try:
                with np.errstate(all="ignore"):  # any localizer: no numpy warnings (host paths)
                    y = record.ask(x)            # on the teacher's stderr; bad answers → data
            except (BudgetExceeded, DataError) as exc:
                child.send({"t": "refused", "code": exc.code, "message": str(exc)}, deadline)
                return None
            child.send({"t": "answer", "y": wire.pack_array(y), "left": record.questions_left},
                       deadline)
            return None
        if t == "replay":
            _keys(msg, {"t", "cls", "n"})
            try:
                with np.errstate(all="ignore"):
                    ids, x, y = record.replay(msg["cls"], msg["n"])
            except (KindUnavailable, SelectionError) as exc:
                child.send({"t": "refused", "code": exc.code, "message": str(exc)}, deadline)
                return None
            work.replay(len(ids))
            child.send({"t": "replay", "ids": wire.pack_array(ids), "x": wire.pack_array(x),
                        "y": wire.pack_array(y)}, deadline)
            return None
        if t == "result":
            _keys(msg, {"t", "selection"})
            return _selection(msg["selection"], record)
        if t == "error":
            _keys(msg, {"t", "code", "message"})
            code, message = msg["code"], msg["message"]
            if not isinstance(code, str) or not isinstance(message, str):
                raise SandboxProtocolError("error frame needs string code and message")
            message = message[:4000]
            if code == "sandbox.memory":
                raise SandboxMemory(message)
            if code not in CHILD_CODES:
                raise QuestionerCrashed(f"questioner reported an unknown error code "
                                        f"{code[:64]!r}: {message}")
            raise error_for_code(code, message)
        else:
            raise SandboxProtocolError(f"unexpected frame type {t[:32]!r} from the child "
                                       "(expected ask, replay, result or error)")

    def _death(self, died: ChildDied, child: ChildProcess | None) -> OwdlError:
        sig = died.signal
        tail = child.stderr_text()[-300:].strip() if child is not None else ""
        hint = f"; stderr: {tail}" if tail else ""
        if died.returncode == int(signal.SIGSYS) and child is not None:
            # the trap's SIGSYS handler is libc's _exit: status 31, the call named on the
            # shared signal stack (a questioner's own os._exit(31) lands here too: its choice)
            nr = child.trapped_syscall()
            what = "a forbidden system call" if nr is None else \
                f"forbidden system call: {syscalls.name(nr, seccomp.machine()) or 'unknown'} ({nr})"
            return SandboxViolation(f"questioner was stopped by the seccomp filter ({what}) "
                                    f"while {died.stage}{hint}")
        if sig == signal.SIGSYS:
            return SandboxViolation(f"questioner was killed by the seccomp filter "
                                    f"(a forbidden system call) while {died.stage}{hint}")
        if sig in (signal.SIGXCPU, signal.SIGKILL):
            # SIGXCPU: RLIMIT_CPU's soft limit; SIGKILL not sent by the host: its hard
            # limit (the questioner ignored SIGXCPU) or the kernel's OOM killer
            return SandboxTimeout(f"questioner hit its CPU time limit (signal "
                                  f"{signal.Signals(sig).name}; or the OOM killer) while {died.stage}")
        if sig == signal.SIGXFSZ:
            return SandboxViolation(f"questioner tried to write a file while {died.stage}")
        if sig:
            return SandboxViolation(f"questioner child died from signal "
                                    f"{signal.Signals(sig).name} while {died.stage}{hint}")
        return SandboxProtocolError(f"questioner child exited (status {died.returncode}) "
                                    f"without a result while {died.stage}{hint}")


#: The most bytes of an error message that leave the teacher (the questioner shapes it).
MAX_ERROR_BYTES = 512
_CUT = " …"


def _outgoing(message: str, budget: Budget) -> str:
    """The error message as it travels to the student: host facts replaced by placeholders
    (:func:`_host_facts`), then at most ``MAX_ERROR_BYTES`` (or ``max_reply_bytes``, when
    smaller) bytes of UTF-8, cut at a character boundary.

    A questioner writes most of what an error message says (its exception text, its
    stderr tail, its own error frames), so the message is a channel out of the teacher:
    capped small here, and its bytes are the failed transfer's ``reply_bytes``. Scrubbing
    keeps the paths and environment a child can read out of honest messages (tracebacks,
    a stderr tail); a hostile questioner can still encode them, which the cap bounds.
    """
    for fact, placeholder in _host_facts():
        message = message.replace(fact, placeholder)
    limit = min(MAX_ERROR_BYTES, budget.max_reply_bytes)
    raw = message.encode("utf-8")
    if len(raw) <= limit:
        return message
    keep = max(0, limit - len(_CUT.encode("utf-8")))
    return raw[:keep].decode("utf-8", "ignore") + (_CUT if keep else "")


@functools.cache
def _host_facts() -> tuple[tuple[str, str], ...]:
    """``(text, placeholder)`` for what a child can read about this host, longest first.

    The child sees its ``sys.path`` (the interpreter's prefix, the venv, the checkout), its
    interpreter, its config (argv: those paths again) and its environment
    (:data:`CHILD_ENV`); the hostname and kernel are out of its reach (no ``uname`` in the
    filter, a UTS namespace).
    """
    import owdl_mesh

    facts: dict[str, str] = {}
    for p in child_paths():
        facts[p] = "<lib>"
    for p in (sys.base_prefix, sys.base_exec_prefix):
        facts[p] = facts[os.path.realpath(p)] = "<python-home>"
    for p in (sys.prefix, sys.exec_prefix):
        facts[p] = facts[os.path.realpath(p)] = "<prefix>"
    facts[sys.executable] = facts[os.path.realpath(sys.executable)] = "<python>"
    facts[str(Path(owdl_mesh.__file__).resolve().parents[1])] = "<checkout>"
    facts[str(Path.home())] = "<home>"
    for name, value in CHILD_ENV.items():
        if len(value) >= 8:  # short values ("1", "C.UTF-8") are common words, not facts
            facts[value] = f"<env {name}>"
    return tuple(sorted(((k, v) for k, v in facts.items() if len(k) > 1),
                        key=lambda kv: -len(kv[0])))


@dataclass
class _Work:
    """What the child's frames may make the teacher do in one transfer, and what they did.

    An honest child asks only for questions it has left (it checks before sending), reads
    a class's replay samples once and ends with one frame, so its transfer fits in:

    * ``rows_cap`` = ``max_questions`` rows sent in asks — answered, refused as over budget,
      as malformed data, or because the model's answers were not finite: each was decoded,
      validated and maybe evaluated by the teacher;
    * ``replay_rows_cap`` = n_classes × ``max_replay_per_class`` rows read from the replay
      buffer (each read runs the model), re-reads included;
    * ``frames_cap`` = one per question, one per replay row or empty read, 64 to spare
      (a zero-row ask or an empty replay read still costs a round trip).

    Past a cap the transfer ends: ``budget.exceeded`` for rows, ``sandbox.protocol`` for
    frames. What was used is in the run's :class:`SandboxReport` (``rows_sent``, ``replay_rows``).
    """

    rows_cap: int
    replay_rows_cap: int
    frames_cap: int
    rows: int = 0
    replay_rows: int = 0
    frames: int = 0

    @classmethod
    def of(cls, record: QuestionRecord) -> _Work:
        b = record.budget
        r = b.max_replay_per_class if record.teacher.replay is not None else 0
        return cls(rows_cap=b.max_questions, replay_rows_cap=record.n_classes * r,
                   frames_cap=b.max_questions + record.n_classes * (r + 1) + 64)

    def frame(self) -> None:
        self.frames += 1
        if self.frames > self.frames_cap:
            raise SandboxProtocolError(
                f"questioner sent more than {self.frames_cap} frames, more than its budget "
                "allows any transfer (one per question or replay row, 64 to spare)")

    def ask(self, m: int) -> None:
        self.rows += m
        if self.rows > self.rows_cap:
            raise BudgetExceeded(
                f"questioner sent {self.rows} question rows, more than max_questions="
                f"{self.rows_cap} allows (refused rows count too)")

    def replay(self, n: int) -> None:
        self.replay_rows += n
        if self.replay_rows > self.replay_rows_cap:
            raise BudgetExceeded(
                f"questioner read {self.replay_rows} replay rows, more than the "
                f"{self.replay_rows_cap} its budget allows (n_classes × max_replay_per_class; "
                "re-reads count too)")


def _keys(msg: dict[str, Any], keys: set[str]) -> None:
    if set(msg) != keys:
        raise SandboxProtocolError(f"{msg['t'][:32]!r} frame must have fields {sorted(keys)} "
                                   f"(got {sorted(map(str, msg))[:10]})")


def _array(obj: Any, field: str, **kw: Any) -> np.ndarray:
    try:
        return wire.unpack_array(obj, field, **kw)
    except (DecodeError, OversizeError) as exc:
        raise SandboxProtocolError(f"bad array from the child: {exc}") from None


class _CancelWatch:
    """SIGKILLs the questioner of ``child`` when ``cancel`` is set, until :meth:`end`.

    Only the signal is sent, from this thread: the run's own thread then sees the child die
    where it waits and tears it down as after any death (closing the child's descriptors
    here, under that thread, would break its wait). The lock makes :meth:`end` and the
    signal exclusive, so no signal reaches a descriptor the run has already closed.
    """

    def __init__(self, cancel: threading.Event, child: ChildProcess) -> None:
        self._cancel, self._child = cancel, child
        self._done = False
        self._lock = threading.Lock()
        threading.Thread(target=self._watch, daemon=True, name=f"owdl-cancel-{child.pid}").start()

    def _watch(self) -> None:
        while True:
            fired = self._cancel.wait(0.2)
            with self._lock:
                if self._done:
                    return
                if fired:
                    self._child.send_kill()  # the questioner itself (pidns), never its keeper
                    return

    def end(self) -> None:
        with self._lock:
            self._done = True


def _selection(obj: Any, record: QuestionRecord) -> dict[str, Any]:
    """The child's selection as arrays for ``record.build_reply`` (which judges it)."""
    if not isinstance(obj, dict) or len(obj) > 8:
        raise SelectionError("a selection must be a dict with keys 'history' and/or 'replay'")
    out: dict[str, Any] = {}
    cap = record.questions_used + (len(record.teacher.replay) if record.teacher.replay else 0) + 1
    for key, value in obj.items():
        try:
            out[key] = wire.unpack_array(value, f"selection[{key!r}]", dtypes=_SELECTION_DTYPES,
                                         finite=False, max_elements=max(cap, 1024))
        except (DecodeError, OversizeError) as exc:
            raise SelectionError(f"invalid selection: {exc}") from None
    return out
