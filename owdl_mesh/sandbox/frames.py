"""Frames between the host and a questioner child: a 4-byte length, then one msgpack map.

::

    +----------------+-----------------------------------------+
    | u32 big-endian | msgpack map (owdl_mesh.wire), ``t`` = type |
    | payload length | arrays as {dtype, shape, data}          |
    +----------------+-----------------------------------------+

The reader checks the length against its cap *before* allocating the payload buffer;
payloads are decoded with :func:`owdl_mesh.wire.unpackb` (strict, no extension types, no
pickle). Both sides validate every field they read.

Child → host: ``ready`` (layers, notes), ``ask`` (x), ``replay`` (cls, n), ``result``
(selection), ``error`` (code, message). Host → child: ``start`` (the program and what the
handle shows), ``answer`` (y, left), ``replay`` (ids, x, y), ``refused`` (code, message).
"""

from __future__ import annotations

import struct
from typing import Any

from owdl_mesh import wire

__all__ = ["HEADER", "MAX_CHILD_FRAME", "encode", "payload_length"]

HEADER = struct.Struct("!I")
#: Cap on frames the child accepts from the host (the host is trusted; this guards bugs).
MAX_CHILD_FRAME = 256 * 1024 * 1024


def encode(obj: dict[str, Any]) -> bytes:
    """One frame: header + msgpack payload."""
    body = wire.packb(obj)
    return HEADER.pack(len(body)) + body


def payload_length(header: bytes | bytearray | memoryview) -> int:
    """The payload length announced by a 4-byte header."""
    length: int = HEADER.unpack(bytes(header))[0]
    return length
