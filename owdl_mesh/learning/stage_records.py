"""What a stage leaves on record: rows in the student's ledger and a step in its model's lineage.

A stage is recorded whatever became of it: a teacher refused before any question gets a
student-only error row (:func:`ledger_refusal`), a judged delivery gets its verdict beside it
(:func:`ledger_verdict`), and a learned or refused stage becomes a step of the new model's
lineage (:func:`with_stage`), so the student's own students can see whom it trusted.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from owdl_mesh.errors import FeatureSpaceMismatch, LedgerError
from owdl_mesh.learning.plan import Plan
from owdl_mesh.learning.trust import Verdict
from owdl_mesh.ledger import Ledger, LedgerEntry
from owdl_mesh.localizers.model_file import ModelMeta
from owdl_mesh.service.client import new_transfer_id
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import TeacherLink
from owdl_mesh.transfer.runner import TransferResult

__all__ = ["ledger_refusal", "ledger_verdict", "with_stage"]


def ledger_refusal(ledger: Ledger | None, teacher: TeacherLink, result: TransferResult,
                   exc: FeatureSpaceMismatch, requested: Budget) -> None:
    """A student-only error row for a teacher refused before any question (its id is
    fresh: the teacher never saw a request). A ledger error lands in
    ``result.ledger_error``."""
    if ledger is None:
        return
    tid = new_transfer_id()
    result.transfer_id = tid
    client = getattr(teacher, "client", None)  # a Zenoh link's client knows the requester
    me = (getattr(teacher, "requester", None) or getattr(client, "requester", None)
          or ledger.robot_id or "student")
    try:
        ledger.append(LedgerEntry.from_result(
            result, role="student", transfer_id=tid, robot_id=me, teacher_id=teacher.robot_id,
            student_id=me, requested=requested, feature_space=exc.detail.get("teacher")))
    except LedgerError as err:
        result.ledger_error = str(err)


def ledger_verdict(ledger: Ledger | None, result: TransferResult, verdict: Verdict) -> None:
    """Append ``verdict`` to the student's ledger as a follow-up of the transfer's
    ``delivered`` row. The verdict holds whatever the ledger says; a ledger error lands in
    ``result.ledger_error``."""
    tid = result.transfer_id
    if ledger is None or not isinstance(tid, str):
        return
    try:
        row = ledger.state(tid, "student")
        if row is None or not row.delivered:
            result.ledger_error = result.ledger_error or (f"no delivered row of transfer {tid} "
                                                    f"to judge")
            return
        ledger.append(row.judged(verdict.verdict, {**verdict.evidence,
                                                   "weight": round(verdict.weight, 4),
                                                   "reason": verdict.reason}))
    except LedgerError as exc:
        result.ledger_error = result.ledger_error or (str(exc))


# The record is made of exactly these; the one caller (ContinualLearner.record_stage) passes
# them in the documented order.
def with_stage(meta: ModelMeta, stages_before: list[dict[str, Any]], stage: int,  # noqa: PLR0917
               teacher: TeacherLink, plan: Plan, result: TransferResult,
               verdict: Verdict) -> ModelMeta:
    """``meta`` with this stage in its lineage: a step name (ending in the verdict), and in
    ``extra["stages"]`` — after ``stages_before``, the previous student's — the record of
    what was bought from whom (teacher, questioner, budget, bytes) and what the student
    judged of it. A refused stage is recorded too (its samples were paid for, not learned)."""
    record = {"stage": stage, "teacher": teacher.robot_id, "questioner": plan.program.name,
              "questioner_sha256": plan.program.sha256, "kind": plan.kind, "codec": plan.codec,
              "T": result.budget.max_per_class, "T_prime": result.budget.max_questions,
              "samples": len(result.samples) if result.samples is not None else 0,
              "questions_used": result.questions_used, "reply_bytes": result.reply_bytes,
              "transfer_id": result.transfer_id,
              "card_sha256": teacher.card().digest(), "verdict": verdict.verdict,
              "weight": round(verdict.weight, 4), "feature_space": teacher.card().feature_space}
    meta = meta.evolve(step=f"stage{stage}:{plan.program.name}@{teacher.robot_id}"
                            f":{verdict.verdict}")
    return dataclasses.replace(meta, extra={**meta.extra, "stages": [*stages_before, record]})
