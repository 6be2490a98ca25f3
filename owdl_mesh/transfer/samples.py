"""The reply of a transfer: a :class:`SampleSet`, and its wire codecs.

A sample set holds what crosses the inter-robot channel (KT cost = ``len(samples)``):

===========  ==============================  ==========================================
field        dtype / shape                   meaning
===========  ==============================  ==========================================
``x``        float32 ``(n, N)``              the question (an RRF vector)
``y``        per ``kind`` (see below)        the teacher's answer to it, from its record
``cls``      int64 ``(n,)``                  the class the sample stands for
``source``   uint8 ``(n,)``                  0 = asked question (history), 1 = replay
``kind``     str                             ``probs`` | ``ranks`` | ``label``
===========  ==============================  ==========================================

``y`` is float32 ``(n, C)`` for ``probs``, int32 ``(n, r)`` for ``ranks``, int32 ``(n,)``
for ``label`` (:mod:`owdl_mesh.localizers.base`).

Codecs: :data:`CODECS` is built here, explicitly, from the built-in codecs: ``plain``
(this module: msgpack, arrays as dtype + shape + bytes) and ``compact`` / ``compact8``
(:mod:`owdl_mesh.transfer.codec_compact`, which works on arrays and never imports this
module); :func:`register_codec` adds a user's codec. Codecs are negotiated per transfer by
name. The header every codec shares is :mod:`owdl_mesh.transfer.codec_header`.
:meth:`SampleSet.count_bytes` runs the very encoder that serialises the reply, so budgets,
ledgers and benchmarks count the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError
from owdl_mesh.localizers.base import validate_answers
from owdl_mesh.transfer.budget import KINDS
from owdl_mesh.transfer.codec_compact import decode_compact_fields, encode_compact
from owdl_mesh.transfer.codec_header import SAMPLESET_FORMAT, check_header, header

__all__ = ["SampleSet", "Codec", "CODECS", "register_codec", "SAMPLESET_FORMAT"]


@dataclass(frozen=True)
class SampleSet:
    """Samples returned by a teacher. Validated on construction (shapes, dtypes, NaN)."""

    x: np.ndarray
    y: np.ndarray
    cls: np.ndarray
    source: np.ndarray
    kind: str
    n_classes: int

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise DecodeError(f"sample set kind must be one of {KINDS} (got {self.kind!r})")
        x = np.asarray(self.x)
        if x.ndim != 2 or not np.issubdtype(x.dtype, np.floating):
            raise DecodeError(f"samples.x must be a float (n, N) array (got {x.dtype} {x.shape})")
        if not np.isfinite(x).all():
            raise DecodeError("samples.x contains NaN or infinite values")
        n = x.shape[0]
        if not isinstance(self.n_classes, int) or self.n_classes <= 0:
            raise DecodeError(f"n_classes must be a positive int (got {self.n_classes!r})")
        try:
            y = validate_answers(self.y, self.kind, n, self.n_classes,
                                 rank_depth=self.n_classes)
        except Exception as exc:  # DataError → DecodeError with the field named
            raise DecodeError(f"samples.y: {exc}") from None
        cls = np.asarray(self.cls)
        if cls.shape != (n,) or not np.issubdtype(cls.dtype, np.integer):
            raise DecodeError(f"samples.cls must be int ({n},) (got {cls.dtype} {cls.shape})")
        if n and (cls.min() < 0 or cls.max() >= self.n_classes):
            raise DecodeError(f"samples.cls must be class ids in 0..{self.n_classes - 1}")
        src = np.asarray(self.source)
        if src.shape != (n,) or not np.isin(src, (0, 1)).all():
            raise DecodeError(f"samples.source must be ({n},) of 0/1 (got {src.shape})")
        object.__setattr__(self, "x", np.ascontiguousarray(x, dtype=np.float32))
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "cls", np.ascontiguousarray(cls, dtype=np.int64))
        object.__setattr__(self, "source", np.ascontiguousarray(src, dtype=np.uint8))

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def n_inputs(self) -> int:
        """Columns of ``x``: the feature dimension of the questions."""
        return int(self.x.shape[1])

    def per_class_counts(self) -> dict[int, int]:
        """Samples per class the set stands for (``{class: count}``, sorted)."""
        u, c = np.unique(self.cls, return_counts=True)
        return {int(a): int(b) for a, b in zip(u, c)}

    @classmethod
    def empty(cls, kind: str, n_inputs: int, n_classes: int, rank_depth: int = 10) -> SampleSet:
        """A set of no samples of ``kind``, shaped for ``n_inputs`` features and
        ``n_classes`` classes (``rank_depth`` columns for ranks).
        """
        yshape = {"probs": (0, n_classes), "ranks": (0, rank_depth), "label": (0,)}[kind]
        ydt = np.float32 if kind == "probs" else np.int32
        return cls(np.zeros((0, n_inputs), np.float32), np.zeros(yshape, ydt),
                   np.zeros(0, np.int64), np.zeros(0, np.uint8), kind, n_classes)

    @classmethod
    def concat(cls, parts: list[SampleSet]) -> SampleSet:
        """The sets of ``parts`` one after another (kind and class count of the first).

        Raises :class:`~owdl_mesh.errors.DecodeError` for no parts or parts of different kinds.
        """
        if not parts:
            raise DecodeError("cannot concatenate zero sample sets")
        kinds = {p.kind for p in parts}
        if len(kinds) != 1:
            raise DecodeError(f"cannot concatenate sample sets of kinds {sorted(kinds)}")
        return cls(np.concatenate([p.x for p in parts]), np.concatenate([p.y for p in parts]),
                   np.concatenate([p.cls for p in parts]), np.concatenate([p.source for p in parts]),
                   parts[0].kind, parts[0].n_classes)

    def select(self, index: np.ndarray) -> SampleSet:
        """The samples at ``index`` (an index array or boolean mask over the rows), a new set."""
        return SampleSet(self.x[index], self.y[index], self.cls[index], self.source[index],
                         self.kind, self.n_classes)

    # -- codecs ------------------------------------------------------------------------
    def encode(self, codec: str = "plain") -> bytes:
        """Serialise with the named codec (see :data:`CODECS`)."""
        return _codec(codec).encode(self)

    def count_bytes(self, codec: str = "plain") -> int:
        """Exact size of :meth:`encode` with the same codec (the same code path)."""
        return len(self.encode(codec))

    @classmethod
    def decode(cls, buf: bytes, *, max_bytes: int = wire.DEFAULT_MAX_BYTES,
               n_inputs: int | None = None) -> SampleSet:
        """Decode a sample set written by any registered codec (named in the payload).

        Rejects oversize input before parsing, unknown codecs, bad dtypes/shapes, NaN,
        and (when given) a question width other than ``n_inputs``.
        """
        obj = wire.unpackb(buf, max_bytes=max_bytes, what="sample set")
        if not isinstance(obj, dict) or obj.get("format") != SAMPLESET_FORMAT:
            raise DecodeError(f"not a sample set (expected format {SAMPLESET_FORMAT!r})")
        name = obj.get("codec")
        if not isinstance(name, str) or name not in CODECS:
            raise DecodeError(f"unknown sample-set codec {name!r} (known: {', '.join(sorted(CODECS))})")
        s = CODECS[name].decode(obj)
        if n_inputs is not None and s.n_inputs != n_inputs:
            raise DecodeError(f"samples.x must have {n_inputs} columns (got {s.n_inputs})")
        return s


@dataclass(frozen=True)
class Codec:
    """A named sample-set encoding. ``decode`` receives the already-parsed msgpack map."""

    name: str
    encode: Callable[[SampleSet], bytes]
    decode: Callable[[dict[str, Any]], SampleSet]
    lossless: bool
    description: str


_PLAIN_KEYS = {"format", "codec", "v", "kind", "n_classes", "n", "x", "y", "cls", "source"}


def _plain_encode(s: SampleSet) -> bytes:
    obj = header(s, "plain")
    obj.update(x=wire.pack_array(s.x), y=wire.pack_array(s.y),
               cls=wire.pack_array(s.cls.astype(np.int32)), source=wire.pack_array(s.source))
    return wire.packb(obj)


def _plain_decode(obj: dict[str, Any]) -> SampleSet:
    check_header(obj, _PLAIN_KEYS)
    n, kind = obj["n"], obj["kind"]
    x = wire.unpack_array(obj["x"], "samples.x", dtypes={"<f4"}, ndim=2)
    if x.shape[0] != n:
        raise DecodeError(f"samples.x has {x.shape[0]} rows, header says {n}")
    ydt = {"<f4"} if kind == "probs" else {"<i4"}
    y = wire.unpack_array(obj["y"], "samples.y", dtypes=ydt, ndim=1 if kind == "label" else 2)
    cls = wire.unpack_array(obj["cls"], "samples.cls", dtypes={"<i4"}, shape=(n,))
    src = wire.unpack_array(obj["source"], "samples.source", dtypes={"|u1"}, shape=(n,))
    return SampleSet(x, y, cls, src, kind, obj["n_classes"])


def _compact_decode(obj: dict[str, Any]) -> SampleSet:
    return SampleSet(*decode_compact_fields(obj))


#: Every codec this process encodes and decodes, by name. The built-ins are listed here,
#: once, so any process that imports :class:`SampleSet` knows them all; a user's codec is
#: added with :func:`register_codec`.
CODECS: dict[str, Codec] = {c.name: c for c in (
    Codec("plain", _plain_encode, _plain_decode, lossless=True,
          description="msgpack; float32 x, answers as answered, int32 classes"),
    Codec("compact", lambda s: encode_compact(s, codec="compact"), _compact_decode,
          lossless=False,
          description="k-hot x as class ids; probs as top-10 float16; ranks/label/cls "
                      "as uint ids (lossless except probs)"),
    Codec("compact8", lambda s: encode_compact(s, codec="compact8"), _compact_decode,
          lossless=False,
          description="as compact, probs quantised to 8 bits (|error| <= 1/510)"),
)}


def register_codec(codec: Codec) -> None:
    """Make a user's codec available by name (the built-ins are listed in :data:`CODECS`)."""
    CODECS[codec.name] = codec


def _codec(name: str) -> Codec:
    try:
        return CODECS[name]
    except KeyError:
        raise DecodeError(f"unknown sample-set codec {name!r} (known: {', '.join(sorted(CODECS))})") from None
