"""The mesh wire format: versioned msgpack envelopes, strictly validated (plain code when hot).

``docs/protocol.md`` is the normative spec; this module is its implementation. In short:

* A **request** is one msgpack map sent as the payload of a Zenoh ``get`` on
  ``owdl/<fleet>/<teacher>/<op>`` (or ``…/<op>/<requester>``, which binds the requester id
  to the key so that an ACL can authorise it, see :mod:`owdl_mesh.mesh.keys`); the in-memory
  teacher (:class:`~owdl_mesh.service.LocalTeacher`) can round-trip the same bytes::

      {"proto": "owdl", "v": 1, "op": "localize"|"transfer"|"card",
       "request_id": str, "requester": str, "body": {...}}

* A **reply stream** is a sequence of Zenoh replies, each one msgpack map (a *frame*):
  ``data`` frames carry consecutive slices of one msgpack *result document*; an ``end``
  frame closes a successful stream with the part count, byte count and sha256 of the
  document (wire v1), or, in reply to a ``v = 2`` request (to a teacher whose card lists
  ``wire2``), a ``last`` frame carries the final slice and those three in one reply, so a
  document of up to 1 MiB is one frame; an ``error`` frame (sent with ``reply_err``) closes a failed one with a stable
  code from :mod:`owdl_mesh.errors`. A stream with neither is never success: no replies at
  all is :class:`~owdl_mesh.errors.PeerUnavailable`, a stream cut by the deadline is
  :class:`~owdl_mesh.errors.MeshTimeout`.

Decoding order on both sides: size cap on the raw payload, strict msgpack
(:func:`owdl_mesh.wire.unpackb_views`: large bins are views of the payload, not copies),
``proto``/``v`` (so a newer peer gets :class:`~owdl_mesh.errors.VersionError`, not a
schema error), then the schema with unknown keys rejected, then arrays
(:func:`owdl_mesh.wire.unpack_array`: dtype, shape, NaN) by the handler that knows the
expected width.

The hot path builds no pydantic model: a localize request and a ``data``/``end``/``last``
frame whose every field is exactly what the schema asks for are checked by plain code
and become the plain :class:`Request`, :class:`LocalizeBody` and frame dataclasses; a
near miss meets the pydantic schema, which says what is wrong in the same words as for
every other request. Transfer, card and receipt bodies (:class:`TransferBody`, ...) and
error frames stay pydantic models.
"""

from __future__ import annotations

import hashlib
import re
import reprlib
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from owdl_mesh import wire
from owdl_mesh.errors import (
    ConfigError,
    DecodeError,
    OversizeError,
    OwdlError,
    VersionError,
    error_for_code,
)
from owdl_mesh.spec import (
    ID_PATTERN,
    KINDS,
    MAX_PARAMS_BYTES,
    MAX_SOURCE_BYTES,
    OPS,
    PROTO,
    PROTOCOL_VERSION,
    WIRE_VERSIONS,
    is_id,
)
from owdl_mesh.transfer.budget import Budget

__all__ = [
    "PROTO", "PROTOCOL_VERSION", "OPS", "ID_PATTERN", "MAX_REQUEST_BYTES", "CHUNK_BYTES",
    "MAX_SMALL_RESULT", "REPLY_SLACK", "remote_error", "make_request",
    "LocalizeBody", "TransferBody", "CardBody", "ReceiptBody", "Request", "DataFrame", "EndFrame",
    "LastFrame", "ErrorFrame", "decode_request", "encode_request", "encode_result", "error_frame",
    "decode_frame", "Assembler", "params_bytes", "request_bytes",
]

#: Default cap on one request payload on the teacher (a 1024×100 float32 batch is 400 KiB;
#: a questioner source is at most 256 KiB).
MAX_REQUEST_BYTES = 8 * 1024 * 1024
#: Bytes of the result document per ``data`` frame.
CHUNK_BYTES = 1024 * 1024
#: Result documents other than sample sets are small; this caps them on the student.
MAX_SMALL_RESULT = 64 * 1024 * 1024
#: Encoding overhead allowed on top of a granted ``max_reply_bytes`` (metadata, framing).
REPLY_SLACK = 64 * 1024

