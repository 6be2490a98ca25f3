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
from collections.abc import Iterable
from typing import Any

import msgpack
import numpy as np

from owdl_mesh.errors import DecodeError, OversizeError

__all__ = [
    "ALLOWED_DTYPES", "DEFAULT_MAX_BYTES", "pack_array", "unpack_array", "packb", "unpackb",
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
        raise DecodeError(f"{field}: dtype must be one of {sorted(allowed)} (got {dt!r})")
    if (not isinstance(shp, list) or len(shp) > 8
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 2**40 for d in shp)):
        raise DecodeError(f"{field}: shape must be a list of at most 8 non-negative ints (got {shp!r})")
    if ndim is not None and len(shp) != ndim:
        raise DecodeError(f"{field}: expected {ndim} dimensions (got shape {tuple(shp)})")
    if shape is not None:
        if len(shp) != len(shape) or any(w is not None and w != d for w, d in zip(shape, shp)):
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


def unpackb(buf: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_BYTES,
            what: str = "payload") -> Any:
    """Strictly decode one msgpack object of at most ``max_bytes``.

    Rejects trailing data, extension types, non-string map keys, and containers larger than
    the payload could honestly hold.
    """
    size = len(buf)
    if size > max_bytes:
        raise OversizeError(f"{what} of {size} bytes exceeds the cap of {max_bytes} bytes")
    try:
        return msgpack.unpackb(
            bytes(buf) if isinstance(buf, memoryview) else buf,
            raw=False,
            strict_map_key=True,
            max_bin_len=size,
            max_str_len=size,
            max_array_len=size,
            max_map_len=size,
            max_ext_len=0,
        )
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError,
            TypeError) as exc:
        raise DecodeError(f"{what} is not valid msgpack ({type(exc).__name__}: {exc})") from None
