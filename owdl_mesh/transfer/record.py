"""The teacher's authoritative record of one transfer, and the reply built from it.

Whatever runs the questioner (in-process or in the sandbox), every question goes through
:meth:`QuestionRecord.ask` on the host, which validates it, charges it against the budget
(``max_questions`` = T′, counted in rows), asks the teacher's localizer and keeps both.
The questioner's selection is then turned into a :class:`SampleSet` by
:meth:`QuestionRecord.build_reply`, from the record alone — a questioner cannot forge an
answer, relabel a sample, or exceed a per-class or byte cap.

The class a history sample stands for is the teacher's own top-1 answer to it; a replay
sample stands for its true class.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from owdl_mesh.errors import BudgetExceeded, DataError, KindUnavailable, SelectionError
from owdl_mesh.localizers.base import Localizer, ReplayBuffer, top1, validate_answers, validate_questions
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.samples import CODECS, SampleSet

__all__ = ["QuestionRecord", "TeacherModel"]


@dataclass(frozen=True)
class TeacherModel:
    """What a teacher lends to a transfer: its localizer and, optionally, a replay buffer."""

    localizer: Localizer
    replay: ReplayBuffer | None = None


class QuestionRecord:
    """Host-side record of questions, answers and replay reads for one transfer.

    Not thread-safe: one record per transfer, driven by one runner thread.
    ``model_time_s`` accumulates the time spent inside the localizer (excluded from the
    questioner's thinking time by the runners).
    """

    def __init__(self, teacher: TeacherModel, budget: Budget, codec: str = "plain") -> None:
        loc = teacher.localizer
        if budget.kind not in loc.kinds:
            raise KindUnavailable(f"teacher cannot answer kind {budget.kind!r} "
                                  f"(offers {', '.join(sorted(loc.kinds))})")
        self.teacher = teacher
        self.budget = budget
        self.codec = codec
        self.n_inputs = int(loc.n_inputs)
        self.n_classes = int(loc.n_classes)
        self.rank_depth = int(getattr(loc, "rank_depth", 10))
        self._x: list[np.ndarray] = []
        self._y: list[np.ndarray] = []
        self.questions_used = 0
        self.model_time_s = 0.0
        self._replay_read: dict[int, set[int]] = {}

    # -- what a questioner may do -------------------------------------------------------
    @property
    def questions_left(self) -> int:
        """Questions the budget still allows (``max_questions`` less those asked)."""
        return self.budget.max_questions - self.questions_used

    def ask(self, x: Any) -> np.ndarray:
        """Answer questions ``x`` (one row or ``(m, N)``); each row costs one question."""
        q = validate_questions(x, self.n_inputs, field_name="questions")
        m = q.shape[0]
        if m == 0:
            raise DataError("ask() needs at least one question row")
        if m > self.questions_left:
            raise BudgetExceeded(
                f"asking {m} question(s) would exceed max_questions={self.budget.max_questions} "
                f"({self.questions_used} used, {self.questions_left} left)")
        t0 = time.perf_counter()
        with np.errstate(all="ignore"):  # any localizer: no numpy warnings (host paths) on stderr
            y = self.teacher.localizer.answer(q, self.budget.kind)
        self.model_time_s += time.perf_counter() - t0
        y = validate_answers(y, self.budget.kind, m, self.n_classes, self.rank_depth)
        y.setflags(write=False)
        q.setflags(write=False)
        self._x.append(q)
        self._y.append(y)
        self.questions_used += m
        return y

    def replay(self, cls: Any, n: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Read up to ``n`` replay samples of class ``cls``: ``(ids, x, y)``.

        At most ``max_replay_per_class`` distinct entries per class may ever be read; ids are
        stable replay-buffer row indices, usable in the selection's ``"replay"`` list.
        """
        rb = self.teacher.replay
        if rb is None or self.budget.max_replay_per_class == 0:
            raise KindUnavailable("this teacher offers no replay samples (or none were granted)")
        if not _is_int(cls) or not _is_int(n) or n < 0:
            raise SelectionError(f"replay(cls, n) needs integer class and n >= 0 (got {cls!r}, {n!r})")
        cls, n = int(cls), int(n)
        if not 0 <= cls < self.n_classes:
            raise SelectionError(f"replay class must be in 0..{self.n_classes - 1} (got {cls})")
        cap = self.budget.max_replay_per_class
        ids = rb.ids_of_class(cls)[: min(n, cap)]
        self._replay_read.setdefault(cls, set()).update(int(i) for i in ids)
        x = rb.x[ids]
        t0 = time.perf_counter()
        with np.errstate(all="ignore"):
            y = self.teacher.localizer.answer(x, self.budget.kind) if len(ids) else \
                SampleSet.empty(self.budget.kind, self.n_inputs, self.n_classes, self.rank_depth).y
        self.model_time_s += time.perf_counter() - t0
        return ids.astype(np.int64), x, np.asarray(y)

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """All questions and answers so far, in order; row ``i`` has history id ``i``."""
        if not self._x:
            e = SampleSet.empty(self.budget.kind, self.n_inputs, self.n_classes, self.rank_depth)
            return e.x, e.y
        if len(self._x) > 1:  # compact lazily so repeated calls stay cheap
            self._x = [np.concatenate(self._x)]
            self._y = [np.concatenate(self._y)]
        return self._x[0], self._y[0]

    # -- the reply ----------------------------------------------------------------------
    def build_reply(self, selection: Any) -> SampleSet:
        """Turn a questioner's selection into the reply, enforcing every sample cap.

        ``selection`` is ``{"history": [ids], "replay": [ids]}`` (either key optional; ids
        ints or an int array). Raises :class:`SelectionError` for unknown, duplicate or
        unread ids, malformed selections, or more than T per class / ``max_total`` samples,
        and :class:`BudgetExceeded` when the encoded reply exceeds ``max_reply_bytes``.
        """
        if not isinstance(selection, dict) or not set(selection) <= {"history", "replay"}:
            keys = f" with keys {sorted(map(str, selection))}" if isinstance(selection, dict) else ""
            raise SelectionError("a selection must be a dict with keys 'history' and/or 'replay' "
                                 f"(got {type(selection).__name__}{keys})")
        hx, hy = self.history()
        h_ids = _ids(selection.get("history", []), "history", len(hx))
        parts_x = [hx[h_ids]]
        parts_y = [hy[h_ids]]
        parts_c = [top1(hy[h_ids], self.budget.kind) if len(h_ids) else np.zeros(0, np.int64)]
        parts_s = [np.zeros(len(h_ids), np.uint8)]
        r_raw = selection.get("replay", [])
        rb = self.teacher.replay
        if len(r_raw) if hasattr(r_raw, "__len__") else True:
            if rb is None:
                raise SelectionError("the selection names replay entries but this teacher has no replay buffer")
            r_ids = _ids(r_raw, "replay", len(rb))
            read = set().union(*self._replay_read.values()) if self._replay_read else set()
            unread = [int(i) for i in r_ids if int(i) not in read]
            if unread:
                raise SelectionError(f"replay ids {unread[:5]} were never read with replay()")
            rx = rb.x[r_ids]
            t0 = time.perf_counter()
            with np.errstate(all="ignore"):
                ry = self.teacher.localizer.answer(rx, self.budget.kind)
            self.model_time_s += time.perf_counter() - t0
            parts_x.append(rx)
            parts_y.append(np.asarray(ry))
            parts_c.append(rb.cls[r_ids].astype(np.int64))
            parts_s.append(np.ones(len(r_ids), np.uint8))
        cls = np.concatenate(parts_c)
        total = int(cls.size)
        if total > self.budget.max_total:
            raise SelectionError(f"selection has {total} samples, more than max_total={self.budget.max_total}")
        if total:
            u, c = np.unique(cls, return_counts=True)
            over = [(int(a), int(b)) for a, b in zip(u, c) if b > self.budget.max_per_class]
            if over:
                raise SelectionError(
                    f"selection has more than max_per_class={self.budget.max_per_class} samples for "
                    f"class(es) {', '.join(f'{a} ({b})' for a, b in over[:5])}")
        reply = SampleSet(np.concatenate(parts_x), np.concatenate(parts_y), cls,
                          np.concatenate(parts_s), self.budget.kind, self.n_classes)
        buf = reply.encode(self.codec)
        size = len(buf)
        if size > self.budget.max_reply_bytes:
            raise BudgetExceeded(f"reply of {size} bytes exceeds max_reply_bytes={self.budget.max_reply_bytes}")
        if not CODECS[self.codec].lossless:
            # a lossy codec changes what the student receives: hand over exactly what the
            # wire would carry, so in-process and sandboxed transfers learn what a mesh one does
            reply = SampleSet.decode(buf, n_inputs=self.n_inputs)
        return reply


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _ids(raw: Any, what: str, n: int) -> np.ndarray:
    try:
        a = np.asarray(raw)
    except Exception:
        raise SelectionError(f"selection[{what!r}] must be a list of integer ids") from None
    if a.size == 0:
        return np.zeros(0, np.int64)
    if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
        raise SelectionError(f"selection[{what!r}] must be a flat list of integer ids (got {a.dtype} {a.shape})")
    # judged (and printed) as sent: a uint64 id past int64 must not wrap into a valid one
    bad = a[(a < 0) | (a >= n)] if a.dtype.kind == "i" else a[a >= n]
    if bad.size:
        raise SelectionError(f"selection[{what!r}] has unknown ids {bad[:5].tolist()} (valid: 0..{n - 1})")
    a = a.astype(np.int64)
    if np.unique(a).size != a.size:
        raise SelectionError(f"selection[{what!r}] repeats ids")
    return a
