"""Kept stages: what a student keeps of every stage it learns, so it can learn it again.

Every stage a student learns is kept beside its checkpoint — the samples bought and what is
needed to replay the stage — so :func:`owdl_mesh.learning.rejudge.rejudge` can roll back to
an earlier checkpoint and re-learn the later stages without asking any teacher again.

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
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from owdl_mesh.errors import LearningError
from owdl_mesh.localizers.model_file import atomic_write
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["KeptStage", "KeptTeacher", "keep_stage", "keep_for_rejudging", "kept_stages"]

log = logging.getLogger("owdl_mesh.learning")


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
    # Narrows the type (not a check): only a transfer that delivered samples is kept.
    assert result.samples is not None  # noqa: S101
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


def keep_for_rejudging(directory: Path, stage: int, card: Card, result: TransferResult,
                       verdict: str | None) -> None:
    """:func:`keep_stage`, where a failure only loses the stage's re-judging: it is logged,
    and the stage still counts."""
    try:
        keep_stage(directory, stage, card, result, verdict)
    except OSError as exc:
        log.warning("stage %d (%s): its samples could not be kept in %s for re-judging: %s",
                    stage, card.robot_id, directory, exc)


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
        """The kept teacher's robot id (as recorded when the stage was bought)."""
        return self.kept.teacher

    def card(self) -> Card:
        """The teacher's card as it was when the stage was bought; nothing is asked."""
        return self.kept.card

    def transfer(self, program: QuestionerProgram, budget: Budget, *, seed: int = 0,
                 params: dict[str, Any] | None = None, codec: str = "plain") -> TransferResult:
        """A copy of the kept transfer's result, whatever is asked: ``program``, ``budget``,
        ``seed``, ``params`` and ``codec`` are accepted for the link's signature and ignored,
        nothing travels and nothing is written to a ledger."""
        r = self.kept.result
        return dataclasses.replace(r)
