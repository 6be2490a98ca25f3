"""owdl_mesh: teaching robots unfamiliar places through other robots.

Data flows through the subpackages in this order (see docs/architecture.md)::

    places → world → perception → localizers → transfer ⇄ sandbox → learning → experiment
                                                   └── service (teacher, policy, ledger writes)
                                                          └── mesh (Zenoh) ── ledger

The names most programs need are exported here (``from owdl_mesh import LocalTeacher``);
each subpackage's ``__all__`` lists the rest. This module stays import-light on purpose:
sandboxed questioners import ``owdl_mesh.qkit``, which must not pull in torch, zenoh or
anything with side effects, so these exports resolve lazily, on first use.
"""

from owdl_mesh._lazy import exports
from owdl_mesh.spec import KINDS, PROTOCOL_VERSION

__all__ = [
    "__version__", "PROTOCOL_VERSION", "KINDS",
    "Budget", "QuestionerProgram", "load_questioner", "SampleSet", "TransferResult",
    "InProcessRunner", "Card", "TeacherLink", "TeacherModel",
    "TeacherService", "LocalTeacher", "BudgetPolicy", "PolicyConfig",
    "ContinualLearner", "LearningConfig", "ViewPrior",
    "MLPLocalizer", "Ledger", "LedgerEntry", "reconcile",
    "SandboxRunner", "TeacherPeer", "ZenohTeacher", "Discovery",
    "load_world", "WorldConfig", "run_experiment", "ExperimentConfig",
    "OwdlError",
]

__getattr__ = exports(__name__, {
    **dict.fromkeys(["Budget", "QuestionerProgram", "load_questioner", "SampleSet", "TransferResult",
                     "InProcessRunner", "Card", "TeacherLink", "TeacherModel"], "owdl_mesh.transfer"),
    **dict.fromkeys(["TeacherService", "LocalTeacher", "BudgetPolicy", "PolicyConfig"],
                    "owdl_mesh.service"),
    **dict.fromkeys(["ContinualLearner", "LearningConfig", "ViewPrior"], "owdl_mesh.learning"),
    "MLPLocalizer": "owdl_mesh.localizers.mlp",
    **dict.fromkeys(["Ledger", "LedgerEntry", "reconcile"], "owdl_mesh.ledger"),
    "SandboxRunner": "owdl_mesh.sandbox",
    **dict.fromkeys(["TeacherPeer", "ZenohTeacher", "Discovery"], "owdl_mesh.mesh"),
    **dict.fromkeys(["load_world", "WorldConfig"], "owdl_mesh.world"),
    **dict.fromkeys(["run_experiment", "ExperimentConfig"], "owdl_mesh.experiment"),
    "OwdlError": "owdl_mesh.errors",
})

__version__ = "0.1.0"
