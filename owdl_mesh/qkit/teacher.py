"""The teacher a questioner talks to (:class:`Teacher`), and asking it in batches.

Part of :mod:`owdl_mesh.qkit`; import the names from there.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # for annotations only: neither is loaded into the sandbox through qkit
    from numpy.typing import ArrayLike

    from owdl_mesh.transfer.budget import Budget

__all__ = ["Teacher", "TeacherBase", "empty_answers", "ask_in_batches"]


@runtime_checkable
class Teacher(Protocol):
    """The ``teacher`` handle of ``run(teacher, rng)``: what a questioner sees of the teacher.

    The one definition of the handle. Two implementations, which behave the same for the
    same seed: :class:`owdl_mesh.transfer.runner.TeacherHandle` (in-process, trusted code)
    and :class:`owdl_mesh.sandbox.child.ChildTeacher` (in the sandbox; every ``ask`` and
    ``replay`` is a frame to the host). Both build on :class:`TeacherBase`. The teacher
    enforces every cap on its own record, whatever the handle reports.

    ==============================  ==========================================================
    ``teacher.ask(x)``              answers for ``x`` (one row ``(N,)`` or ``(m, N)``,
                                    float32); each row costs one of ``budget.max_questions``;
                                    past it ``BudgetExceeded``
    ``teacher.history()``           ``(X, Y)``: every question asked so far and its answer,
                                    in order; row ``i`` has history id ``i``
    ``teacher.replay(cls, n)``      ``(ids, x, y)``: real training samples of class ``cls``,
                                    if the teacher offers replay (at most
                                    ``budget.max_replay_per_class`` per class)
    ``teacher.budget``              the granted :class:`~owdl_mesh.transfer.budget.Budget`
                                    (``max_questions``, ``max_per_class``, ``max_total``, …)
    ``teacher.kind``                the granted answer kind: ``probs`` (float32 ``(m, C)``),
                                    ``ranks`` (int32 ``(m, r)``), ``label`` (int32 ``(m,)``)
    ``teacher.questions_left``      questions still allowed
    ``teacher.n_inputs``            N, the question width (100)
    ``teacher.n_classes``           C, the number of place classes (100)
    ``teacher.rank_depth``          r, the length of a ``ranks`` answer
    ``teacher.k``                   k of the k-hot RRF inputs the teacher was trained on
    ``teacher.params``              the questioner's parameters (defaults from ``PARAMS``,
                                    overridden by the student)
    ==============================  ==========================================================

    Annotate a questioner with it for an editor's help (``def run(teacher: qkit.Teacher,
    rng: np.random.Generator) -> dict``); ``isinstance(obj, qkit.Teacher)`` checks that the
    members are present.
    """

    @abstractmethod
    def ask(self, x: ArrayLike) -> np.ndarray:
        """Answers of the granted kind for questions ``x``.

        Parameters
        ----------
        x : array_like, ``(N,)`` or ``(m, N)``
            Questions, finite numbers (sent as float32); ``m >= 1``.

        Returns
        -------
        ndarray, read-only
            ``probs`` float32 ``(m, C)``, ``ranks`` int32 ``(m, r)`` or ``label`` int32 ``(m,)``.

        Raises
        ------
        BudgetExceeded
            If the ``m`` rows would exceed ``budget.max_questions`` (nothing is asked).
        DataError
            For a malformed ``x`` (wrong width, NaN, no rows).
        """

    @abstractmethod
    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Y)``: every question asked so far, float32 ``(n, N)``, and its answer
        (as :meth:`ask` returned it, ``(n, …)``); row ``i`` has history id ``i``."""

    @abstractmethod
    def replay(self, cls: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Up to ``n`` of the teacher's real training samples of class ``cls``.

        Returns ``(ids, x, y)``: int64 ``(n',)`` replay ids (for the selection's
        ``"replay"`` list), float32 ``(n', N)`` views, and the teacher's answers ``(n', …)``.
        At most ``budget.max_replay_per_class`` distinct samples of a class are ever read;
        ``KindUnavailable`` where the teacher offers no replay.
        """

    @property
    @abstractmethod
    def budget(self) -> Budget:
        """The granted budget."""

    @property
    @abstractmethod
    def kind(self) -> str:
        """The granted answer kind: ``"probs"``, ``"ranks"`` or ``"label"``."""

    @property
    @abstractmethod
    def questions_left(self) -> int:
        """Questions still allowed (``budget.max_questions`` minus the rows asked)."""

    @property
    @abstractmethod
    def n_inputs(self) -> int:
        """N, the width of a question."""

    @property
    @abstractmethod
    def n_classes(self) -> int:
        """C, the size of the class space."""

    @property
    @abstractmethod
    def rank_depth(self) -> int:
        """r, the length of a ``ranks`` answer."""

    @property
    @abstractmethod
    def k(self) -> int:
        """The k of the k-hot RRF inputs the teacher was trained on."""

    @property
    @abstractmethod
    def params(self) -> dict[str, Any]:
        """The questioner's parameters: the defaults of its ``PARAMS``, as the student set
        them (scalars; a copy the questioner may change)."""


class TeacherBase(Teacher):
    """What both implementations of :class:`Teacher` hold the same way: the facts of the
    transfer, fixed when it starts (the granted budget and kind, N, C, r, k, the params).

    For the runtimes that implement the handle, not for questioners (not in ``__all__``).
    Subclasses add ``ask``, ``history``, ``replay`` and ``questions_left``.
    """

    def __init__(self, budget: Budget, *, n_inputs: int, n_classes: int, rank_depth: int,
                 k: int, params: dict[str, Any]) -> None:
        self._budget = budget
        self._n_inputs = int(n_inputs)
        self._n_classes = int(n_classes)
        self._rank_depth = int(rank_depth)
        self._k = int(k)
        self._params = dict(params)

    @property
    def budget(self) -> Budget:
        """The granted budget (the request clamped to the teacher's caps), fixed at the start."""
        return self._budget

    @property
    def kind(self) -> str:
        """The granted answer kind, the budget's: ``"probs"``, ``"ranks"`` or ``"label"``."""
        return self._budget.kind

    @property
    def n_inputs(self) -> int:
        """N, the width of a question, fixed for the transfer."""
        return self._n_inputs

    @property
    def n_classes(self) -> int:
        """C, the size of the class space, fixed for the transfer."""
        return self._n_classes

    @property
    def rank_depth(self) -> int:
        """r, the length of a ``ranks`` answer, fixed for the transfer."""
        return self._rank_depth

    @property
    def k(self) -> int:
        """The k of the k-hot RRF inputs, fixed for the transfer."""
        return self._k

    @property
    def params(self) -> dict[str, Any]:
        """The questioner's parameters, this handle's own copy (taken at the start), so a
        questioner changing it changes nothing outside the transfer."""
        return self._params


def empty_answers(teacher: Teacher) -> np.ndarray:
    """No answers, in the shape and dtype of the teacher's answer kind.

    Parameters
    ----------
    teacher : Teacher

    Returns
    -------
    ndarray
        ``probs``: float32 ``(0, C)``; ``ranks``: int32 ``(0, r)``; ``label``: int32 ``(0,)``.
    """
    kind = teacher.kind
    if kind == "probs":
        return np.zeros((0, teacher.n_classes), np.float32)
    if kind == "ranks":
        return np.zeros((0, teacher.rank_depth), np.int32)
    return np.zeros(0, np.int32)


def ask_in_batches(teacher: Teacher, questions: ArrayLike | Callable[[int], ArrayLike], *,
                   n: int | None = None, batch: int = 4096) -> np.ndarray:
    """Ask many questions, ``batch`` rows per ``teacher.ask``; all the answers, in order.

    One ``ask`` of a million rows would be one huge frame to the sandbox's host, and one
    ask per row a round trip each; this is the loop in between. With a callable, the
    questions are made batch by batch, so a questioner that draws them from its ``rng``
    draws exactly what the loop ``for start in range(0, n, batch): ask(make(size))`` would.

    Parameters
    ----------
    teacher : Teacher
    questions : array_like ``(m, N)``, or callable ``make(size) -> (size, N)``
        An array: every row is asked, in order (rows past the budget are refused by the
        teacher with ``BudgetExceeded``); the rows are copied first, so the array may change
        afterwards. A callable: called once per batch with the batch's number of rows,
        until ``n`` questions have been asked.
    n : int, optional
        For a callable only: how many questions to ask. ``None`` or 0 = all of
        ``teacher.questions_left``; more than ``questions_left`` = ``questions_left``.
    batch : int
        Rows per ``ask`` (values below 1 count as 1).

    Returns
    -------
    ndarray
        The answers, a new array: float32 ``(m, C)`` for ``probs``, int32 ``(m, r)`` for
        ``ranks``, int32 ``(m,)`` for ``label``; :func:`empty_answers` when nothing was
        asked. Row ``i`` is history row ``h + i``, ``h`` the length of
        ``teacher.history()`` before the call.

    Raises
    ------
    ValueError
        If ``n < 0``, or ``n`` is given with an array.
    """
    step = max(1, int(batch))
    answers: list[np.ndarray] = []
    if callable(questions):
        if n is not None and n < 0:
            raise ValueError(f"`n` must be >= 0 (got {n})")
        left = teacher.questions_left
        total = min(int(n), left) if n else left
        for start in range(0, total, step):
            answers.append(teacher.ask(questions(min(step, total - start))))
    else:
        if n is not None:
            raise ValueError("`n` is for a callable `questions`; slice an array instead "
                             f"(got n={n!r} with an array)")
        x = np.array(questions)  # our own copy: the in-process teacher keeps what it is given
        if x.ndim == 1:
            x = x[None, :]
        x.setflags(write=False)
        for start in range(0, x.shape[0], step):
            answers.append(teacher.ask(x[start:start + step]))
    return np.concatenate(answers) if answers else empty_answers(teacher)