_Id = Annotated[str, Field(pattern=ID_PATTERN)]
# Literal types must be spelled out for type checkers; they are tied to spec here, once.
_Proto = Literal["owdl"]
_V = Literal[1, 2]
_Op = Literal["localize", "transfer", "card", "receipt"]
if not (get_args(_Proto) == (PROTO,) and get_args(_V) == WIRE_VERSIONS and get_args(_Op) == OPS
        and WIRE_VERSIONS[0] == PROTOCOL_VERSION):
    raise AssertionError("envelope literals out of step with owdl_mesh.spec")  # checked under -O too
_STRICT = ConfigDict(extra="forbid", frozen=True, strict=True, arbitrary_types_allowed=True)


@dataclass(frozen=True, slots=True)
class LocalizeBody:
    """``x``: an array map (float32 ``(n, N)``, checked by the handler: its ``data`` may be
    a read-only view of the request payload); ``kind`` to answer in (one of ``KINDS``)."""

    x: dict[str, Any]
    kind: str


class _LocalizeSchema(BaseModel):
    """The schema of a localize body that is not exactly right (its refusal's wording)."""

    model_config = _STRICT
    x: dict[str, Any]
    kind: str

    @field_validator("kind")
    @classmethod
    def _kind(cls, v: str) -> str:
        if v not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)} (got {v!r})")
        return v


class TransferBody(BaseModel):
    """A questioner program, the requested budget and the run's parameters.

    ``transfer_id`` is chosen by the student and recorded by both ledgers (the join key of
    reconciliation). ``budget`` is a full or partial :class:`Budget` map; missing fields take
    Budget's defaults, then the teacher clamps.
    """

    model_config = _STRICT
    transfer_id: _Id
    questioner_source: str
    budget: Budget
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    params: Annotated[dict[str, int | float | str | bool | bytes], Field(max_length=64)] = {}
    codec: Annotated[str, Field(max_length=32)] = "plain"
    #: How long the student waits for the reply, seconds from sending (feature ``deadline``):
    #: a request still queued past it is dropped, and the run gets at most what is left.
    deadline_s: Annotated[float, Field(gt=0, le=86400, allow_inf_nan=False)] | None = None
    #: The last chunk of the student token the sending session holds (feature ``token``):
    #: the teacher cancels the transfer when ``owdl/<fleet>/<requester>/student/<token>``
    #: goes away, and for nothing else. Absent: the transfer is not cancelled.
    student_token: _Id | None = None

    @field_validator("questioner_source")
    @classmethod
    def _source_size(cls, v: str) -> str:
        # characters can be up to 4 bytes: the limit is in bytes, as the static check counts
        if len(v) > MAX_SOURCE_BYTES or len(v.encode("utf-8", "surrogatepass")) > MAX_SOURCE_BYTES:
            raise ValueError(f"questioner source is larger than {MAX_SOURCE_BYTES} bytes of UTF-8")
        return v

    @field_validator("budget", mode="before")
    @classmethod
    def _budget(cls, v: Any) -> Budget:
        if isinstance(v, Budget):
            return v
        try:
            return Budget.from_dict(v)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None


class CardBody(BaseModel):
    """The body of a ``card`` request: empty (any field is rejected)."""

    model_config = _STRICT


class ReceiptBody(BaseModel):
    """A delivery receipt: the student has the reply of ``transfer_id`` whose sample set has
    sha256 ``reply_sha256`` (lowercase hex), checked and recorded in its ledger (§4.5)."""

    model_config = _STRICT
    transfer_id: _Id
    reply_sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


_BODIES: dict[str, type[BaseModel]] = {"localize": _LocalizeSchema, "transfer": TransferBody,
                                       "card": CardBody, "receipt": ReceiptBody}


@dataclass(frozen=True, slots=True)
class Request:
    """A decoded, validated request (see the module docstring); build one with
    :func:`decode_request` or :func:`make_request`, which check every field."""

    proto: str
    v: int
    op: str
    request_id: str
    requester: str
    body: LocalizeBody | TransferBody | CardBody | ReceiptBody

    def body_dict(self) -> dict[str, Any]:
        """The body as the handlers' plain map: its fields, the budget of a transfer as
        :meth:`Budget.to_dict <owdl_mesh.transfer.budget.Budget.to_dict>` gives it.
        """
        if isinstance(self.body, LocalizeBody):
            return {"x": self.body.x, "kind": self.body.kind}
        d = self.body.model_dump()
        if isinstance(self.body, TransferBody):
            d["budget"] = self.body.budget.to_dict()
        return d


