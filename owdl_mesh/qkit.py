"""A small, pure helper kit for questioner programs (numpy only).

The one project module a questioner may import besides ``numpy`` and ``math``. It is
loaded inside the sandbox before lockdown, so it must stay free of I/O and side effects,
and import nothing but the standard library and numpy.

Shapes: ``n`` rows (questions or answers), ``N`` the question width
(``teacher.n_inputs``), ``C`` the class space (``teacher.n_classes``), ``k`` the ranks of a
k-hot question (``teacher.k``), ``r`` the length of a ``ranks`` answer.

================================  ===========================================================
the teacher                       :class:`Teacher` (the handle ``run(teacher, rng)`` gets)
asking                            :func:`ask_in_batches`, :func:`empty_answers`
questions                         :func:`random_rr`, :func:`khot_from_ranking`,
                                  :func:`question_rankings`, :func:`local_moves`,
                                  :func:`promote`, :func:`lookalike_rankings`,
                                  :func:`decode_view_prior`, :data:`DEFAULT_RANK_PRIOR`
reading answers                   :func:`top1`, :func:`entropy`, :func:`consistency`
choosing what to keep             :func:`best_per_class`, :func:`diverse_best_per_class`,
                                  :func:`balanced_take`, :func:`rank_in_class`,
                                  :func:`round_robin`
================================  ===========================================================

The helpers take arrays (:func:`ask_in_batches` and :func:`empty_answers` a teacher) and
return new arrays; none keep state, and every random choice is drawn from the ``rng``
passed in, so a questioner stays reproducible for its seed.

Stability
---------
The names in ``__all__`` are the stable API for questioner authors: their names,
parameters, shapes and, for a given ``rng`` state, their results (the built-in
questioners' replies depend on them byte for byte). A change to any of them is a breaking
change of the questioner contract (docs/questioners.md); new names may be added. Anything
else here (names starting with ``_``, :class:`TeacherBase`, which is for the runtimes that
implement :class:`Teacher`) may change without notice.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from owdl_mesh.perception.rrf import khot_from_ranking as _khot_from_ranking
from owdl_mesh.perception.rrf import random_rr as _random_rr
from owdl_mesh.spec import RRF_K

if TYPE_CHECKING:  # for annotations only: neither is loaded into the sandbox through qkit
    from numpy.typing import ArrayLike

    from owdl_mesh.transfer.budget import Budget

__all__ = [
    # the teacher, and asking it
    "Teacher", "ask_in_batches", "empty_answers",
    # questions
    "random_rr", "khot_from_ranking", "question_rankings", "local_moves", "promote",
    "lookalike_rankings", "decode_view_prior", "DEFAULT_RANK_PRIOR",
    # reading answers
    "top1", "entropy", "consistency",
    # choosing what to keep
    "best_per_class", "diverse_best_per_class", "balanced_take", "rank_in_class", "round_robin",
]


# -- the teacher a questioner talks to ------------------------------------------------------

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
        """k of the k-hot RRF inputs the teacher was trained on."""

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
        return self._budget

    @property
    def kind(self) -> str:
        return self._budget.kind

    @property
    def n_inputs(self) -> int:
        return self._n_inputs

    @property
    def n_classes(self) -> int:
        return self._n_classes

    @property
    def rank_depth(self) -> int:
        return self._rank_depth

    @property
    def k(self) -> int:
        return self._k

    @property
    def params(self) -> dict[str, Any]:
        return self._params


# -- asking ---------------------------------------------------------------------------------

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


# -- questions ------------------------------------------------------------------------------

def random_rr(rng: np.random.Generator, n: int, n_classes: int = 100, k: int = RRF_K) -> np.ndarray:
    """Random k-hot reciprocal-rank questions: ``k`` distinct ids in random order.

    Row ``j`` is the k-hot RRF of a uniformly random ranking: ``x[j, c] = 1/p`` for the id
    ``c`` at position ``p = 1..k``, 0 elsewhere (the paper's ``rr`` questions).

    Parameters
    ----------
    rng : numpy.random.Generator
    n : int
        Questions to make (``>= 0``).
    n_classes : int
        N, the question width (``teacher.n_inputs``).
    k : int
        Ids ranked per question (``teacher.k``), ``1 <= k <= N``.

    Returns
    -------
    ndarray
        float32 ``(n, N)``.
    """
    return _random_rr(rng, n, n_classes, k)


def khot_from_ranking(ranking: ArrayLike, n_classes: int) -> np.ndarray:
    """k-hot RRF questions from rankings: ``x[j, ranking[j, p]] = 1/(p+1)``, 0 elsewhere.

    Parameters
    ----------
    ranking : array_like of int, ``(n, k)`` or ``(k,)``
        Distinct ids in ``0..N-1`` per row, best first.
    n_classes : int
        N, the question width (``teacher.n_inputs``).

    Returns
    -------
    ndarray
        float32 ``(n, N)`` (one row for a 1-D ranking).

    Raises
    ------
    ValueError
        For ids outside ``0..N-1`` or ``k > N``.
    """
    return _khot_from_ranking(ranking, n_classes)


# -- reading answers, choosing rows ---------------------------------------------------------

def entropy(p: np.ndarray) -> np.ndarray:
    """Shannon entropy ``E(x) = -Σ_c P(c|x) log P(c|x)`` of each row, in nats.

    Parameters
    ----------
    p : array_like, ``(n, C)``
        Probability rows (``probs`` answers); values are clipped to ``[1e-12, 1]``.

    Returns
    -------
    ndarray
        float64 ``(n,)``; 0 for a one-hot row, ``log C`` for a uniform one.
    """
    q = np.clip(np.asarray(p, dtype=np.float64), 1e-12, 1.0)
    e: np.ndarray = -(q * np.log(q)).sum(axis=1)
    return e


def top1(y: np.ndarray, kind: str) -> np.ndarray:
    """The top-1 class of each answer, for any answer kind.

    Parameters
    ----------
    y : array_like
        Answers as ``teacher.ask`` gives them: ``probs`` ``(n, C)``, ``ranks`` ``(n, r)``
        or ``label`` ``(n,)``.
    kind : str
        ``"probs"`` (argmax; ties: the lower class), ``"ranks"`` (the first column) or
        ``"label"``.

    Returns
    -------
    ndarray
        int64 ``(n,)`` class ids.
    """
    a = np.asarray(y)
    if kind == "probs":
        best: np.ndarray = np.argmax(a, axis=1).astype(np.int64)
        return best
    if kind == "ranks":
        return a[:, 0].astype(np.int64)
    return a.astype(np.int64).reshape(-1)


def best_per_class(classes: np.ndarray, score: np.ndarray, per_class: int,
                   lowest: bool = True) -> np.ndarray:
    """Ids of the ``per_class`` best-scoring rows of each class.

    Parameters
    ----------
    classes : array_like of int, ``(n,)``
        The class of each row (e.g. :func:`top1` of the answers).
    score : array_like, ``(n,)``
        The score of each row.
    per_class : int
        Rows kept per class (T, ``budget.max_per_class``).
    lowest : bool
        True: the lowest scores are best (entropy); False: the highest.

    Returns
    -------
    ndarray
        int64 ``(m,)`` row ids, sorted; at most ``per_class`` of each class. Ties keep row
        order.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    order = np.lexsort((np.arange(s.size), s if lowest else -s, classes))
    cls_sorted = classes[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cls_sorted)) + 1]
    rank_in_class = np.arange(order.size) - np.repeat(starts, np.diff(np.r_[starts, order.size]))
    return np.sort(order[rank_in_class < per_class])


