"""The paper's experiment (docs/design.md §5): students, teachers, schemes, a T sweep, results.

``run_experiment(ExperimentConfig) -> ExperimentResults``; ``owdl experiment`` wraps it.
"""

from owdl_mesh.experiment.config import INIT_ROUTES, PAPER_SCHEMES, TEACHER_TYPES, ExperimentConfig
from owdl_mesh.experiment.results import ExperimentResults
from owdl_mesh.experiment.run import run_experiment

__all__ = ["ExperimentConfig", "ExperimentResults", "run_experiment", "TEACHER_TYPES", "INIT_ROUTES",
           "PAPER_SCHEMES"]
