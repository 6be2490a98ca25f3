"""Localizers (DESIGN.md §2.5): what a teacher can be.

Import-light: :mod:`~owdl_mesh.localizers.base`, ``prototype`` and ``retrieval`` are numpy
only; the torch-backed :class:`~owdl_mesh.localizers.mlp.MLPLocalizer` is imported from
``owdl_mesh.localizers.mlp`` explicitly.
"""

from owdl_mesh.localizers.base import (DEFAULT_RANK_DEPTH, Localizer, ReplayBuffer, answers_from_probs,
                                       answers_from_ranking, top1, validate_answers, validate_questions)
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.localizers.retrieval import LabelOnlyLocalizer, RetrievalLocalizer

__all__ = [
    "DEFAULT_RANK_DEPTH", "Localizer", "ReplayBuffer", "answers_from_probs", "answers_from_ranking",
    "top1", "validate_answers", "validate_questions", "PrototypeLocalizer", "RetrievalLocalizer",
    "LabelOnlyLocalizer",
]