def balanced_take(classes: np.ndarray, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``per_class`` random row ids of each class present in ``classes``.

    Parameters
    ----------
    classes : array_like of int, ``(n,)``
        The class of each row.
    per_class : int
        Rows drawn per class, without replacement (all of a class that has fewer).
    rng : numpy.random.Generator
        Draws the rows, class by class in increasing class order.

    Returns
    -------
    ndarray
        int64 ``(m,)`` row ids, sorted (empty for empty ``classes``).
    """
    classes = np.asarray(classes)
    out = []
    for c in np.unique(classes):
        idx = np.flatnonzero(classes == c)
        out.append(rng.choice(idx, size=min(per_class, idx.size), replace=False))
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


# -- local moves in k-hot space (used by the confidence and adaptive questioners) -----------

def question_rankings(x: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` highest-weighted input ids of each question, best first.

    For a k-hot RRF question this is exactly the ranking it was built from
    (``khot_from_ranking(question_rankings(x, k), N) == x``).

    Parameters
    ----------
    x : array_like, ``(n, N)``
        Questions.
    k : int
        Ids per ranking (``teacher.k``).

    Returns
    -------
    ndarray
        int64 ``(n, k)``. Ties: the lower id first.
    """
    a = np.asarray(x, dtype=np.float32)
    return np.argsort(-a, axis=1, kind="stable")[:, :k].astype(np.int64)


def _fresh_ids(rng: np.random.Generator, rankings: np.ndarray, n_inputs: int) -> np.ndarray:
    """One random input id per row that the row's ranking does not contain, ``(n,)``."""
    n: int = rankings.shape[0]
    out = rng.integers(0, n_inputs, size=n)
    bad = (rankings == out[:, None]).any(axis=1)
    while bad.any():  # a k-of-N ranking leaves N-k free ids, so this ends fast for k << N
        out[bad] = rng.integers(0, n_inputs, size=int(bad.sum()))
        bad = (rankings == out[:, None]).any(axis=1)
    return out


def local_moves(rng: np.random.Generator, rankings: np.ndarray, n_inputs: int,
                swap_prob: float = 0.5, tail_from: float = 0.5) -> np.ndarray:
    """One random local move per ranking: a neighbour of each k-hot question.

    With probability ``swap_prob`` two adjacent ranks swap places (positions ``i, i+1``,
    ``i`` uniform); otherwise the id at a tail position (uniform in
    ``[floor(tail_from·k), k)``) is replaced by an id the ranking does not hold. The head of
    a question carries most of its weight (``1/rank``), so both moves change it a little.

    Parameters
    ----------
    rng : numpy.random.Generator
    rankings : array_like of int, ``(n, k)``
        Distinct input ids per row (``k >= 1``), e.g. :func:`question_rankings`.
    n_inputs : int
        N, the question width (``N > k`` for substitutions; with ``N <= k`` every move is
        a swap).
    swap_prob : float
        Probability of a swap rather than a substitution (swaps need ``k > 1``).
    tail_from : float
        Substitutions replace a position in ``[floor(tail_from·k), k)``.

    Returns
    -------
    ndarray
        int64 ``(n, k)``, a new array; rows keep distinct ids.
    """
    r = np.array(rankings, dtype=np.int64, copy=True)
    n: int
    k: int
    n, k = r.shape
    if n == 0:
        return r
    rows = np.arange(n)
    # (np.less, not <: numpy 2.4's stubs type ``array < float`` as bool | ndarray)
    swap = np.less(rng.random(n), swap_prob) if k > 1 else np.zeros(n, bool)
    if n_inputs <= k:
        swap[:] = k > 1
    if swap.any():
        i = rng.integers(0, k - 1, size=int(swap.sum()))
        sr = rows[swap]
        a, b = r[sr, i].copy(), r[sr, i + 1].copy()
        r[sr, i], r[sr, i + 1] = b, a
    sub = np.logical_not(swap)
    if sub.any():
        lo = min(int(tail_from * k), k - 1)
        pos = rng.integers(lo, k, size=int(sub.sum()))
        sr = rows[sub]
        r[sr, pos] = _fresh_ids(rng, r[sr], n_inputs)
    return r


def promote(rankings: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Put ``ids[j]`` at rank 1 of ``rankings[j]``, the others shifted down one place.

    An id already in the ranking moves up to the front (the ids behind it keep their
    order); a new id pushes the last one out.

    Parameters
    ----------
    rankings : array_like of int, ``(n, k)``
        Distinct ids per row.
    ids : array_like of int, ``(n,)``
        The id to put first in each row.

    Returns
    -------
    ndarray
        int64 ``(n, k)``, a new array.
    """
    r = np.asarray(rankings, dtype=np.int64)
    t = np.asarray(ids, dtype=np.int64).reshape(-1)
    n, k = r.shape
    out = np.empty_like(r)
    out[:, 0] = t
    keep = r != t[:, None]
    # drop the promoted id where present, else the last one, then keep the order of the rest
    absent = keep.all(axis=1)
    keep[absent, k - 1] = False
    out[:, 1:] = r[keep].reshape(n, k - 1)
    return out


def diverse_best_per_class(classes: np.ndarray, score: np.ndarray, rankings: np.ndarray,
                           per_class: int, max_shared: int, lowest: bool = True) -> np.ndarray:
    """Like :func:`best_per_class`, but near-duplicate questions do not fill a class.

    Walking each class from its best score, a row is skipped while it shares more than
    ``max_shared`` of the first ``m`` ranked ids (as a set; ``m`` = the width of
    ``rankings``) with a row already taken; skipped rows fill the class afterwards if it is
    still short. ``max_shared >= m`` gives exactly :func:`best_per_class`.

    Parameters
    ----------
    classes, score : array_like, ``(n,)``
        The class (int) and the score of each row, as in :func:`best_per_class`.
    rankings : array_like of int, ``(n, m)``
        Each row's question as a ranking (:func:`question_rankings`).
    per_class : int
        Rows kept per class (T).
    max_shared : int
        Ids a kept row may share with another kept row of its class while others remain.
    lowest : bool
        As in :func:`best_per_class`.

    Returns
    -------
    ndarray
        int64 ``(m,)`` row ids, sorted; at most ``per_class`` of each class.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    r = np.asarray(rankings)
    order = np.lexsort((np.arange(s.size), s if lowest else -s, classes))
    out: list[int] = []
    start = 0
    while start < order.size:
        c = classes[order[start]]
        stop = start
        while stop < order.size and classes[order[stop]] == c:
            stop += 1
        taken: list[int] = []
        skipped: list[int] = []
        for i in order[start:stop]:
            if len(taken) >= per_class:
                break
            row = set(r[i].tolist())
            if all(len(row.intersection(r[j].tolist())) <= max_shared for j in taken):
                taken.append(int(i))
            else:
                skipped.append(int(i))
        taken += skipped[: max(0, per_class - len(taken))]
        out += taken
        start = stop
    return np.sort(np.asarray(out, dtype=np.int64))


def rank_in_class(classes: np.ndarray, score: np.ndarray, lowest: bool = True) -> np.ndarray:
    """Position of each row within its class when the class is sorted by ``score``.

    Parameters
    ----------
    classes, score : array_like, ``(n,)``
        The class (int) and the score of each row, as in :func:`best_per_class`.
    lowest : bool
        As in :func:`best_per_class`.

    Returns
    -------
    ndarray
        int64 ``(n,)``: 0 for the best row of its class, 1 for the next, …; ties keep row
        order. ``rank_in_class(c, s) < T`` marks the rows :func:`best_per_class` keeps.
    """
    classes = np.asarray(classes)
    s = np.asarray(score, dtype=np.float64)
    n = s.size
    order = np.lexsort((np.arange(n), s if lowest else -s, classes))
    cls_sorted = classes[order]
    starts = np.r_[0, np.flatnonzero(np.diff(cls_sorted)) + 1] if n else np.zeros(0, np.int64)
    pos = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n])) if n else np.zeros(0, np.int64)
    out = np.empty(n, np.int64)
    out[order] = pos
    return out