class _RequestSchema(BaseModel):
    """The envelope's schema (the body is checked before, by its op's schema)."""

    model_config = _STRICT
    proto: _Proto
    v: _V
    op: _Op
    request_id: _Id
    requester: _Id
    body: Any


def _pydantic_message(exc: ValidationError, what: str) -> str:
    parts = []
    for err in exc.errors()[:4]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(root)"
        parts.append(f"{loc}: {err.get('msg')}")
    more = f" (+{exc.error_count() - 4} more)" if exc.error_count() > 4 else ""
    return f"{what} does not match the schema: {'; '.join(parts)}{more}"


def _check_version(obj: Any, what: str) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise DecodeError(f"{what} must be a msgpack map (got {type(obj).__name__})")
    if obj.get("proto") != PROTO:
        raise DecodeError(f"{what}: proto must be {PROTO!r} (got {_short(obj.get('proto'))})")
    if "v" not in obj:
        raise DecodeError(f"{what} has no protocol version 'v' (this peer speaks {_SPOKEN})")
    v = obj["v"]
    if type(v) is not int:  # 1.0 and True are not versions
        raise DecodeError(f"{what}: v must be an integer version (got {_short(v)})")
    if v not in WIRE_VERSIONS:
        raise VersionError(f"{what}: protocol version {v} is not supported "
                           f"(this peer speaks {_SPOKEN})")
    return obj


_SPOKEN = " and ".join(f"v{v}" for v in WIRE_VERSIONS)


def _short(value: Any) -> str:
    """``repr(value)`` for a message, bounded in depth and length (values here are a stranger's)."""
    return _REPR.repr(value)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother = 3, 40, 40


def decode_request(payload: bytes | None, *, max_bytes: int = MAX_REQUEST_BYTES) -> Request:
    """Decode and validate a request payload; raises a :class:`WireError` subclass.

    A large localize batch is not copied: its ``x["data"]`` is a read-only view of
    ``payload`` (:func:`owdl_mesh.wire.unpackb_views`), which the request keeps alive.
    """
    if not payload:
        raise DecodeError("request has no payload (expected an owdl request envelope)")
    obj = _check_version(wire.unpackb_views(payload, max_bytes=max_bytes, what="request"),
                         "request")
    return _validate_request(obj)


def params_bytes(params: Any) -> int:
    """The size of a transfer's parameter map: the bytes of its msgpack encoding."""
    return len(wire.packb(params)) if params else 0


def request_bytes(source: str, params: Any) -> int:
    """What a transfer request carries besides its budget, in bytes: the questioner source
    (UTF-8) plus its parameters (:func:`params_bytes`). Both ledgers record it
    (``request_bytes``) and a teacher's window charges it as bytes (protocol.md §4.3)."""
    return len(source.encode("utf-8", "surrogatepass")) + params_bytes(params)


def _check_params_size(obj: dict[str, Any]) -> None:
    """Refuse a transfer whose parameters pass :data:`MAX_PARAMS_BYTES`, before the schema
    (the cost of a refusal stays that of measuring the map once)."""
    body = obj.get("body")
    params = body.get("params") if isinstance(body, dict) else None
    if isinstance(params, dict) and params:
        n = params_bytes(params)
        if n > MAX_PARAMS_BYTES:
            raise OversizeError(f"transfer parameters of {n} bytes exceed the cap of "
                                f"{MAX_PARAMS_BYTES} bytes (the card's max_params_bytes)")


