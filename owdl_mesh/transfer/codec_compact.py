"""The ``compact`` sample-set codecs: k-hot questions as class indices, answers trimmed.

A plain sample costs ``4·N`` bytes of question plus ``4·C`` bytes of ``probs`` answer
(805 bytes for N = C = 100). Every question a data-free questioner asks is a k-hot RRF
vector (docs/design.md §2.4), which is fully described by its k class ids in rank order, and a
teacher's probability map puts almost all of its mass on a few classes. So:

==============  ==================================================================  =========
field           compact encoding                                                    loss
==============  ==================================================================  =========
``x``           rows that are exactly k-hot RRF (values ``float32(1/(i+1))`` at k   lossless
                distinct classes, 0 elsewhere, bit for bit) → their k class ids
                in rank order, ``uint8`` (≤ 256 inputs) / ``uint16`` / ``uint32``;
                every other row (replay of real features with another k, uniform
                noise of the ``random`` scheme, …) → float32 as is.
``y`` probs     the top-``m`` classes (ids as above) and their probabilities:       lossy
                ``compact`` float16, ``compact8`` 8-bit ``round(p·255)``. The
                decoder gives the remaining mass ``max(0, 1 − Σ top-m)`` to the
                other ``C − m`` classes in equal shares, so rows still sum to ≈ 1.
``y`` ranks     class ids, same dtype rule                                           lossless
``y`` label     class ids, same dtype rule                                           lossless
``cls``         class ids, same dtype rule                                           lossless
``source``      one bit per sample (``numpy.packbits``, zero padding)                lossless
==============  ==================================================================  =========

Loss of ``probs`` (documented contract, checked by the tests): float16 keeps each
top-``m`` probability to a relative error ≤ 2⁻¹¹ (absolute ≤ 3·10⁻⁸ below 6·10⁻⁵);
8-bit keeps it to an absolute error ≤ 1/510. Classes outside the top ``m`` lose their
individual values (they share the left-over mass). The top-1 class is preserved whenever
it is unique by more than the quantisation step (ties after quantisation resolve to the
lower class id, as :func:`~owdl_mesh.localizers.base.top1` does), and ``cls`` is sent as
is, so the class a sample stands for never changes.

Decoding is as strict as the ``plain`` codec's: exact key sets, fixed dtypes derived from
the header (an index array of the wrong width is refused), shapes consistent with the
header, class ids in range, distinct ids within a k-hot row and within a top-``m`` row,
zero padding bits, finite values, and a cap on the decoded size
(:data:`MAX_DECODED_ELEMENTS`) checked before anything is allocated — a few bytes of index
must not expand into gigabytes of float32. Any malformed input is a
:class:`~owdl_mesh.errors.DecodeError` or :class:`~owdl_mesh.errors.OversizeError`.

Wire layout (a msgpack map, inside the common sample-set header of
:mod:`owdl_mesh.transfer.codec_header`)::

    {"format": "owdl.sampleset", "codec": "compact", "v": 1, "kind", "n_classes", "n",
     "n_inputs": N, "k": k (0 if no k-hot row), "khot": <packbits of the row mask>,
     "xidx": uint (n_khot, k), "xdense": f4 (n − n_khot, N),
     "y": {"m": m, "idx": uint (n, m), "val": f2|u1 (n, m)}  (probs)
          | uint (n, r) (ranks) | uint (n,) (label),
     "cls": uint (n,), "source": <packbits of source>}

This module works on arrays: :func:`encode_compact` reads a set's fields and
:func:`decode_compact_fields` returns them in :class:`~owdl_mesh.transfer.samples.SampleSet`'s
argument order; it never imports :mod:`owdl_mesh.transfer.samples`, which lists both
codecs (``compact`` and ``compact8``) in its ``CODECS`` table and builds the set. They are
negotiated per transfer through the ``codec`` argument of the runners;
``SampleSet.count_bytes`` returns the exact size of these bytes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OversizeError, WireError
from owdl_mesh.transfer.codec_header import EncodableSet, check_header, header

__all__ = ["MAX_DECODED_ELEMENTS", "DEFAULT_TOP_M", "index_dtype", "khot_rankings",
           "encode_compact", "decode_compact_fields", "SampleFields"]

#: Cap on ``n · max(N, C)`` of a decoded set (64 MiB of float32 per field).
MAX_DECODED_ELEMENTS = 1 << 24
#: Probabilities kept per ``probs`` answer.
DEFAULT_TOP_M = 10

_KEYS = {"format", "codec", "v", "kind", "n_classes", "n", "n_inputs", "k", "khot", "xidx",
         "xdense", "y", "cls", "source"}
_VALUE_DTYPES = {"compact": "<f2", "compact8": "|u1"}

#: A decoded set's fields in ``SampleSet(x, y, cls, source, kind, n_classes)`` order.
SampleFields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str, int]


def index_dtype(n: int) -> np.dtype:
    """The narrowest unsigned dtype that holds ids ``0 .. n-1`` (uint8 for ≤ 256)."""
    if n <= 1 << 8:
        return np.dtype(np.uint8)
    if n <= 1 << 16:
        return np.dtype("<u2")
    return np.dtype("<u4")


def _weights(k: int) -> np.ndarray:
    # The same float32 expression as perception.rrf.khot_from_ranking, so a question built
    # there round-trips bit for bit.
    return 1.0 / np.arange(1, k + 1, dtype=np.float32)


def khot_rankings(x: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """Find the rows of ``x`` that are exactly k-hot RRF for one common ``k``.

    Parameters
    ----------
    x: float32 ``(n, N)`` questions.

    Returns
    -------
    ``(k, mask, rankings)``: ``mask`` bool ``(n,)`` marks the rows that decode back bit for
    bit from ``rankings`` int64 ``(mask.sum(), k)`` (class ids, rank 1 first). ``k`` is the
    most common non-zero count among candidate rows (0 when no row qualifies).
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n, big_n = x.shape
    if n == 0:
        return 0, np.zeros(0, bool), np.zeros((0, 0), np.int64)
    nnz = np.count_nonzero(x, axis=1)
    # candidates: a positive maximum of exactly 1.0 (rank 1 always carries 1/1)
    cand = (nnz > 0) & (x.max(axis=1) == np.float32(1.0)) & (x.min(axis=1) >= 0)
    if not cand.any():
        return 0, np.zeros(n, bool), np.zeros((0, 0), np.int64)
    counts = np.bincount(nnz[cand], minlength=big_n + 1)
    k = int(np.argmax(counts))
    rows = np.flatnonzero(cand & (nnz == k))
    sub = x[rows]
    order = np.argsort(-sub, axis=1, kind="stable")[:, :k]
    rebuilt = np.zeros_like(sub)
    np.put_along_axis(rebuilt, order, np.broadcast_to(_weights(k), order.shape), axis=1)
    # bit-exact: -0.0, denormals or 1/i computed another way all fall back to dense rows
    same = (rebuilt.view(np.uint32) == sub.view(np.uint32)).all(axis=1)
    mask = np.zeros(n, bool)
    mask[rows[same]] = True
    return k, mask, order[same].astype(np.int64)