def round_robin(classes: np.ndarray, score: np.ndarray, limit: int, lowest: bool = True) -> np.ndarray:
    """At most ``limit`` rows, taken class by class in turns (each class's best first).

    Every class gives its best row before any class gives its second, so when a total cap
    (``budget.max_total``) binds, popular classes are undersampled and rare ones are kept.
    In the last, partial turn, the better scores are taken first.

    Parameters
    ----------
    classes, score : array_like, ``(n,)``
        The class (int) and the score of each row, as in :func:`best_per_class`.
    limit : int
        Rows to keep (``<= 0``: none).
    lowest : bool
        As in :func:`best_per_class`.

    Returns
    -------
    ndarray
        int64 ``(min(n, limit),)`` row ids (indices into ``classes``), sorted.
    """
    r = rank_in_class(classes, score, lowest)
    s = np.asarray(score, dtype=np.float64)
    order = np.lexsort((np.arange(r.size), s if lowest else -s, r))
    return np.sort(order[:max(0, int(limit))])


def consistency(x: np.ndarray, y: np.ndarray, kind: str) -> np.ndarray:
    """How far the teacher's answer agrees with the question's own ranking, in [0, 1].

    Meaningful where the question space is the class space (RRF inputs, N = C): a real
    feature of place c ranks c (and its look-alikes) first, and the teacher, localizing the
    same place, answers with a similar ranking — so a question the teacher answers "in its
    own order" looks like real data. With ``w_j = 1/(j+1)`` the RRF weight of rank j:

    - ``label``: ``x[ℓ]``, the question's weight on the answered class;
    - ``ranks``: ``Σ_j w_j·x[a_j] / Σ_j w_j²`` over the first ``min(r, k)`` answered classes
      ``a_j`` (1 when the question's ranking starts like the answer);
    - ``probs``: ``Σ_c P(c|x)·x[c]``.

    Parameters
    ----------
    x : array_like, ``(n, N)`` with ``N = C``
        The questions (k-hot RRF).
    y : array_like
        Their answers: ``probs`` ``(n, C)``, ``ranks`` ``(n, r)`` or ``label`` ``(n,)``.
    kind : str
        The answer kind.

    Returns
    -------
    ndarray
        float64 ``(n,)``.
    """
    q = np.asarray(x, dtype=np.float64)
    a = np.asarray(y)
    n = q.shape[0]
    if kind == "probs":
        expected: np.ndarray = (a.astype(np.float64) * q).sum(axis=1)
        return expected
    if kind == "label":
        return q[np.arange(n), a.astype(np.int64).reshape(-1)]
    k = int(np.count_nonzero(q, axis=1).max()) if n else 1
    m = max(1, min(a.shape[1], k))
    w = 1.0 / np.arange(1, m + 1)
    agreement: np.ndarray = (np.take_along_axis(q, a[:, :m].astype(np.int64), axis=1) * w).sum(axis=1) / (w * w).sum()
    return agreement


