"""The questioner child: started by the host as ``python -I -S -B child.py CONFIG``.

Life of a child (one transfer, never reused)::

    child.py CONFIG                  CONFIG: JSON in argv (paths, limits; no secrets)
    ├── sys.path += CONFIG.paths     -S disabled site-packages; the host names the exact dirs
    ├── enter_pid_namespace()        fork: the questioner goes on as pid 1 of its own PID
    │                                namespace, the started process stays as its keeper
    ├── import numpy, math, msgpack, owdl_mesh.qkit, … (everything it will ever use)
    └── main(CONFIG)
        ├── warm_up()                    numpy's lazy parts, BLAS buffers, a pre-faulted heap
        ├── lock_down()                  rlimits, no_new_privs, uid, namespaces, seccomp
        ├── → ready {layers, notes, host_pid}
        ├── ← start {source, params, seed, budget, …}   (only now does foreign code arrive)
        ├── run_questioner(start)
        │   ├── exec(source) under ImportGuard; run(ChildTeacher, rng)
        │   │     ask()/replay() → frames to the host ← answers from the host's record
        │   └── → result {selection as id arrays}   or   → error {code, message}
        │                                                      (describe(): the traceback)
        └── wait_to_be_killed()          block on stdin (the child never exits on its own)

The pieces, along their seams: frame I/O (:func:`send`, :func:`recv`), the import guard
(:class:`ImportGuard`), the teacher handle (:class:`ChildTeacher`), error description
(:func:`describe`) and the run (:func:`run_questioner`).

After lockdown the only system calls that work are those of
:mod:`owdl_mesh.sandbox.seccomp`, so everything here after ``lock_down`` uses ``os.read``
on fd 0 and ``os.write`` on fds 1/2 directly, formats tracebacks without ``linecache``
(which would open files), and leaves with ``os._exit`` (interpreter shutdown would call
``close``). Everything it defines or imports is defined and imported at module load, before
``main`` runs, hence before lockdown.

Nothing the child sends is trusted: the host validates every frame, counts the budget
itself and builds the reply from its own record.
"""

from __future__ import annotations

import builtins
import json
import os
import sys

if __name__ == "__main__":
    # -I -S: numpy and owdl_mesh are reachable only through the directories the host names.
    for _path in json.loads(sys.argv[1])["paths"]:
        if _path not in sys.path:
            sys.path.append(_path)
    # Before numpy: the process the host started stays behind as the questioner's keeper,
    # a small interpreter, and the questioner imports numpy into pages of its own (a fork
    # after the imports cost ≈ 40 ms of copy-on-write faults per start).
    from owdl_mesh.sandbox import lockdown as _lockdown

    # (host pid, None), or (None, why not): main() reports it as the ``pidns`` layer
    _PID_NS = _lockdown.enter_pid_namespace(tuple(json.loads(sys.argv[1]).get("skip", ())))
else:
    _PID_NS = (None, "not entered")

# Everything the questioner or this runtime will ever import, imported now: after
# lockdown an import that has to open a file kills the child.
import math  # noqa: F401
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.fft
import numpy.linalg
import numpy.random

from owdl_mesh import errors, qkit, wire
from owdl_mesh.localizers.base import validate_questions
from owdl_mesh.sandbox import frames, lockdown
from owdl_mesh.transfer.budget import Budget

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["ChildTeacher", "ImportGuard", "describe", "main", "recv", "run_questioner", "send"]


# -- frame I/O (fd 0 from the host, fd 1 to it; raw os.read / os.write only) ---------------

def _read_exact(n: int) -> bytes:
    parts = []
    while n:
        chunk = os.read(0, min(n, 1 << 22))
        if not chunk:
            os._exit(3)  # host went away
        parts.append(chunk)
        n -= len(chunk)
    return b"".join(parts)


def _write_all(data: bytes) -> None:
    mv = memoryview(data)
    while mv:
        n = os.write(1, mv)
        mv = mv[n:]


def send(obj: dict[str, Any]) -> None:
    """Write one frame to the host."""
    _write_all(frames.encode(obj))