def _validate_request(obj: dict[str, Any]) -> Request:
    op = obj.get("op")
    if not isinstance(op, str) or op not in _BODIES:
        raise DecodeError(f"request op must be one of {', '.join(OPS)} (got {_short(op)})")
    if op == "transfer":
        _check_params_size(obj)
    fast = _fast_localize(obj) if op == "localize" else None
    if fast is not None:
        return fast
    try:
        body: Any = _BODIES[op].model_validate(obj.get("body", {}))
        env = _RequestSchema.model_validate({**obj, "body": body})
    except ValidationError as exc:
        raise DecodeError(_pydantic_message(exc, f"{op} request")) from None
    if isinstance(body, _LocalizeSchema):
        body = LocalizeBody(x=body.x, kind=body.kind)
    return Request(proto=env.proto, v=env.v, op=env.op, request_id=env.request_id,
                   requester=env.requester, body=body)


_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_REQUEST_KEYS = frozenset(f.name for f in fields(Request))
_LOCALIZE_KEYS = frozenset(f.name for f in fields(LocalizeBody))


def _fast_localize(obj: dict[str, Any]) -> Request | None:
    """The localize hot path: a request whose every field is exactly what the schema asks
    for is checked here, by plain code, and built without pydantic (``None``: let the
    schema judge it). ``proto`` and ``v`` were checked before (:func:`_check_version`).

    Only exact types pass here (``str``, a ``dict`` for ``x``); anything else, however
    close, goes through the full schema and gets its error message from there.
    """
    body = obj.get("body")
    if (obj.keys() != _REQUEST_KEYS or type(body) is not dict or body.keys() != _LOCALIZE_KEYS
            or type(body["x"]) is not dict or type(body["kind"]) is not str
            or body["kind"] not in KINDS or not is_id(obj["request_id"])
            or not is_id(obj["requester"])):
        return None
    return Request(proto=PROTO, v=obj["v"], op="localize", request_id=obj["request_id"],
                   requester=obj["requester"], body=LocalizeBody(x=body["x"], kind=body["kind"]))


def make_request(op: str, *, request_id: str, requester: str, body: dict[str, Any]) -> Request:
    """Validate a request as the teacher will (the student side of :func:`decode_request`)."""
    return _validate_request({"proto": PROTO, "v": PROTOCOL_VERSION, "op": op,
                              "request_id": request_id, "requester": requester, "body": body})


def encode_request(op: str, *, request_id: str, requester: str, body: dict[str, Any],
                   v: int = 1) -> bytes:
    """Build and validate a request payload: a bad request fails here, not remotely.

    ``v = 2`` asks for a wire v2 reply stream: only for a teacher whose card lists ``wire2``
    (an older one refuses it with ``wire.version``)."""
    if v not in WIRE_VERSIONS:
        raise ConfigError(f"wire version must be one of {WIRE_VERSIONS} (got {v!r})")
    make_request(op, request_id=request_id, requester=requester, body=body)
    # joined once from its chunks: a localize batch lent by pack_array(view=True) is copied
    # into the payload and nowhere else
    return b"".join(wire.packb_parts({"proto": PROTO, "v": v, "op": op, "request_id": request_id,
                                      "requester": requester, "body": body}))


# -- reply frames -----------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class DataFrame:
    """Reply frame ``data``: chunk ``seq`` (from 0) of the result document's bytes (a view of
    the frame's payload when large)."""

    proto: str
    v: int
    request_id: str
    type: Literal["data"]
    seq: int
    data: bytes | memoryview


@dataclass(frozen=True, slots=True)
class EndFrame:
    """Reply frame ``end``: the stream had ``parts`` data frames of ``nbytes`` bytes in all,
    whose concatenation has sha256 ``sha256`` (lowercase hex).
    """

    proto: str
    v: int
    request_id: str
    type: Literal["end"]
    parts: int
    nbytes: int
    sha256: str


@dataclass(frozen=True, slots=True)
class LastFrame:
    """Wire v2's closing frame: the document's last slice and its checksum in one reply."""

    proto: str
    v: int
    request_id: str
    type: Literal["last"]
    seq: int
    data: bytes | memoryview
    parts: int
    nbytes: int
    sha256: str


class _DataSchema(BaseModel):
    """The schema of a ``data`` frame that is not exactly right (its refusal's wording)."""

    model_config = _STRICT
    proto: _Proto
    v: _V
    request_id: _Id
    type: Literal["data"]
    seq: Annotated[int, Field(ge=0)]
    data: bytes


