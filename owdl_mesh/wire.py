"""The byte level shared by every boundary: msgpack with numpy arrays, strictly decoded.

One encoding is used everywhere bytes cross a trust boundary (sample sets, sandbox frames,
Zenoh envelopes), so byte counts agree between budgets, ledgers and benchmarks.

Arrays travel as a map ``{"dtype": "<f4", "shape": [n, 100], "data": <raw bytes>}``; only
little-endian numeric dtypes of :data:`ALLOWED_DTYPES` are accepted. Never pickle.

Decoding checks sizes *before* allocating: the payload length against a cap, msgpack's own
container limits, then ``prod(shape) * itemsize == len(data)`` before ``np.frombuffer``.
Every failure is a :class:`~owdl_mesh.errors.DecodeError` or
:class:`~owdl_mesh.errors.OversizeError` whose message names the field.

Large payloads cross without copies where the caller allows it: :func:`unpackb_views`
decodes binary values as read-only views of the payload (an array map's ``data`` then
feeds ``np.frombuffer`` directly), ``pack_array(a, view=True)`` lends the array's memory,
and :func:`packb_parts` encodes large buffers as chunks of their own, so a frame is joined
once from the array's memory. A process that pins
glibc's mmap threshold (:func:`owdl_mesh.mesh.heap.tune_heap`, as the peers do) pays a
fresh mapping, page faults included, for every buffer over 128 KiB: at 400 KiB that is
≈ 0.1 ms a copy, not the 10 µs of the copy itself.
"""

from __future__ import annotations

import math
import reprlib
import struct
from collections.abc import Iterable
from typing import Any

import msgpack
import numpy as np

from owdl_mesh.errors import DecodeError, OversizeError

__all__ = [
    "ALLOWED_DTYPES", "DEFAULT_MAX_BYTES", "VIEW_BYTES", "count_objects", "pack_array",
    "unpack_array", "packb", "packb_parts", "unpackb", "unpackb_views",
]

#: dtype strings accepted on the wire (little-endian, fixed size, no objects).
ALLOWED_DTYPES: frozenset[str] = frozenset(
    {"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<i8", "<u8", "<f2", "<f4", "<f8", "|b1"}
)
#: Default cap on one decoded payload (64 MiB).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
#: Buffers at least this large travel as views and chunks of their own
#: (:func:`pack_array`, :func:`packb_parts`, :func:`unpackb_views`); below it a copy costs
#: less than the Python that avoids it.
VIEW_BYTES = 16 * 1024


def pack_array(a: np.ndarray, *, view: bool = False) -> dict[str, Any]:
    """Encode an array as ``{"dtype", "shape", "data"}`` (C order, little-endian).

    ``data`` is ``bytes``; with ``view``, for an array of at least :data:`VIEW_BYTES`, a
    read-only byte view of the array's memory instead (no copy; :func:`packb` and
    :func:`packb_parts` encode it as the same msgpack bin), for a map packed before the
    array can change.
    """
    arr = np.ascontiguousarray(a)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    dt = arr.dtype.str
    if dt not in ALLOWED_DTYPES:
        raise DecodeError(f"dtype {arr.dtype} cannot travel on the wire (allowed: "
                          f"{', '.join(sorted(ALLOWED_DTYPES))})")
    lend = view and arr.nbytes >= VIEW_BYTES
    data: bytes | memoryview = arr.data.cast("B").toreadonly() if lend else arr.tobytes()
    return {"dtype": dt, "shape": list(arr.shape), "data": data}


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
    # min and max propagate NaN and allocate nothing (np.isfinite makes a mask of the array)
    if finite and dtype.kind == "f" and arr.size and not (
            math.isfinite(arr.min()) and math.isfinite(arr.max())):
        raise DecodeError(f"{field}: contains NaN or infinite values")
    return arr


#: The packer's first buffer. msgpack's own default is 256 KiB: in a process that pins the
#: mmap threshold (the peers) that is a fresh mapping per call, 12 µs for a 30-byte map
#: against 0.4 µs from this; a larger encoding grows the buffer as it goes, as before.
_PACK_BUFFER = 4096


def packb(obj: Any) -> bytes:
    """msgpack-encode ``obj`` (bytes, bytearrays and byte views are bins; no extension types)."""
    packed: bytes = msgpack.Packer(use_bin_type=True, buf_size=_PACK_BUFFER).pack(obj)
    return packed