def recv() -> dict[str, Any]:
    """Read one frame from the host; a malformed one ends the child (exit status 4)."""
    n = frames.payload_length(_read_exact(frames.HEADER.size))
    if n > frames.MAX_CHILD_FRAME:
        os._exit(4)
    obj = wire.unpackb(_read_exact(n), max_bytes=frames.MAX_CHILD_FRAME, what="host frame")
    if not isinstance(obj, dict):
        os._exit(4)
    return obj


# -- the import guard ----------------------------------------------------------------------

class ImportGuard:
    """The questioner's ``__import__``: only the host's allow-list, and only what is loaded.

    A friendly early error only (the static check's twin); seccomp is the boundary.

    Parameters
    ----------
    allowed: the host's allow-list (``transfer.questioner.ALLOWED_IMPORTS``), limited here
        to the modules already in ``sys.modules``.
    """

    def __init__(self, allowed: Any) -> None:
        self.allowed = {n: sys.modules[n] for n in allowed if n in sys.modules}
        self._real_import = builtins.__import__

    def __call__(self, name: str, globals: Any = None, locals: Any = None, fromlist: Any = (),
                 level: int = 0) -> Any:
        """``__import__``'s contract for allowed, already loaded modules (absolute imports
        only; ``from owdl_mesh import X`` when every X is allowed).

        Raises
        ------
        ImportError
            Anything else, naming the allow-list: relative imports, modules not allowed, and
            allowed ones not loaded before lockdown (loading one would open files).
        """
        ok = level == 0 and (
            name in self.allowed
            # numpy submodules that are already loaded (loading one would open files)
            or (name.startswith("numpy.") and name in sys.modules)
            or (name == "owdl_mesh" and fromlist
                and all(f"owdl_mesh.{f}" in self.allowed for f in fromlist)))
        if ok:
            return self._real_import(name, globals, locals, fromlist, level)
        raise ImportError(f"import of {name!r} is not allowed in a questioner "
                          f"(allowed: {', '.join(sorted(self.allowed))})")


# -- the teacher handle --------------------------------------------------------------------

class ChildTeacher(qkit.TeacherBase):
    """:class:`owdl_mesh.qkit.Teacher` in the sandbox, built from the host's ``start`` frame.

    ``ask``/``replay`` are frames to the host, whose record answers (and counts the budget
    again); the history is the child's own copy of what it asked and was answered.
    """

    def __init__(self, start: dict[str, Any]) -> None:
        super().__init__(Budget.from_dict(start["budget"]), n_inputs=start["n_inputs"],
                         n_classes=start["n_classes"], rank_depth=start["rank_depth"],
                         k=start["k"], params=start["params"])
        self._questions_left = int(start["questions_left"])
        self._x: list[np.ndarray] = []
        self._y: list[np.ndarray] = []

    def _call(self, obj: dict[str, Any]) -> dict[str, Any]:
        send(obj)
        reply = recv()
        if reply.get("t") == "refused":
            raise errors.error_for_code(str(reply.get("code")), str(reply.get("message")))
        return reply

    def ask(self, x: ArrayLike) -> np.ndarray:
        """:meth:`owdl_mesh.qkit.Teacher.ask` as an ``ask`` frame to the host, whose record
        answers and counts the budget again; the rows and answers join :meth:`history`.

        Raises
        ------
        DataError
            ``x`` is malformed or has no rows (checked here, nothing sent).
        BudgetExceeded
            The rows would exceed what is left (checked here, and by the host).
        OwdlError
            The host's refusal, rebuilt from its code (:func:`~owdl_mesh.errors.error_for_code`).
        """
        q = validate_questions(x, self.n_inputs, field_name="questions")
        m = q.shape[0]
        if m == 0:
            raise errors.DataError("ask() needs at least one question row")
        left = self._questions_left
        if m > left:  # the host refuses too; this keeps the frame small
            used = self.budget.max_questions - left
            raise errors.BudgetExceeded(
                f"asking {m} question(s) would exceed max_questions={self.budget.max_questions} "
                f"({used} used, {left} left)")
        reply = self._call({"t": "ask", "x": wire.pack_array(q)})
        y = wire.unpack_array(reply["y"], "answers", ndim=None)
        self._questions_left = int(reply["left"])
        q.setflags(write=False)
        self._x.append(q)
        self._y.append(y)
        return y

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`owdl_mesh.qkit.Teacher.history` from the child's own copy (no frame):
        every ``ask`` so far concatenated, empty arrays of the granted kind before any."""
        if not self._x:
            return np.zeros((0, self.n_inputs), np.float32), qkit.empty_answers(self)
        if len(self._x) > 1:
            self._x = [np.concatenate(self._x)]
            self._y = [np.concatenate(self._y)]
        return self._x[0], self._y[0]

    def replay(self, cls: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`owdl_mesh.qkit.Teacher.replay` as a ``replay`` frame to the host, which
        enforces ``max_replay_per_class``.

        Raises
        ------
        SelectionError
            ``cls`` or ``n`` is not an integer (bools refused), or ``n < 0``.
        OwdlError
            The host's refusal (e.g. ``KindUnavailable`` without replay), rebuilt from its code.
        """
        if not isinstance(cls, (int, np.integer)) or not isinstance(n, (int, np.integer)) \
                or isinstance(cls, bool) or isinstance(n, bool) or n < 0:
            raise errors.SelectionError(
                f"replay(cls, n) needs integer class and n >= 0 (got {cls!r}, {n!r})")
        reply = self._call({"t": "replay", "cls": int(cls), "n": int(n)})
        return (wire.unpack_array(reply["ids"], "replay.ids"),
                wire.unpack_array(reply["x"], "replay.x"),
                wire.unpack_array(reply["y"], "replay.y"))

    @property
    def questions_left(self) -> int:
        """Questions left as the host last reported (settable: see the setter's comment)."""
        return self._questions_left

    @questions_left.setter
    def questions_left(self, value: int) -> None:
        # Settable on purpose: a questioner that raises its own count only skips
        # the early check above; the host counts for itself (tests/attacks: tamper-handle).
        self._questions_left = value


