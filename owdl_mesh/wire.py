"""The byte level shared by every boundary: msgpack with numpy arrays, strictly decoded.

One encoding is used everywhere bytes cross a trust boundary (sample sets, sandbox frames,
Zenoh envelopes), so byte counts agree between budgets, ledgers and benchmarks.

Arrays travel as a map ``{"dtype": "<f4", "shape": [n, 100], "data": <raw bytes>}``; only
little-endian numeric dtypes of :data:`ALLOWED_DTYPES` are accepted. Never pickle.

Decoding checks sizes *before* allocating: the payload length against a cap, msgpack's own
container limits, then ``prod(shape) * itemsize == len(data)`` before ``np.frombuffer``.
Every failure is a :class:`~owdl_mesh.errors.DecodeError` or
:class:`~owdl_mesh.errors.OversizeError` whose message names the field.
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Iterable
from typing import Any

import msgpack
import numpy as np

from owdl_mesh.errors import DecodeError, OversizeError

__all__ = [
    "ALLOWED_DTYPES", "DEFAULT_MAX_BYTES", "count_objects", "pack_array", "unpack_array", "packb",
    "unpackb",
]

#: dtype strings accepted on the wire (little-endian, fixed size, no objects).
ALLOWED_DTYPES: frozenset[str] = frozenset(
    {"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<i8", "<u8", "<f2", "<f4", "<f8", "|b1"}
)
#: Default cap on one decoded payload (64 MiB).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024


def pack_array(a: np.ndarray) -> dict[str, Any]:
    """Encode an array as ``{"dtype", "shape", "data"}`` (C order, little-endian)."""
    arr = np.ascontiguousarray(a)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    dt = arr.dtype.str
    if dt not in ALLOWED_DTYPES:
        raise DecodeError(f"dtype {arr.dtype} cannot travel on the wire (allowed: "
                          f"{', '.join(sorted(ALLOWED_DTYPES))})")
    return {"dtype": dt, "shape": list(arr.shape), "data": arr.tobytes()}


def unpack_array(
    obj: Any,
    field: str,
    *,
    dtypes: Iterable[str] | None = None,
    ndim: int | None = None,
    shape: tuple[int | None, ...] | None = None,
    finite: bool = True,
    max_elements: int | None = None,
) -> np.ndarray:
    """Decode and validate an array produced by :func:`pack_array`.

    Parameters
    ----------
    obj: the decoded msgpack map.
    field: name used in error messages (``"x"``, ``"samples.y"``, ...).
    dtypes: accepted dtype strings (default: all of :data:`ALLOWED_DTYPES`).
    ndim / shape: required rank / shape (``None`` entries in ``shape`` match any size).
    finite: reject NaN and infinities in floating arrays.
    max_elements: cap on the element count, checked before any allocation.

    Returns a read-only array that views ``obj["data"]`` (no copy).
    """
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise DecodeError(f"{field}: expected an array map with keys dtype, shape, data "
                          f"(got {type(obj).__name__}"
                          f"{' with keys ' + str(sorted(map(str, obj))) if isinstance(obj, dict) else ''})")
    dt, shp, data = obj["dtype"], obj["shape"], obj["data"]
    allowed = ALLOWED_DTYPES if dtypes is None else frozenset(dtypes)
    if not isinstance(dt, str) or dt not in allowed:
        raise DecodeError(f"{field}: dtype must be one of {sorted(allowed)} (got {reprlib.repr(dt)})")
    if (not isinstance(shp, list) or len(shp) > 8
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 2**40 for d in shp)):
        raise DecodeError(f"{field}: shape must be a list of at most 8 non-negative ints "
                          f"(got {reprlib.repr(shp)})")  # bounded: a stranger's value, maybe deep
    if ndim is not None and len(shp) != ndim:
        raise DecodeError(f"{field}: expected {ndim} dimensions (got shape {tuple(shp)})")
    if shape is not None and (len(shp) != len(shape)
                              or any(w is not None and w != d for w, d in zip(shape, shp))):
        want = tuple("*" if w is None else w for w in shape)
        raise DecodeError(f"{field}: expected shape {want} (got {tuple(shp)})")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"{field}: data must be raw bytes (got {type(data).__name__})")
    n = math.prod(shp)
    if max_elements is not None and n > max_elements:
        raise OversizeError(f"{field}: {n} elements exceed the cap of {max_elements}")
    dtype = np.dtype(dt)
    if n * dtype.itemsize != len(data):
        raise DecodeError(f"{field}: shape {tuple(shp)} of {dt} needs {n * dtype.itemsize} bytes "
                          f"(got {len(data)})")
    arr = np.frombuffer(data, dtype=dtype).reshape(shp)
    if finite and dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        raise DecodeError(f"{field}: contains NaN or infinite values")
    return arr


def packb(obj: Any) -> bytes:
    """msgpack-encode ``obj`` (bytes stay bytes; no extension types)."""
    packed: bytes = msgpack.packb(obj, use_bin_type=True)  # msgpack ships no annotations
    return packed


def _map_without_repeats(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[Any] = set()
        for k, _ in pairs:
            if k in seen:
                raise ValueError(f"map repeats key {reprlib.repr(k)}")
            seen.add(k)
    return out


def unpackb(buf: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_BYTES,
            what: str = "payload", max_objects: int | None = None,
            max_len: int | None = None, max_str_bytes: int | None = None) -> Any:
    """Strictly decode one msgpack object of at most ``max_bytes``.

    Rejects trailing data, extension types, non-string map keys, a key repeated within one
    map (msgpack itself would keep the last one silently), and containers larger than the
    payload could honestly hold.

    A peer that knows the shape of what it may send is held to it *before* anything is
    built (a payload of empty maps grows ~70× as Python objects): ``max_objects`` caps the
    values in the whole payload (scanned first, see :func:`count_objects`), ``max_len`` the
    entries of any one map or array, ``max_str_bytes`` the bytes of any one string.
    """
    size = len(buf)
    if size > max_bytes:
        raise OversizeError(f"{what} of {size} bytes exceeds the cap of {max_bytes} bytes")
    if max_objects is not None:
        n = count_objects(buf, max_objects + 1)
        if n > max_objects:
            raise OversizeError(f"{what} holds more than {max_objects} msgpack objects "
                                f"(the most a valid one has)")
    container = size if max_len is None else min(size, max_len)
    try:
        return msgpack.unpackb(
            bytes(buf) if isinstance(buf, memoryview) else buf,
            raw=False,
            strict_map_key=True,
            max_bin_len=size,
            max_str_len=size if max_str_bytes is None else min(size, max_str_bytes),
            max_array_len=container,
            max_map_len=container,
            max_ext_len=0,
            object_pairs_hook=_map_without_repeats,
        )
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError,
            TypeError) as exc:
        raise DecodeError(f"{what} is not valid msgpack ({type(exc).__name__}: {exc})") from None


#: msgpack's type bytes from 0xc0: (bytes of a length field, fixed payload bytes, kind)
#: kind: "" scalar, "b" length-prefixed bytes (str/bin/ext), "a" array, "m" map.
_HEADS: dict[int, tuple[int, int, str]] = {
    0xc0: (0, 0, ""), 0xc1: (0, 0, ""), 0xc2: (0, 0, ""), 0xc3: (0, 0, ""),
    0xc4: (1, 0, "b"), 0xc5: (2, 0, "b"), 0xc6: (4, 0, "b"),
    0xc7: (1, 1, "b"), 0xc8: (2, 1, "b"), 0xc9: (4, 1, "b"),
    0xca: (0, 4, ""), 0xcb: (0, 8, ""),
    0xcc: (0, 1, ""), 0xcd: (0, 2, ""), 0xce: (0, 4, ""), 0xcf: (0, 8, ""),
    0xd0: (0, 1, ""), 0xd1: (0, 2, ""), 0xd2: (0, 4, ""), 0xd3: (0, 8, ""),
    0xd4: (0, 2, ""), 0xd5: (0, 3, ""), 0xd6: (0, 5, ""), 0xd7: (0, 9, ""), 0xd8: (0, 17, ""),
    0xd9: (1, 0, "b"), 0xda: (2, 0, "b"), 0xdb: (4, 0, "b"),
    0xdc: (2, 0, "a"), 0xdd: (4, 0, "a"), 0xde: (2, 0, "m"), 0xdf: (4, 0, "m"),
}


def count_objects(buf: bytes | bytearray | memoryview, limit: int) -> int:
    """How many msgpack values the first object of ``buf`` holds, counting up to ``limit``.

    Walks the type bytes without building anything (strings and bins are skipped by their
    length), so the cost is at most ``limit`` steps whatever the payload. A container counts
    itself plus its entries (a map entry is two values). Stops at ``limit``; a truncated or
    malformed payload returns what was counted, and the decoder then says what is wrong.
    """
    mv = memoryview(buf).cast("B") if not isinstance(buf, (bytes, bytearray)) else buf
    end, pos, pending, count = len(mv), 0, 1, 0
    while pending and count < limit and pos < end:
        b = mv[pos]
        pos += 1
        pending -= 1
        count += 1
        if b <= 0x7f or b >= 0xe0:
            continue
        if b <= 0x8f:
            pending += 2 * (b & 0x0f)
        elif b <= 0x9f:
            pending += b & 0x0f
        elif b <= 0xbf:
            pos += b & 0x1f
        else:
            lw, fixed, kind = _HEADS[b]
            n = int.from_bytes(mv[pos:pos + lw], "big") if lw else 0
            pos += lw + fixed
            if kind == "b":
                pos += n
            elif kind == "a":
                pending += n
            elif kind == "m":
                pending += 2 * n
    return count
