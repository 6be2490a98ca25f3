"""Localizers (docs/design.md §2.5): what a teacher can be.

Import-light: :mod:`~owdl_mesh.localizers.base`, ``prototype`` and ``retrieval`` are numpy
only; the torch-backed :class:`~owdl_mesh.localizers.mlp.MLPLocalizer` (and the model file
helpers) resolve lazily, so torch loads only when one is used.
"""

from owdl_mesh._lazy import exports
from owdl_mesh.localizers.base import (
    DEFAULT_RANK_DEPTH,
    Localizer,
    ReplayBuffer,
    answers_from_probs,
    answers_from_ranking,
    top1,
    validate_answers,
    validate_questions,
)
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.localizers.retrieval import LabelOnlyLocalizer, RetrievalLocalizer

__all__ = [
    "DEFAULT_RANK_DEPTH", "Localizer", "ReplayBuffer", "answers_from_probs", "answers_from_ranking",
    "top1", "validate_answers", "validate_questions", "PrototypeLocalizer", "RetrievalLocalizer",
    "LabelOnlyLocalizer", "MLPLocalizer", "SupervisedConfig", "ModelMeta",
]

__getattr__ = exports(__name__, {"MLPLocalizer": "owdl_mesh.localizers.mlp",
                                 "SupervisedConfig": "owdl_mesh.localizers.mlp",
                                 "ModelMeta": "owdl_mesh.localizers.model_file"})