# -- error description ---------------------------------------------------------------------

def describe(exc: BaseException, source: str, origin: str, name: str) -> str:
    """``questioner NAME raised TYPE: MESSAGE`` plus the questioner's own traceback lines.

    No linecache: it would open source files. The lines come from ``source``; only frames
    of ``origin`` (the questioner's file name) are shown, the last 8 of them.
    """
    lines = source.splitlines()
    where = []
    tb = exc.__traceback__
    while tb is not None:
        co = tb.tb_frame.f_code
        if co.co_filename == origin:
            ln = tb.tb_lineno
            text = lines[ln - 1].strip() if 0 < ln <= len(lines) else ""
            where.append(f"  {origin}:{ln} in {co.co_name}: {text}")
        tb = tb.tb_next
    try:
        msg = str(exc)
    except Exception:
        msg = "<unprintable>"
    head = f"questioner {name!r} raised {type(exc).__name__}: {msg}"[:4000]
    return head + ("\n" + "\n".join(where[-8:]) if where else "")


# -- the run -------------------------------------------------------------------------------

def _call_questioner(start: dict[str, Any], teacher: ChildTeacher) -> Any:
    """Run (``exec``) the questioner's source under the import guard and return ``run(teacher, rng)``.

    Its namespace and rng die with this frame, before the selection is encoded.
    """
    builtins_ns = dict(vars(builtins))
    builtins_ns["__import__"] = ImportGuard(start.get("allowed", ()))
    namespace: dict[str, Any] = {"__name__": f"questioner_{start['name']}", "__builtins__": builtins_ns}
    # Running the questioner is this process's purpose: it is locked down by now (seccomp,
    # rlimits, no fds but its pipes), the import guard is a courtesy on top.
    exec(compile(start["source"], start["origin"], "exec"), namespace)  # noqa: S102
    rng = np.random.default_rng(int(start["seed"]))
    return namespace["run"](teacher, rng)


def _result_frame(selection: Any, frame_cap: int) -> bytes:
    """The ``result`` frame of a selection, or SelectionError for what the host would refuse."""
    if not isinstance(selection, dict):
        raise errors.SelectionError("a selection must be a dict with keys 'history' "
                                    f"and/or 'replay' (got {type(selection).__name__})")
    packed = {}
    for key, value in selection.items():
        if not isinstance(key, str):
            raise errors.SelectionError(f"selection keys must be strings (got {key!r})")
        try:
            packed[key] = wire.pack_array(np.asarray(value))
        except Exception:
            raise errors.SelectionError(
                f"selection[{key!r}] must be a list of integer ids") from None
    del selection  # the lists may be large; the packed arrays are all that is sent
    frame = frames.encode({"t": "result", "selection": packed})
    if len(frame) > frame_cap:
        # the host would refuse the frame (sandbox.protocol); say what is wrong
        raise errors.SelectionError(
            f"selection of {sum(len(v['data']) for v in packed.values())} bytes of ids "
            "is larger than any valid selection")
    return frame