# -- questions that look like real views (the lookalike questioner) -------------------------

#: Where a real view's own place sits in its k-hot ranking (rank 1, 2, …, k), measured on
#: the synthetic campus's training sessions (k = 10); used when a prior carries none.
DEFAULT_RANK_PRIOR = (0.58, 0.17, 0.08, 0.05, 0.03, 0.02, 0.02, 0.01, 0.01, 0.01)


def decode_view_prior(text: str, n_classes: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Decode a view prior (``owdl_mesh.learning.prior.ViewPrior.encode``) into arrays.

    The text is ``"v1;<k rank weights, comma-separated>;<m>;<hex>"`` where the hex holds,
    per class, ``m`` neighbour ids then ``m`` weights (uint8 each, weight 0 = none). An
    empty text gives :data:`DEFAULT_RANK_PRIOR` (cut or padded to k) and a uniform affinity.

    Parameters
    ----------
    text : str
        The prior, as the student passed it (e.g. ``teacher.params["prior"]``).
    n_classes : int
        C (``teacher.n_classes``).
    k : int
        Ranks per question (``teacher.k``).

    Returns
    -------
    rank_prior : ndarray
        float64 ``(k,)`` summing to 1: how often a real view ranks its own place at rank
        ``1..k``.
    affinity : ndarray
        float64 ``(C, C)`` ≥ 0 with a zero diagonal: how strongly place ``b`` co-ranks with
        place ``a`` in ``a``'s views (row ``a``).

    Raises
    ------
    ValueError
        For a malformed text.
    """
    rank = np.zeros(k)
    aff = np.ones((n_classes, n_classes))
    if not text:
        d = np.asarray(DEFAULT_RANK_PRIOR[:k], np.float64)
        rank[:d.size] = d
        rank[d.size:] = d[-1] if d.size else 1.0
    else:
        parts = text.split(";")
        if len(parts) != 4 or parts[0] != "v1":
            raise ValueError("view prior must read 'v1;<rank weights>;<m>;<hex>'")
        w = np.asarray([float(v) for v in parts[1].split(",")], np.float64)
        if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError("view prior rank weights must be finite, >= 0, not all 0")
        rank[:min(k, w.size)] = w[:k]
        m = int(parts[2])
        raw = np.frombuffer(bytes.fromhex(parts[3]), np.uint8)
        if m < 1 or raw.size != n_classes * 2 * m:
            raise ValueError(f"view prior holds {raw.size} bytes, expected {n_classes * 2 * m} "
                             f"for {n_classes} classes and m={m}")
        table = raw.reshape(n_classes, 2, m)
        ids, wts = table[:, 0, :].astype(np.int64), table[:, 1, :].astype(np.float64)
        if (ids >= n_classes).any():
            raise ValueError("view prior names a class outside the class space")
        aff = np.zeros((n_classes, n_classes))
        rows = np.repeat(np.arange(n_classes), m)
        np.add.at(aff, (rows, ids.reshape(-1)), wts.reshape(-1) / 255.0)
    np.fill_diagonal(aff, 0.0)
    if rank.sum() <= 0:
        rank[0] = 1.0
    return rank / rank.sum(), aff


def lookalike_rankings(rng: np.random.Generator, anchors: np.ndarray, rank_prior: np.ndarray,
                       affinity: np.ndarray, k: int, mix: float = 0.1,
                       sharpness: float = 1.0) -> np.ndarray:
    """Rankings that look like real views of the ``anchors``' places.

    For anchor t a real view ranks t near the top (its position drawn from ``rank_prior``)
    among the places that look like t. The other ``k − 1`` ids are a Plackett–Luce draw
    (Gumbel top-k) with weights ``(1 − mix)·a_t^sharpness/Σ + mix/(C − 1)`` over the other
    classes, ``a_t`` the anchor's row of ``affinity`` (a row of zeros falls back to uniform),
    in the order drawn.

    Parameters
    ----------
    rng : numpy.random.Generator
    anchors : array_like of int, ``(n,)``
        The place each ranking stands for.
    rank_prior : array_like, ``(k,)``
        Probabilities of the anchor's rank ``1..k`` (sums to 1).
    affinity : ndarray, ``(C, C)``
        ≥ 0; row t weighs the places that look like t (:func:`decode_view_prior`).
    k : int
        Ids per ranking.
    mix : float
        Share of uniform weight mixed into the affinity, in ``[0, 1]``.
    sharpness : float
        Exponent on the affinity (> 1 sharpens, < 1 flattens).

    Returns
    -------
    ndarray
        int64 ``(n, k)`` rankings of distinct ids; feed them to :func:`khot_from_ranking`.
    """
    t = np.asarray(anchors, np.int64).reshape(-1)
    n, c = t.size, affinity.shape[0]
    if n == 0:
        return np.zeros((0, k), np.int64)
    if k == 1:
        single: np.ndarray = t.reshape(n, 1).copy()
        return single
    a = np.power(np.clip(affinity[t], 0.0, None), sharpness)
    a[np.arange(n), t] = 0.0
    tot = a.sum(axis=1, keepdims=True)
    a = np.where(tot > 0, a / np.where(tot > 0, tot, 1.0), 1.0 / (c - 1))
    w = (1.0 - mix) * a + mix / (c - 1)
    w[np.arange(n), t] = 0.0
    with np.errstate(divide="ignore"):
        keys = np.log(w) + rng.gumbel(size=w.shape)
    others = np.argsort(-keys, axis=1)[:, :k - 1]
    pos = rng.choice(k, size=n, p=rank_prior)
    out = np.empty((n, k), np.int64)
    col = np.arange(k)[None, :]
    before = col < pos[:, None]
    # slots before the anchor take the first drawn ids, the anchor its slot, the rest follow
    src = np.where(before, col, col - 1)
    src = np.clip(src, 0, k - 2)
    out[:] = np.take_along_axis(others, src, axis=1)
    out[np.arange(n), pos] = t
    return out
