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

The names live in one submodule per row of the table (:mod:`.teacher`, :mod:`.questions`,
:mod:`.lookalike`, :mod:`.answers`, :mod:`.selection`); import them from ``owdl_mesh.qkit``,
the one module a questioner's imports may name.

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

from owdl_mesh.qkit.answers import consistency, entropy, top1
from owdl_mesh.qkit.lookalike import DEFAULT_RANK_PRIOR, decode_view_prior, lookalike_rankings
from owdl_mesh.qkit.questions import khot_from_ranking, local_moves, promote, question_rankings, random_rr
from owdl_mesh.qkit.selection import (
    balanced_take,
    best_per_class,
    diverse_best_per_class,
    rank_in_class,
    round_robin,
)
from owdl_mesh.qkit.teacher import Teacher, ask_in_batches, empty_answers
from owdl_mesh.qkit.teacher import TeacherBase as TeacherBase  # for the runtimes, not in __all__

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