def _pack_bits(b: np.ndarray) -> bytes:
    return np.packbits(b.astype(np.uint8)).tobytes()


def _unpack_bits(raw: Any, n: int, field: str) -> np.ndarray:
    if not isinstance(raw, (bytes, bytearray)):
        raise DecodeError(f"{field}: expected raw bytes of a bit mask (got {type(raw).__name__})")
    if len(raw) != (n + 7) // 8:
        raise DecodeError(f"{field}: {n} samples need {(n + 7) // 8} bytes of bits (got {len(raw)})")
    bits = np.unpackbits(np.frombuffer(raw, np.uint8))
    if bits[n:].any():
        raise DecodeError(f"{field}: padding bits after sample {n} must be zero")
    return bits[:n].astype(bool)


def encode_compact(s: EncodableSet, *, codec: str = "compact", top_m: int = DEFAULT_TOP_M) -> bytes:
    """Encode ``s`` with the named compact codec (``compact`` or ``compact8``).

    ``top_m`` probabilities are kept per ``probs`` answer (clipped to ``n_classes``).
    """
    vdt = _VALUE_DTYPES[codec]
    big_n, nc = s.n_inputs, s.n_classes
    xdt, cdt = index_dtype(big_n), index_dtype(nc)
    k, mask, ranks = khot_rankings(s.x)
    obj: dict[str, Any] = {**header(s, codec), "n_inputs": big_n, "k": k,
                           "khot": _pack_bits(mask),
                           "xidx": wire.pack_array(ranks.reshape(ranks.shape[0], k).astype(xdt)),
                           "xdense": wire.pack_array(s.x[~mask])}
    if s.kind == "probs":
        m = min(top_m, nc)
        idx = np.argsort(-s.y, axis=1, kind="stable")[:, :m]
        p = np.take_along_axis(s.y, idx, axis=1)
        # float16 overflows above 65504 and a probability never should; clip keeps it finite
        val = (np.clip(p, 0, 65504).astype("<f2") if vdt == "<f2"
               else np.rint(np.clip(p, 0, 1) * 255).astype(np.uint8))
        obj["y"] = {"m": m, "idx": wire.pack_array(idx.astype(cdt)), "val": wire.pack_array(val)}
    else:
        obj["y"] = wire.pack_array(s.y.astype(cdt))
    obj["cls"] = wire.pack_array(s.cls.astype(cdt))
    obj["source"] = _pack_bits(s.source.astype(bool))
    return wire.packb(obj)


