"""Typed result documents: what a teacher's handlers return and a student's link reads back.

Each reply type is defined once, here, and is both sides of its wire form::

    TransferReply.from_result(result, ...)  → reply.to_doc()  ═ wire ═  TransferReply.from_doc(doc)
                                                                            → reply.to_result(...)

so adding a field to a reply is one edit (its field here) plus its test; the teacher
service, the Zenoh client and the in-memory link all go through these classes.
``docs/protocol.md`` §4 is the normative description of the documents.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OwdlError
from owdl_mesh.localizers.base import validate_answers
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["TransferReply", "LocalizeReply"]

_NonNeg = Annotated[int, Field(ge=0)]
_Secs = Annotated[float, Field(ge=0)]
# Every field a teacher writes is bounded on receipt (issue 20: an ok reply carrying a 100 KB
# error_message was kept in the inbox): names and codes as long as the ids and codes this
# code base makes, messages as long as an error frame's, layers a short list of short names.
_Name = Annotated[str, Field(max_length=64)]
_Message = Annotated[str, Field(max_length=4096)]
_Layers = Annotated[list[Annotated[str, Field(max_length=32)]], Field(max_length=16)]
_BudgetMap = Annotated[dict[str, Any], Field(max_length=32)]


class TransferReply(BaseModel):
    """The result document of a ``transfer`` request (protocol.md §4.4).

    ``requested``/``granted`` are budget maps; ``granted`` is ``{}`` when the transfer was
    refused before anything was granted. ``samples`` is the encoded sample set (codec
    ``codec``) of an ``ok`` transfer, else ``None``; ``reply_bytes`` is its length and
    ``per_class`` its samples per class (class ids as decimal strings).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    transfer_id: _Name
    teacher: _Name
    ok: bool
    questioner: _Name
    sha256: Annotated[str, Field(max_length=64)]
    requested: _BudgetMap
    granted: _BudgetMap
    error_code: _Name | None
    error_message: _Message | None
    questions_used: _NonNeg
    reply_bytes: _NonNeg
    wall_s: _Secs
    think_s: _Secs
    model_s: _Secs
    layers: _Layers
    per_class: Annotated[dict[Annotated[str, Field(max_length=12)], _NonNeg], Field(max_length=1 << 16)]
    codec: Annotated[str, Field(max_length=32)]
    samples: bytes | None

    @classmethod
    def from_result(cls, result: TransferResult, *, transfer_id: str, teacher: str,
                    requested: Budget, codec: str) -> TransferReply:
        """The reply a teacher sends for ``result`` (the samples encoded with ``codec``)."""
        s = result.samples if result.ok else None
        return cls(transfer_id=transfer_id, teacher=teacher, ok=result.ok,
                   questioner=result.questioner, sha256=result.questioner_sha256,
                   requested=requested.to_dict(),
                   granted=result.budget.to_dict() if result.granted else {},
                   error_code=result.error_code,
                   error_message=None if result.error_message is None else result.error_message[:4096],
                   questions_used=result.questions_used, reply_bytes=result.reply_bytes,
                   wall_s=float(result.wall_s), think_s=float(result.think_s),
                   model_s=float(result.model_s), layers=list(result.layers),
                   per_class={str(c): n for c, n in (s.per_class_counts() if s is not None else {}).items()},
                   codec=codec, samples=s.encode(codec) if s is not None else None)

    def to_doc(self) -> dict[str, Any]:
        return self.model_dump()

    @classmethod
    def from_doc(cls, doc: Any, *, teacher: str) -> TransferReply:
        """Validate a decoded document from ``teacher``; :class:`DecodeError` names what is off."""
        if not isinstance(doc, dict):
            raise DecodeError(f"transfer reply from {teacher} must be a map (got {type(doc).__name__})")
        try:
            return cls.model_validate(doc)
        except ValidationError as exc:
            bad = "; ".join(f"{'.'.join(map(str, e['loc'])) or '(root)'}: {e['msg']}"
                            for e in exc.errors()[:4])
            raise DecodeError(f"transfer reply from {teacher} does not match the schema "
                              f"(fields {sorted(cls.model_fields)}): {bad}") from None

    def to_result(self, program: QuestionerProgram, requested: Budget, *, transfer_id: str,
                  teacher: str, n_inputs: int) -> TransferResult:
        """The :class:`TransferResult` this reply stands for, checked against the request.

        Raises :class:`DecodeError` when the reply is for another transfer or teacher, ran
        another program, or carries samples that disagree with its own counts or exceed
        what it granted.
        """
        if self.transfer_id != transfer_id or self.teacher != teacher:
            raise DecodeError(f"transfer reply is for {self.transfer_id!r} from {self.teacher!r}, "
                              f"expected {transfer_id!r} from {teacher!r}")
        try:
            granted = Budget.from_dict(self.granted) if self.granted else None
        except OwdlError as exc:
            raise DecodeError(f"granted budget from {teacher}: {exc}") from None
        r = TransferResult(ok=self.ok, questioner=self.questioner, questioner_sha256=self.sha256,
                           budget=granted or requested, granted=granted is not None,
                           error_code=self.error_code, error_message=self.error_message,
                           questions_used=self.questions_used, reply_bytes=self.reply_bytes,
                           wall_s=self.wall_s, think_s=self.think_s, model_s=self.model_s,
                           layers=tuple(self.layers))
        if not r.ok:
            if not r.error_code:
                raise DecodeError(f"failed transfer from {teacher} carries no error code")
            return r
        if granted is None:
            raise DecodeError(f"transfer from {teacher} is ok but grants no budget")
        if r.questioner_sha256 != program.sha256:
            raise DecodeError(f"teacher {teacher} ran questioner {r.questioner_sha256[:12]}…, "
                              f"not the one sent ({program.sha256[:12]}…)")
        blob = self.samples
        if blob is None or len(blob) != r.reply_bytes:
            raise DecodeError(f"sample set from {teacher} is {None if blob is None else len(blob)} "
                              f"bytes, the teacher reported {r.reply_bytes}")
        samples = SampleSet.decode(blob, max_bytes=granted.max_reply_bytes, n_inputs=n_inputs)
        if samples.kind != granted.kind:
            raise DecodeError(f"samples of kind {samples.kind!r}, granted {granted.kind!r}")
        counts = samples.per_class_counts()
        if {str(c): n for c, n in counts.items()} != self.per_class:
            raise DecodeError(f"per-class counts from {teacher} do not match its samples")
        if len(samples) > granted.max_total or any(n > granted.max_per_class for n in counts.values()):
            raise DecodeError(f"teacher {teacher} sent more samples than it granted")
        r.samples = samples
        r.extra["reply_sha256"] = hashlib.sha256(blob).hexdigest()  # what a receipt names
        return r


@dataclass(frozen=True)
class LocalizeReply:
    """The result document of a ``localize`` request: answers ``y`` of ``kind`` (§4.2).

    Not a pydantic model on purpose: this is the hot path (one per localize call), and its
    two fields are checked by :meth:`from_doc` directly.
    """

    kind: str
    y: np.ndarray

    def to_doc(self) -> dict[str, Any]:
        return {"kind": self.kind, "y": wire.pack_array(self.y)}

    @classmethod
    def from_doc(cls, doc: Any, *, teacher: str, kind: str, n: int, n_classes: int,
                 rank_depth: int) -> LocalizeReply:
        """Validate a decoded document: the asked kind, ``n`` rows of valid answers."""
        if not isinstance(doc, dict) or set(doc) != {"kind", "y"} or doc["kind"] != kind:
            raise DecodeError(f"localize reply from {teacher} must be {{kind, y}} of kind {kind}")
        # finiteness is validate_answers' check (once, not twice)
        y = wire.unpack_array(doc["y"], "y", dtypes={"<f4", "<i4"}, finite=False)
        try:
            return cls(kind, validate_answers(y, kind, n, n_classes, rank_depth))
        except OwdlError as exc:
            raise DecodeError(f"localize reply from {teacher}: {exc}") from None