class _EndSchema(BaseModel):
    """The schema of an ``end`` frame that is not exactly right."""

    model_config = _STRICT
    proto: _Proto
    v: _V
    request_id: _Id
    type: Literal["end"]
    parts: Annotated[int, Field(ge=0)]
    nbytes: Annotated[int, Field(ge=0)]
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class _LastSchema(BaseModel):
    """The schema of a ``last`` frame that is not exactly right."""

    model_config = _STRICT
    proto: _Proto
    v: Literal[2]
    request_id: _Id
    type: Literal["last"]
    seq: Annotated[int, Field(ge=0)]
    data: bytes
    parts: Annotated[int, Field(ge=1)]
    nbytes: Annotated[int, Field(ge=0)]
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class ErrorFrame(BaseModel):
    """Reply frame ``error``: the request failed with stable ``code`` and ``message``; it ends
    the stream. ``request_id`` is not checked against the id pattern, so a refusal of a
    malformed request can still name what it got.
    """

    model_config = _STRICT
    proto: _Proto
    v: _V
    request_id: str
    type: Literal["error"]
    code: Annotated[str, Field(max_length=64)]
    message: Annotated[str, Field(max_length=4096)]
    detail: dict[str, Any] = {}

    def to_exception(self, teacher: str) -> OwdlError:
        """The exception this frame stands for (its code's class), message prefixed by ``teacher``."""
        return remote_error(self.code, self.message, self.detail, teacher)


def remote_error(code: str, message: str, detail: dict[str, Any], teacher: str) -> OwdlError:
    """The student-side exception for a teacher's refusal ``code`` (``exc.detail`` = ``detail``)."""
    exc = error_for_code(code, f"{teacher}: {message}")
    exc.detail = dict(detail)
    return exc


Frame = DataFrame | EndFrame | LastFrame | ErrorFrame
_SCHEMAS: dict[str, type[BaseModel]] = {"data": _DataSchema, "end": _EndSchema,
                                        "last": _LastSchema, "error": ErrorFrame}
_PLAIN: dict[str, type[DataFrame] | type[EndFrame] | type[LastFrame]] = {
    "data": DataFrame, "end": EndFrame, "last": LastFrame}
_DATA_KEYS = frozenset(f.name for f in fields(DataFrame))
_END_KEYS = frozenset(f.name for f in fields(EndFrame))
_LAST_KEYS = frozenset(f.name for f in fields(LastFrame))
_BYTES = (bytes, memoryview)


def _fast_frame(obj: dict[str, Any]) -> DataFrame | EndFrame | LastFrame | None:
    """The data/end/last hot path (one or two per reply), plain code: exact fields and types
    become the frame's dataclass; anything else returns ``None`` and meets the schema.
    ``proto`` and ``v`` were checked before (:func:`_check_version`)."""
    kind = obj.get("type")
    if (kind == "last" and obj.keys() == _LAST_KEYS and obj["v"] == 2 and is_id(obj["request_id"])
            and type(obj["seq"]) is int and obj["seq"] >= 0 and type(obj["data"]) in _BYTES
            and type(obj["parts"]) is int and obj["parts"] == obj["seq"] + 1
            and type(obj["nbytes"]) is int and obj["nbytes"] >= 0
            and type(obj["sha256"]) is str and _HEX64.fullmatch(obj["sha256"])):
        return LastFrame(**obj)
    if (kind == "data" and obj.keys() == _DATA_KEYS and is_id(obj["request_id"])
            and type(obj["seq"]) is int and obj["seq"] >= 0 and type(obj["data"]) in _BYTES):
        return DataFrame(**obj)
    if (kind == "end" and obj.keys() == _END_KEYS and obj["v"] == 1 and is_id(obj["request_id"])
            and type(obj["parts"]) is int and obj["parts"] >= 0 and type(obj["nbytes"]) is int
            and obj["nbytes"] >= 0 and type(obj["sha256"]) is str and _HEX64.fullmatch(obj["sha256"])):
        return EndFrame(**obj)
    return None