def _ids(obj: Any, field: str, dt: np.dtype, shape: tuple[int, ...], limit: int) -> np.ndarray:
    a = wire.unpack_array(obj, field, dtypes={dt.str}, shape=shape)
    if a.size and int(a.max()) >= limit:
        raise DecodeError(f"{field}: ids must be in 0..{limit - 1} (got {int(a.max())})")
    return a.astype(np.int64)


def _distinct_rows(a: np.ndarray, field: str) -> None:
    if a.shape[1] > 1:
        s = np.sort(a, axis=1)
        if (s[:, 1:] == s[:, :-1]).any():
            raise DecodeError(f"{field}: a row repeats a class id")


def decode_compact_fields(obj: dict[str, Any]) -> SampleFields:
    """The fields of a sample set from a parsed compact map (see the module docstring).

    Returns ``(x, y, cls, source, kind, n_classes)`` for
    :class:`~owdl_mesh.transfer.samples.SampleSet`, whose construction validates them.
    """
    try:
        return _decode(obj)
    except WireError:
        raise
    except (ValueError, TypeError, IndexError, OverflowError, MemoryError) as exc:
        # strict decoding: whatever slipped past the checks above is still a refusal, not a crash
        raise DecodeError(f"compact sample set is malformed ({type(exc).__name__}: {exc})") from None


def _decode(obj: dict[str, Any]) -> SampleFields:
    check_header(obj, _KEYS)
    name = obj["codec"]
    vdt = _VALUE_DTYPES.get(name)
    if vdt is None:
        raise DecodeError(f"not a compact codec: {name!r}")
    n, nc, kind, big_n, k = obj["n"], obj["n_classes"], obj["kind"], obj["n_inputs"], obj["k"]
    if not isinstance(big_n, int) or isinstance(big_n, bool) or not 0 < big_n <= 1_000_000:
        raise DecodeError(f"n_inputs must be an int in 1..1000000 (got {big_n!r})")
    if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k <= big_n:
        raise DecodeError(f"k must be an int in 0..{big_n} (got {k!r})")
    if n * max(big_n, nc) > MAX_DECODED_ELEMENTS:
        raise OversizeError(f"compact sample set would decode to {n} × {max(big_n, nc)} values, "
                            f"more than the cap of {MAX_DECODED_ELEMENTS}")
    xdt, cdt = index_dtype(big_n), index_dtype(nc)
    mask = _unpack_bits(obj["khot"], n, "samples.khot")
    n_khot = int(mask.sum())
    if n_khot and k == 0:
        raise DecodeError("samples.khot marks k-hot rows but k is 0")
    xidx = _ids(obj["xidx"], "samples.xidx", xdt, (n_khot, k), big_n)
    _distinct_rows(xidx, "samples.xidx")
    dense = wire.unpack_array(obj["xdense"], "samples.xdense", dtypes={"<f4"},
                              shape=(n - n_khot, big_n))
    x = np.zeros((n, big_n), np.float32)
    if n_khot:
        rows = np.zeros((n_khot, big_n), np.float32)
        np.put_along_axis(rows, xidx, np.broadcast_to(_weights(k), xidx.shape), axis=1)
        x[mask] = rows
    x[~mask] = dense
    y_raw = obj["y"]
    if kind == "probs":
        if not isinstance(y_raw, dict) or set(y_raw) != {"m", "idx", "val"}:
            raise DecodeError("samples.y: probs need a map with keys idx, m, val")
        m = y_raw["m"]
        if not isinstance(m, int) or isinstance(m, bool) or not 0 < m <= nc:
            raise DecodeError(f"samples.y.m must be an int in 1..{nc} (got {m!r})")
        idx = _ids(y_raw["idx"], "samples.y.idx", cdt, (n, m), nc)
        _distinct_rows(idx, "samples.y.idx")
        val = wire.unpack_array(y_raw["val"], "samples.y.val", dtypes={vdt}, shape=(n, m))
        p = val.astype(np.float32) if vdt == "<f2" else val.astype(np.float32) / np.float32(255)
        if (p < 0).any():
            raise DecodeError("samples.y.val: probabilities must be non-negative")
        y = np.zeros((n, nc), np.float32)
        if m < nc and n:
            rest = np.maximum(0.0, 1.0 - p.sum(axis=1, dtype=np.float64)) / (nc - m)
            y += rest.astype(np.float32)[:, None]
        np.put_along_axis(y, idx, p, axis=1)
    elif kind == "ranks":
        a = wire.unpack_array(y_raw, "samples.y", dtypes={cdt.str}, ndim=2)
        if a.shape[0] != n:
            raise DecodeError(f"samples.y has {a.shape[0]} rows, header says {n}")
        y = _ids(y_raw, "samples.y", cdt, tuple(a.shape), nc).astype(np.int32)
    else:
        y = _ids(y_raw, "samples.y", cdt, (n,), nc).astype(np.int32)
    cls = _ids(obj["cls"], "samples.cls", cdt, (n,), nc)
    src = _unpack_bits(obj["source"], n, "samples.source").astype(np.uint8)
    return x, y, cls, src, kind, nc
