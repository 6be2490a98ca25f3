"""The network-free heart of a transfer (DESIGN.md §3): budgets, questioners, the record, runners.

A teacher grants a :class:`Budget`; a :class:`QuestionerProgram` runs against its model
through a :class:`Runner` (:class:`InProcessRunner` here, the sandbox's drop-in in
:mod:`owdl_mesh.sandbox`) while the host's :class:`QuestionRecord` validates and charges
every question; the selection becomes a :class:`SampleSet`, encoded by a registered codec.
:class:`Card` and :class:`TeacherLink` are what a student sees of a teacher; the service
that serves them, and its transfer rules, are :mod:`owdl_mesh.service`.

Exports resolve lazily, so importing this package costs nothing until a name is used.
"""

from owdl_mesh._lazy import exports

__all__ = [
    "Budget", "KINDS", "KIND_RICHNESS",
    "QuestionerProgram", "load_questioner", "builtin_questioners",
    "QuestionRecord", "TeacherModel",
    "TeacherHandle", "TransferResult", "Runner", "InProcessRunner",
    "SampleSet", "Codec", "CODECS", "register_codec",
    "Card", "TeacherLink", "pick_kind", "choose_questioner", "refusal",
]

__getattr__ = exports(__name__, {
    **dict.fromkeys(["Budget", "KINDS", "KIND_RICHNESS"], "owdl_mesh.transfer.budget"),
    **dict.fromkeys(["QuestionerProgram", "load_questioner", "builtin_questioners"],
                    "owdl_mesh.transfer.questioner"),
    **dict.fromkeys(["QuestionRecord", "TeacherModel"], "owdl_mesh.transfer.record"),
    **dict.fromkeys(["TeacherHandle", "TransferResult", "Runner", "InProcessRunner"],
                    "owdl_mesh.transfer.runner"),
    **dict.fromkeys(["SampleSet", "Codec", "CODECS", "register_codec"], "owdl_mesh.transfer.samples"),
    **dict.fromkeys(["Card", "TeacherLink", "pick_kind", "choose_questioner", "refusal"],
                    "owdl_mesh.transfer.link"),
})
