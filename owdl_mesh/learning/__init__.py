"""The continual-learning student (docs/design.md §4): KD losses, pseudo-datasets, the learner loop.

Network-free: teachers are :class:`~owdl_mesh.transfer.link.TeacherLink` objects.
"""

from owdl_mesh.learning.choice import TeacherChoice, choose_teachers
from owdl_mesh.learning.config import LearningConfig
from owdl_mesh.learning.kd import PseudoDataset, balance, distil, kd_loss, soft_targets
from owdl_mesh.learning.learner import ContinualLearner
from owdl_mesh.learning.plan import Plan
from owdl_mesh.learning.prior import ViewPrior
from owdl_mesh.learning.rejudge import rejudge
from owdl_mesh.learning.reports import EVENTS, Evaluation, LearnerEvent, StageReport, evaluate
from owdl_mesh.learning.trust import TrustConfig, Verdict, judge

__all__ = ["LearningConfig", "PseudoDataset", "balance", "distil", "kd_loss", "soft_targets",
           "ContinualLearner", "Evaluation", "LearnerEvent", "StageReport", "Plan", "EVENTS", "evaluate", "ViewPrior",
           "TeacherChoice", "choose_teachers", "TrustConfig", "Verdict", "judge", "rejudge"]