def run_questioner(start: dict[str, Any]) -> None:
    """Run the program of the host's ``start`` frame; send its ``result`` or ``error`` frame.

    Error codes: the questioner's own :class:`~owdl_mesh.errors.OwdlError` code (refusals
    of the host included), ``sandbox.memory`` for a MemoryError, ``questioner.selection``
    for a selection the host would refuse, ``questioner.crashed`` for anything else.
    """
    name: str = start["name"]
    teacher = ChildTeacher(start)
    memory_mb = teacher.budget.memory_mb  # read now: the questioner may rebind teacher.budget
    outcome: tuple[str, str] | None = None
    try:
        frame = _result_frame(_call_questioner(start, teacher),
                              int(start.get("frame_cap", frames.MAX_CHILD_FRAME)))
        _write_all(frame)
    except MemoryError:
        # reported after the handler: the traceback pins the questioner's frames (and the
        # memory they hold) until the except block ends
        outcome = ("sandbox.memory", f"questioner {name!r} ran out of memory "
                   f"(memory_mb={memory_mb})")
    except errors.OwdlError as exc:
        outcome = (exc.code, str(exc))
    except BaseException as exc:  # the questioner's own bug (or hostility)
        outcome = ("questioner.crashed", describe(exc, start["source"], start["origin"], name))
    if outcome is not None:
        code, message = outcome
        send({"t": "error", "code": code, "message": message[:4000]})


# -- the life of the child -----------------------------------------------------------------

def warm_up(prefault_mb: int) -> None:
    """Make numpy's lazy parts happen now, not after lockdown, and pre-fault a heap.

    OpenBLAS maps a buffer on first use and ``np.unique`` imports ``numpy.ma``; freed heap
    memory stays mapped (GLIBC_TUNABLES from the host), so a transfer's first arrays do not
    pay for page faults.
    """
    _a = np.arange(16.0).reshape(4, 4) + np.eye(4)
    np.linalg.inv(_a @ _a.T)
    np.linalg.svd(_a)
    np.fft.fft(_a)
    np.einsum("ij,jk->ik", _a, _a)
    _r = np.random.default_rng(0).random(64)
    np.unique(_r.argsort()), np.median(_r), np.percentile(_r, 5), np.histogram(_r)
    np.polyfit(_r[:8], _r[8:16], 1), repr(_a), str(np.float32(1.5))
    del _a, _r
    _heap = np.ones(int(prefault_mb) * 131072)
    del _heap


def wait_to_be_killed() -> None:
    """Block on stdin until the host kills the child: exiting would run interpreter
    shutdown (close(), file access)."""
    while True:
        os.read(0, 1 << 16) or os._exit(0)


def main(cfg: dict[str, Any]) -> None:
    """One child's life after its imports: warm up, lock down, run one questioner, wait."""
    skip = tuple(cfg.get("skip", ()))
    host_pid, pidns = _PID_NS
    warm_up(int(cfg.get("prefault_mb", 0)))
    # print() in a questioner goes to the bounded stderr capture, never into the frames.
    sys.stdout = sys.stderr
    layers, notes = lockdown.lock_down(memory_mb=int(cfg["memory_mb"]), cpu_s=int(cfg["cpu_s"]),
                                       skip=skip, trap_fd=cfg.get("trap_fd"), pidns=pidns)
    send({"t": "ready", "layers": layers, "notes": notes, "pid": os.getpid(), "host_pid": host_pid})
    start = recv()
    if start.get("t") != "start":
        os._exit(5)
    if "seccomp" not in layers and not cfg.get("allow_unconfined", False):
        os._exit(6)  # second lock: the host refuses too; never run foreign code unconfined
    run_questioner(start)
    wait_to_be_killed()


if __name__ == "__main__":
    try:
        main(json.loads(sys.argv[1]))
    except BaseException:  # never let the default excepthook open source files
        os._exit(9)
