"""Typed result documents: what a teacher's handlers return and a student's link reads back.

Each reply type is defined once and is both sides of its wire form::

    TransferReply.from_result(result, ...)  → reply.to_doc()  ═ wire ═  TransferReply.from_doc(doc)
                                                                            → reply.to_result(...)

:class:`TransferReply` is derived from the wire fields of
:class:`~owdl_mesh.transfer.runner.TransferResult`, so a new field on a transfer's result is
one edit there plus its test; the teacher service, the Zenoh client and the in-memory link
all go through these classes.
``docs/protocol.md`` §4 is the normative description of the documents.
"""

from __future__ import annotations

import hashlib
import typing
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OwdlError
from owdl_mesh.localizers.base import validate_answers
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.runner import TransferResult, result_fields
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["TransferReply", "LocalizeReply"]

_NonNeg = Annotated[int, Field(ge=0)]
_Secs = Annotated[float, Field(ge=0)]
# Every field a teacher writes is bounded on receipt (an ok reply carrying a 100 KB
# error_message was kept in the inbox): names and codes as long as the ids and codes this
# code base makes, messages as long as an error frame's, layers a short list of short names.
_Name = Annotated[str, Field(max_length=64)]
_Message = Annotated[str, Field(max_length=4096)]
_Layers = Annotated[list[Annotated[str, Field(max_length=32)]], Field(max_length=16)]
_BudgetMap = Annotated[dict[str, Any], Field(max_length=32)]


#: Bounds of the wire fields that need tighter ones than their type's (names and codes as
#: long as the ids and codes this code base makes); every other field gets its type's.
_WIRE_BOUNDS: dict[str, Any] = {
    "questioner": _Name, "sha256": Annotated[str, Field(max_length=64)],
    "error_code": _Name | None, "layers": _Layers,
}
#: A wire field's bounds from its Python type, for fields without an entry above.
_TYPE_BOUNDS: dict[Any, Any] = {
    bool: bool, int: _NonNeg, float: _Secs, str: _Message, str | None: _Message | None,
    int | None: _NonNeg | None, float | None: _Secs | None, tuple[str, ...]: _Layers,
}


class _TransferReplyBase(BaseModel):
    """The fields only the reply document has; :class:`TransferReply` adds one per wire
    field of :class:`TransferResult` (:func:`~owdl_mesh.transfer.runner.result_fields`)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    transfer_id: _Name
    teacher: _Name
    requested: _BudgetMap
    granted: _BudgetMap
    per_class: Annotated[dict[Annotated[str, Field(max_length=12)], _NonNeg], Field(max_length=1 << 16)]
    codec: Annotated[str, Field(max_length=32)]
    samples: bytes | None

    @classmethod
    def from_result(cls, result: TransferResult, *, transfer_id: str, teacher: str,
                    requested: Budget, codec: str) -> TransferReply:
        """The reply a teacher sends for ``result`` (the samples encoded with ``codec``)."""
        s = result.samples if result.ok else None
        shared = {there: _to_wire(getattr(result, name))
                  for name, there in result_fields("wire").items()}
        if shared.get("error_message") is not None:
            shared["error_message"] = shared["error_message"][:4096]
        return TransferReply(
            transfer_id=transfer_id, teacher=teacher, requested=requested.to_dict(),
            granted=result.budget.to_dict() if result.granted else {},
            per_class={str(c): n for c, n in (s.per_class_counts() if s is not None else {}).items()},
            codec=codec, samples=s.encode(codec) if s is not None else None, **shared)

    def to_doc(self) -> dict[str, Any]:
        return self.model_dump()

    @classmethod
    def from_doc(cls, doc: Any, *, teacher: str) -> TransferReply:
        """Validate a decoded document from ``teacher``; :class:`DecodeError` names what is off."""
        if not isinstance(doc, dict):
            raise DecodeError(f"transfer reply from {teacher} must be a map (got {type(doc).__name__})")
        try:
            return TransferReply.model_validate(doc)
        except ValidationError as exc:
            bad = "; ".join(f"{'.'.join(map(str, e['loc'])) or '(root)'}: {e['msg']}"
                            for e in exc.errors()[:4])
            raise DecodeError(f"transfer reply from {teacher} does not match the schema "
                              f"(fields {sorted(TransferReply.model_fields)}): {bad}") from None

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
        shared = {name: _from_wire(name, getattr(self, there))
                  for name, there in result_fields("wire").items()}
        r = TransferResult(budget=granted or requested, granted=granted is not None,
                           transfer_id=transfer_id, **shared)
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
        r.reply_sha256 = hashlib.sha256(blob).hexdigest()  # what a receipt names
        return r


def _to_wire(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _from_wire(name: str, value: Any) -> Any:
    return tuple(value) if _RESULT_TYPES[name] == tuple[str, ...] else value


def _wire_fields() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, there in result_fields("wire").items():
        bound = _WIRE_BOUNDS.get(there, _TYPE_BOUNDS.get(_RESULT_TYPES[name]))
        if bound is None:
            raise TypeError(f"TransferResult.{name}: no wire bounds for its type "
                            f"{_RESULT_TYPES[name]!r}; add them to service/replies.py")
        out[there] = (bound, ...)
    return out


_RESULT_TYPES = typing.get_type_hints(TransferResult)

#: The result document of a ``transfer`` request (protocol.md §4.4): the reply-only fields
#: of its base (``requested``/``granted`` budget maps, ``granted`` ``{}`` when the transfer
#: was refused before anything was granted; ``samples`` the encoded sample set of an ``ok``
#: transfer, ``reply_bytes`` its length, ``per_class`` its samples per class with class ids
#: as decimal strings), and one field per wire field of :class:`TransferResult`.
TransferReply = create_model("TransferReply", __base__=_TransferReplyBase,
                             __module__=__name__, **_wire_fields())


@dataclass(frozen=True)
class LocalizeReply:
    """The result document of a ``localize`` request: answers ``y`` of ``kind`` (§4.2).

    Not a pydantic model on purpose: this is the hot path (one per localize call), and its
    two fields are checked by :meth:`from_doc` directly.
    """

    kind: str
    y: np.ndarray

    def to_doc(self) -> dict[str, Any]:
        """The msgpack-able document: ``kind`` and ``y`` packed as an array map (a large
        ``y`` lent as a view of its memory, not copied: the document is packed at once)."""
        return {"kind": self.kind, "y": wire.pack_array(self.y, view=True)}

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