def packb_parts(obj: Any) -> list[bytes | memoryview]:
    """``packb(obj)`` as chunks, each buffer of at least :data:`VIEW_BYTES` a chunk of its own.

    ``b"".join(packb_parts(obj)) == packb(obj)`` byte for byte; the large buffers are not
    copied, so a caller that frames the encoding (hashes it, joins it into a reply) copies
    an array once instead of once per layer. Maps, lists and tuples that hold a large
    buffer (at most 8 deep) are walked; every other value is packed by msgpack itself.
    """
    holders: set[int] = set()
    if not _find_big(obj, holders, 0):
        return [packb(obj)]
    parts: list[bytes | memoryview] = []
    small: list[bytes] = []
    _pack_into(obj, parts, small, holders)
    if small:
        parts.append(b"".join(small))
    return parts


def _find_big(obj: Any, holders: set[int], depth: int) -> bool:
    """Whether ``obj`` is or holds a large buffer; the ids of the containers that hold one
    go into ``holders`` (one walk, so the encoding below never walks a subtree twice)."""
    if isinstance(obj, (bytes, bytearray)):
        return len(obj) >= VIEW_BYTES
    if isinstance(obj, memoryview):
        return obj.nbytes >= VIEW_BYTES
    if depth >= 8 or not isinstance(obj, (dict, list, tuple)):
        return False
    found = False
    for v in (obj.values() if isinstance(obj, dict) else obj):
        found = _find_big(v, holders, depth + 1) or found  # walk them all: mark every holder
    if found:
        holders.add(id(obj))
    return found


def _head(n: int, fix: int, w16: int) -> bytes:
    """A msgpack length header: ``fix | n`` below 16 entries (maps, lists), else 16 or 32 bits."""
    if fix and n < 16:
        return bytes((fix | n,))
    if n < 0x10000:
        return bytes((w16,)) + n.to_bytes(2, "big")
    return bytes((w16 + 1,)) + n.to_bytes(4, "big")