def _framed(head: dict[str, Any], data: list[bytes | memoryview], nbytes: int,
            tail: dict[str, Any]) -> bytes:
    """``packb({**head, "data": b"".join(data), **tail})``, joined once: the document's
    chunks (an answer's array among them) are copied into the frame and nowhere else."""
    n = len(head) + 1 + len(tail)  # fewer than 16 keys: one-byte fixmap headers throughout
    pieces: list[bytes | memoryview] = [bytes((0x80 | n,)), wire.packb(head)[1:], b"\xa4data",
                                        _bin_header(nbytes), *data]
    if tail:
        pieces.append(wire.packb(tail)[1:])
    return b"".join(pieces)


def _bin_header(n: int) -> bytes:
    if n < 0x100:
        return bytes((0xc4, n))
    if n < 0x10000:
        return b"\xc5" + n.to_bytes(2, "big")
    return b"\xc6" + n.to_bytes(4, "big")


def encode_result(request_id: str, doc: Any, *, chunk_bytes: int = CHUNK_BYTES,
                  v: int = 1) -> Iterator[bytes]:
    """The frames of a successful reply: ``data`` slices of ``packb(doc)``, then ``end`` (v1);
    or, for ``v = 2``, ``data`` slices but the last, then a ``last`` frame that carries the
    final slice with the part count, byte count and sha256 (one frame for a document of at
    most ``chunk_bytes``).

    A document that fits one frame is never joined on its own: its chunks
    (:func:`owdl_mesh.wire.packb_parts`, large buffers such as ``pack_array(y, view=True)``
    uncopied) are hashed in place and copied once, into the frame.
    """
    if v not in WIRE_VERSIONS:
        raise ConfigError(f"wire version must be one of {WIRE_VERSIONS} (got {v!r})")
    chunks = wire.packb_parts(doc)
    nbytes = sum(len(c) for c in chunks)  # packb_parts' views are of bytes ("B"): len = bytes
    digest = hashlib.sha256()
    for c in chunks:
        digest.update(c)
    sha = digest.hexdigest()
    head = {"proto": PROTO, "v": v, "request_id": request_id}
    if nbytes <= chunk_bytes:  # one data slice: the common case, every localize answer
        if v == 2:
            yield _framed({**head, "type": "last", "seq": 0}, chunks, nbytes,
                          {"parts": 1, "nbytes": nbytes, "sha256": sha})
        else:
            yield _framed({**head, "type": "data", "seq": 0}, chunks, nbytes, {})
            yield wire.packb({**head, "type": "end", "parts": 1, "nbytes": nbytes, "sha256": sha})
        return
    blob = memoryview(b"".join(chunks))
    n = -(-nbytes // chunk_bytes)
    for seq in range(n):
        part = blob[seq * chunk_bytes:(seq + 1) * chunk_bytes]
        if v == 2 and seq == n - 1:
            yield wire.packb({**head, "type": "last", "seq": seq, "data": part, "parts": n,
                              "nbytes": nbytes, "sha256": sha})
        else:
            yield wire.packb({**head, "type": "data", "seq": seq, "data": part})
    if v == 1:
        yield wire.packb({**head, "type": "end", "parts": n, "nbytes": nbytes, "sha256": sha})


def error_frame(request_id: str, exc: OwdlError, detail: dict[str, Any] | None = None) -> bytes:
    """An ``error`` frame for ``exc`` (its stable code and message)."""
    return wire.packb({"proto": PROTO, "v": PROTOCOL_VERSION, "request_id": request_id or "-",
                       "type": "error", "code": exc.code, "message": str(exc)[:4096],
                       "detail": detail or {}})


def decode_frame(payload: bytes, *, max_bytes: int) -> Frame:
    """Decode one reply frame; raises a :class:`WireError` subclass.

    A large ``data``/``last`` frame's ``data`` is a read-only view of ``payload``
    (:func:`owdl_mesh.wire.unpackb_views`), not a copy."""
    obj = _check_version(wire.unpackb_views(payload, max_bytes=max_bytes, what="reply frame"),
                         "reply frame")
    fast = _fast_frame(obj)
    if fast is not None:
        return fast
    kind = obj.get("type")
    if kind not in _SCHEMAS:
        raise DecodeError(f"reply frame type must be data, end, last or error (got {kind!r})")
    if kind == "end" and obj["v"] != 1:
        raise DecodeError("an end frame is wire v1 (a v2 stream closes with its last frame)")
    if kind != "error":  # a near miss: the schema says what is off (it wants bytes, not views)
        obj = {k: bytes(v) if isinstance(v, memoryview) else v for k, v in obj.items()}
    try:
        frame = _SCHEMAS[kind].model_validate(obj)
    except ValidationError as exc:
        raise DecodeError(_pydantic_message(exc, f"{kind} frame")) from None
    if isinstance(frame, ErrorFrame):
        return frame
    if isinstance(frame, _LastSchema) and frame.parts != frame.seq + 1:
        raise DecodeError(f"last frame {frame.seq} says the stream has {frame.parts} parts")
    return _PLAIN[kind](**obj)


class Assembler:
    """Reassembles one reply stream; :meth:`result` says how the stream ended.

    Parameters
    ----------
    request_id: the id the frames must carry (frames of other requests are an error).
    max_bytes: cap on the whole result document (checked as data arrives).
    v: the request's envelope version; data frames must carry it (an ``error`` frame may be
        of either version: a teacher that could not read the request answers v1).
    """

    def __init__(self, request_id: str, *, max_bytes: int, v: int = 1) -> None:
        self.request_id = request_id
        self.max_bytes = max_bytes
        self.v = v
        self._parts: dict[int, bytes | memoryview] = {}
        self._size = 0
        self.end: EndFrame | LastFrame | None = None
        self.error: ErrorFrame | None = None
        self.frames = 0

    def add(self, frame: Frame) -> None:
        """Take the next frame of the stream (data frames in any order; wire v2's ``last``
        frame is a data frame that also ends the stream).

        Raises :class:`~owdl_mesh.errors.DecodeError` for a frame of another request (an error
        frame is taken whatever its id), a frame after ``end``/``last`` or ``error``, a frame of
        another wire version than the request's, or a data frame repeated, and
        :class:`~owdl_mesh.errors.OversizeError` once the data exceed ``max_bytes``.
        """
        self.frames += 1
        if frame.request_id != self.request_id and not isinstance(frame, ErrorFrame):
            raise DecodeError(f"frame for request {frame.request_id!r} in the stream of "
                              f"{self.request_id!r}")
        if self.end is not None or self.error is not None:
            raise DecodeError("frame after the end of the stream")
        if not isinstance(frame, ErrorFrame) and frame.v != self.v:
            raise DecodeError(f"a v{frame.v} {frame.type} frame in the reply to a v{self.v} request")
        if isinstance(frame, ErrorFrame):
            self.error = frame
        elif isinstance(frame, EndFrame):
            self.end = frame
        else:
            if frame.seq in self._parts:
                raise DecodeError(f"data frame {frame.seq} arrived twice")
            self._size += len(frame.data)
            if self._size > self.max_bytes:
                raise OversizeError(f"reply exceeds the cap of {self.max_bytes} bytes")
            self._parts[frame.seq] = frame.data
            if isinstance(frame, LastFrame):
                self.end = frame

    def document(self, *, views: bool = False) -> Any:
        """The decoded result document of a stream closed by ``end`` (checked whole).

        With ``views``, its large bins are read-only views of the frames' payloads
        (:func:`owdl_mesh.wire.unpackb_views`: a localize answer's array is never copied);
        without, ``bytes``, as a schema that wants bytes (a transfer reply) needs.
        """
        end = self.end
        if end is None:
            raise DecodeError("stream has no end frame")
        if sorted(self._parts) != list(range(end.parts)):
            raise DecodeError(f"stream has data frames {sorted(self._parts)[:8]}, end frame "
                              f"says {end.parts}")
        blob = self._parts[0] if end.parts == 1 else b"".join(self._parts[i] for i in range(end.parts))
        if len(blob) != end.nbytes or hashlib.sha256(blob).hexdigest() != end.sha256:
            raise DecodeError(f"reassembled reply of {len(blob)} bytes does not match the end "
                              f"frame ({end.nbytes} bytes, sha256 {end.sha256[:12]}…)")
        if views:
            return wire.unpackb_views(blob, max_bytes=self.max_bytes, what="result document")
        return wire.unpackb(blob, max_bytes=self.max_bytes, what="result document")
