"""Frames between the host and a questioner child: a 4-byte length, then one msgpack map.

::

    +----------------+-----------------------------------------+
    | u32 big-endian | msgpack map (owdl_mesh.wire), ``t`` = type |
    | payload length | arrays as {dtype, shape, data}          |
    +----------------+-----------------------------------------+

The reader checks the length against its cap *before* allocating the payload buffer;
payloads are decoded with :func:`owdl_mesh.wire.unpackb` (strict, no extension types, no
pickle). Both sides validate every field they read. A child's frame is held to the shape of
the largest valid one *before* it is decoded (:data:`CHILD_LIMITS`): a few dozen values,
containers of a few entries, short strings; only an array's ``data`` may be large, and the
frame's byte cap (sized by the budget, in the runner) bounds that.

Child → host: ``ready`` (layers, notes), ``ask`` (x), ``replay`` (cls, n), ``result``
(selection), ``error`` (code, message). Host → child: ``start`` (the program and what the
handle shows), ``answer`` (y, left), ``replay`` (ids, x, y), ``refused`` (code, message).
"""

from __future__ import annotations

import struct
from typing import Any

from owdl_mesh import wire

__all__ = ["CHILD_LIMITS", "HEADER", "MAX_CHILD_FRAME", "encode", "payload_length"]

HEADER = struct.Struct("!I")
#: Cap on frames the child accepts from the host (the host is trusted; this guards bugs).
MAX_CHILD_FRAME = 256 * 1024 * 1024
#: What a frame from the child may hold (keyword arguments of :func:`owdl_mesh.wire.unpackb`).
#: The largest valid frames: ``ready`` (≤ 8 layers, ≤ 12 notes: ~40 values) and ``result``
#: (two arrays: ~20 values); the longest list is a shape (≤ 8) or the layers; the longest
#: string the error message (4,000 characters).
CHILD_LIMITS: dict[str, int] = {"max_objects": 256, "max_len": 32, "max_str_bytes": 16 * 1024}


def encode(obj: dict[str, Any]) -> bytes:
    """One frame: header + msgpack payload."""
    body = wire.packb(obj)
    return HEADER.pack(len(body)) + body


def payload_length(header: bytes | bytearray | memoryview) -> int:
    """The payload length announced by a 4-byte header."""
    length: int = HEADER.unpack(bytes(header))[0]
    return length
