"""Re-judging: undo what an earlier teacher taught, without buying the later stages again.

A student may learn only later that a teacher lied (its own students complain, an operator
finds the robot broken, another student's checks refuse it). Every stage it learns from
is kept beside its checkpoint — the samples bought and what is needed to replay the stage
— so the student can roll back to the checkpoint before that teacher's stage and re-learn
every later stage from its kept samples: no teacher is asked anything, nothing is bought
twice, and the later stages are judged again by the rolled-back student.

Layout, in the learner's ``checkpoint_dir`` (written atomically, beside ``stage-<i>.pt``)::

    stage-<i>.kept.json      teacher, card, questioner, budget, counts, verdict, and the
                             sha256 of the samples file
    stage-<i>.samples.owdl   the bought sample set, plain codec (SampleSet.encode)

A kept stage whose samples do not match its recorded sha256 is refused with a
:class:`~owdl_mesh.errors.LearningError`, never learned.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from owdl_mesh.errors import LearningError, LedgerError
from owdl_mesh.localizers.model_file import atomic_write
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

if TYPE_CHECKING:
    from owdl_mesh.learning.learner import ContinualLearner, StageReport
    from owdl_mesh.localizers.mlp import MLPLocalizer

__all__ = ["KeptStage", "KeptTeacher", "keep_stage", "kept_stages", "rejudge"]


@dataclass(frozen=True)
class KeptStage:
    """One learned stage as kept on disk: enough to learn it again (:func:`kept_stages`)."""

    stage: int
    teacher: str
    card: Card
    result: TransferResult
    verdict: str | None


def keep_stage(directory: Path, stage: int, card: Card, result: TransferResult,
               verdict: str | None) -> Path:
    """Write stage ``stage``'s bought samples and its record into ``directory``."""
    assert result.samples is not None
    blob = result.samples.encode("plain")
    samples = directory / f"stage-{stage}.samples.owdl"
    atomic_write(samples, lambda f: f.write(blob))
    record = {"format": "owdl.kept_stage/1", "stage": stage, "teacher": card.robot_id,
              "card": card.to_dict(), "questioner": result.questioner,
              "questioner_sha256": result.questioner_sha256, "budget": result.budget.to_dict(),
              "questions_used": result.questions_used, "reply_bytes": result.reply_bytes,
              "transfer_id": result.transfer_id, "verdict": verdict,
              "samples_sha256": hashlib.sha256(blob).hexdigest()}
    text = json.dumps(record, indent=1).encode()
    return atomic_write(directory / f"stage-{stage}.kept.json", lambda f: f.write(text))


def kept_stages(directory: Path) -> list[KeptStage]:
    """Every kept stage in ``directory``, by stage number; a torn or altered one raises."""
    out = []
    for path in sorted(Path(directory).glob("stage-*.kept.json"),
                       key=lambda p: int(p.name.split("-")[1].split(".")[0])):
        try:
            rec = json.loads(path.read_text())
            blob = (path.parent / f"stage-{rec['stage']}.samples.owdl").read_bytes()
            if hashlib.sha256(blob).hexdigest() != rec["samples_sha256"]:
                raise LearningError(f"kept stage {path}: its samples do not match the recorded "
                                    f"sha256 (altered or torn); it is not learned again")
            samples = SampleSet.decode(blob)
            result = TransferResult(ok=True, questioner=rec["questioner"],
                                    questioner_sha256=rec["questioner_sha256"],
                                    budget=Budget.from_dict(rec["budget"]), samples=samples,
                                    questions_used=int(rec["questions_used"]),
                                    reply_bytes=int(rec["reply_bytes"]),
                                    transfer_id=rec["transfer_id"], from_inbox=True)
            out.append(KeptStage(int(rec["stage"]), str(rec["teacher"]),
                                 Card.from_dict(rec["card"]), result, rec.get("verdict")))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise LearningError(f"kept stage {path} is unreadable: {exc}") from None
    return out


class KeptTeacher:
    """A :class:`~owdl_mesh.transfer.link.TeacherLink` that answers from a kept stage: its
    card, and the samples bought then (nothing travels, nothing is bought)."""

    def __init__(self, kept: KeptStage) -> None:
        self.kept = kept

    @property
    def robot_id(self) -> str:
        return self.kept.teacher

    def card(self) -> Card:
        return self.kept.card

    def transfer(self, program: QuestionerProgram, budget: Budget, *, seed: int = 0,
                 params: dict[str, Any] | None = None, codec: str = "plain") -> TransferResult:
        r = self.kept.result
        return dataclasses.replace(r)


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