def _pack_into(obj: Any, parts: list[bytes | memoryview], small: list[bytes],
               holders: set[int]) -> None:
    """Append ``obj``'s encoding: small pieces gather in ``small`` until a large buffer
    flushes them into ``parts`` and follows as a part of its own."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        buf = memoryview(obj)
        if buf.nbytes < VIEW_BYTES:
            small.append(packb(obj))
            return
        if buf.format != "B" or buf.ndim != 1:
            buf = buf.cast("B")
        small.append(_head(buf.nbytes, 0, 0xc5))  # bin 16 or bin 32: at least VIEW_BYTES
        parts.append(b"".join(small))
        small.clear()
        parts.append(buf)
    elif id(obj) not in holders:
        small.append(packb(obj))
    elif isinstance(obj, dict):
        small.append(_head(len(obj), 0x80, 0xde))
        for k, v in obj.items():
            small.append(packb(k))
            _pack_into(v, parts, small, holders)
    else:  # a list or tuple holding a large buffer
        small.append(_head(len(obj), 0x90, 0xdc))
        for v in obj:
            _pack_into(v, parts, small, holders)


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


def unpackb_views(buf: bytes | memoryview, *, max_bytes: int = DEFAULT_MAX_BYTES,
                  what: str = "payload") -> Any:
    """:func:`unpackb`, but a payload of at least :data:`VIEW_BYTES` decodes its binary
    values as read-only views of ``buf`` instead of copies.

    The result compares equal to :func:`unpackb`'s (a view equals the bytes it shows) and
    keeps ``buf`` alive while any view of it does. Only plain payloads are read here (maps
    with string keys, lists, strings, bins, ints, floats, nil, booleans, at most 16 deep);
    anything else, malformed or not, is decoded again by :func:`unpackb`, so every refusal
    is :func:`unpackb`'s, with its message. Below :data:`VIEW_BYTES` it *is* :func:`unpackb`
    (msgpack's C decoder is faster there than any copy it makes).
    """
    size = len(buf)
    if size > max_bytes:
        raise OversizeError(f"{what} of {size} bytes exceeds the cap of {max_bytes} bytes")
    if size >= VIEW_BYTES:
        mv = memoryview(buf)
        if mv.format == "B" and mv.ndim == 1 and mv.contiguous:
            try:
                obj, end = _view(mv.toreadonly(), 0, 0)
                if end == size:
                    return obj
            except (_NotPlain, IndexError, UnicodeDecodeError, struct.error):
                pass
    return unpackb(buf, max_bytes=max_bytes, what=what)


class _NotPlain(Exception):
    """A payload :func:`unpackb_views` leaves to :func:`unpackb` (never escapes this module)."""


_F32 = struct.Struct(">f")
_F64 = struct.Struct(">d")
#: Fixed-width ints from 0xcc: (bytes, signed).
_INTS = {0xcc: (1, False), 0xcd: (2, False), 0xce: (4, False), 0xcf: (8, False),
         0xd0: (1, True), 0xd1: (2, True), 0xd2: (4, True), 0xd3: (8, True)}
#: Length-prefixed heads: (bytes of the length, kind) with kind s(tr), b(in), a(rray), m(ap).
_SIZED = {0xc4: (1, "b"), 0xc5: (2, "b"), 0xc6: (4, "b"), 0xd9: (1, "s"), 0xda: (2, "s"),
          0xdb: (4, "s"), 0xdc: (2, "a"), 0xdd: (4, "a"), 0xde: (2, "m"), 0xdf: (4, "m")}


def _view(mv: memoryview, pos: int, depth: int) -> tuple[Any, int]:  # noqa: PLR0911 - one return per msgpack type family
    """The value at ``pos`` and the position after it; bins are slices of ``mv``.

    Raises :class:`_NotPlain` (or ``IndexError``/``struct.error`` past the end,
    ``UnicodeDecodeError``) for
    anything :func:`unpackb` must judge: the caller then hands the payload to it.
    """
    b = mv[pos]
    pos += 1
    if b < 0x80:
        return b, pos
    if b >= 0xe0:
        return b - 0x100, pos
    if b < 0x90:
        return _view_map(mv, pos, b & 0x0f, depth)
    if b < 0xa0:
        return _view_list(mv, pos, b & 0x0f, depth)
    if b < 0xc0:
        n = b & 0x1f
        if pos + n > len(mv):
            raise _NotPlain
        return str(mv[pos:pos + n], "utf-8"), pos + n
    if b in _SIZED:
        w, kind = _SIZED[b]
        if pos + w > len(mv):
            raise _NotPlain
        n = int.from_bytes(mv[pos:pos + w], "big")
        pos += w
        if kind == "m":
            return _view_map(mv, pos, n, depth)
        if kind == "a":
            return _view_list(mv, pos, n, depth)
        if pos + n > len(mv):
            raise _NotPlain
        chunk = mv[pos:pos + n]
        return (chunk if kind == "b" else str(chunk, "utf-8")), pos + n
    if b in _INTS:
        w, signed = _INTS[b]
        if pos + w > len(mv):
            raise _NotPlain
        return int.from_bytes(mv[pos:pos + w], "big", signed=signed), pos + w
    if b == 0xc0:
        return None, pos
    if b in (0xc2, 0xc3):
        return b == 0xc3, pos
    if b == 0xca:
        return _F32.unpack_from(mv, pos)[0], pos + 4
    if b == 0xcb:
        return _F64.unpack_from(mv, pos)[0], pos + 8
    raise _NotPlain  # 0xc1 (never used) and the extension types


def _view_map(mv: memoryview, pos: int, n: int, depth: int) -> tuple[dict[str, Any], int]:
    if depth >= 16 or n > len(mv) - pos:
        raise _NotPlain
    out: dict[str, Any] = {}
    for _ in range(n):
        key, pos = _view(mv, pos, depth + 1)
        if type(key) is not str or key in out:  # bytes keys and repeats: unpackb's to judge
            raise _NotPlain
        out[key], pos = _view(mv, pos, depth + 1)
    return out, pos


def _view_list(mv: memoryview, pos: int, n: int, depth: int) -> tuple[list[Any], int]:
    if depth >= 16 or n > len(mv) - pos:
        raise _NotPlain
    out = []
    for _ in range(n):
        value, pos = _view(mv, pos, depth + 1)
        out.append(value)
    return out, pos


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
