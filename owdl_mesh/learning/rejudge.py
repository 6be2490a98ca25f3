"""Re-judging: undo what an earlier teacher taught, without buying the later stages again.

A student may learn only later that a teacher lied (its own students complain, an operator
finds the robot broken, another student's checks refuse it). From the stages it kept
(:mod:`owdl_mesh.learning.kept`), the student rolls back to the checkpoint before that
teacher's stage and re-learns every later stage from its kept samples: no teacher is asked
anything, nothing is bought twice, and the later stages are judged again by the rolled-back
student.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from owdl_mesh.errors import LearningError, LedgerError
from owdl_mesh.learning.kept import KeptTeacher, kept_stages

if TYPE_CHECKING:
    from owdl_mesh.learning.learner import ContinualLearner
    from owdl_mesh.learning.reports import StageReport
    from owdl_mesh.localizers.mlp import MLPLocalizer

__all__ = ["rejudge"]


def rejudge(learner: ContinualLearner, teacher: str, directory: Path, *, stage0: MLPLocalizer,
            reason: str) -> list[StageReport]:
    """Undo ``teacher``'s stage: roll back and re-learn the later stages from kept samples.

    ``learner.student`` becomes the newest checkpoint before that stage (``stage0``, the
    student's own model, when there is none), the stage is recorded as refused (its lineage
    and, with ``learner.ledger``, a verdict row on its transfer whose evidence says it was
    re-judged and why), then every later kept stage is learned again — and judged again —
    as :meth:`ContinualLearner.stage` does, with nothing asked of any teacher. Returns the
    re-learned stages' reports.
    """
    from owdl_mesh.learning.trust import REFUSE, Verdict
    from owdl_mesh.localizers.mlp import MLPLocalizer

    kept = kept_stages(directory)
    bad = [k for k in kept if k.teacher == teacher]
    if not bad:
        raise LearningError(f"no kept stage of teacher {teacher!r} in {directory} (kept: "
                            f"{', '.join(f'{k.stage}:{k.teacher}' for k in kept) or 'none'})")
    first = bad[0].stage
    before = [k.stage for k in kept if k.stage < first and (directory / f"stage-{k.stage}.pt").is_file()]
    learner.student = MLPLocalizer.load(directory / f"stage-{max(before)}.pt") if before else stage0
    verdict = Verdict(REFUSE, 0.0, {"rejudged": True, "reason": reason},
                      f"re-judged: {reason}")
    for k in bad:
        tid = k.result.transfer_id
        if learner.ledger is not None and isinstance(tid, str):
            row = learner.ledger.state(tid, "student")
            if row is not None and row.delivered:
                try:
                    learner.ledger.append(row.judged(REFUSE, {"rejudged": True, "reason": reason,
                                                              "weight": 0.0}))
                except LedgerError as exc:
                    raise LearningError(f"cannot record the re-judged verdict: {exc}") from None
    reports = []
    for k in kept:
        if k.stage < first:
            continue
        if k.teacher == teacher:
            link = KeptTeacher(k)
            plan = learner.plan(link.card())
            learner.student.meta = learner.record_stage(learner.student.meta, k.stage, link, plan,
                                                    k.result, verdict)
            continue
        reports.append(learner.stage(KeptTeacher(k), k.stage))
    return reports

