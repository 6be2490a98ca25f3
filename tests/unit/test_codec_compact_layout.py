"""docs/protocol.md §4.5 and the compact codecs cannot drift apart.

The payloads here are written byte by byte from the documented layout — a ten-line msgpack
writer and :mod:`struct`, never the codec or the msgpack library — then decoded by
``SampleSet.decode`` (values as §4.5 says) and re-encoded by the codec (the same bytes, as
§4.5's encoder rules say). The mutations check §4.5's "a decoder must refuse" list.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from owdl_mesh.errors import DecodeError, OversizeError
from owdl_mesh.transfer.samples import SampleSet


# -- msgpack, by hand (spec 2.0: the forms these payloads need) ----------------------------
def mp(v: object) -> bytes:
    if isinstance(v, bool):
        return b"\xc3" if v else b"\xc2"
    if isinstance(v, int):
        assert 0 <= v < 1 << 32
        return (struct.pack("B", v) if v < 128 else b"\xcc" + struct.pack("B", v) if v < 256
                else b"\xcd" + struct.pack(">H", v) if v < 65536 else b"\xce" + struct.pack(">I", v))
    if isinstance(v, float):
        return b"\xcb" + struct.pack(">d", v)
    if isinstance(v, str):
        b = v.encode()
        assert len(b) < 32
        return struct.pack("B", 0xA0 | len(b)) + b
    if isinstance(v, bytes):
        return (b"\xc4" + struct.pack("B", len(v)) if len(v) < 256 else b"\xc5" + struct.pack(">H", len(v))) + v
    if isinstance(v, list):
        assert len(v) < 16
        return struct.pack("B", 0x90 | len(v)) + b"".join(mp(x) for x in v)
    if isinstance(v, dict):
        assert len(v) < 16
        return struct.pack("B", 0x80 | len(v)) + b"".join(mp(k) + mp(x) for k, x in v.items())
    raise TypeError(v)


def arr(dtype: str, shape: list[int], fmt: str, values: list) -> dict:
    """A §2 array map; ``fmt`` is the struct code of one little-endian element."""
    return {"dtype": dtype, "shape": shape, "data": struct.pack("<" + fmt * len(values), *values)}


# -- one payload, from §4.5 ----------------------------------------------------------------
# n = 3 samples, N = 6 inputs, C = 12 classes; samples 0 and 2 are 2-hot questions, sample 1
# a dense one; sample 2 is a replay sample. Probabilities: the top m = 10 of 12 classes.
N, C = 6, 12
XIDX = [[4, 1], [0, 5]]                       # rank order: input 4 gets 1, input 1 gets 1/2
DENSE = [0.25] * N
IDX = [[3, 0, 1, 2, 4, 5, 6, 7, 8, 9],        # largest first, ties by lower class id
       [11, 10, 0, 1, 2, 3, 4, 5, 6, 7],
       [7, 0, 1, 2, 3, 4, 5, 6, 8, 9]]
# (every kept value is at least the left-over share of the 2 other classes, so a re-encoder
# keeps the same top 10)
VAL8 = [[200, 6, 6, 6, 6, 6, 6, 6, 6, 6],     # compact8: p = v / 255; rest (1/255) / 2
        [128, 119, 1, 1, 1, 1, 1, 1, 1, 1],   # sums to 1: rest ≈ 0
        [255, 0, 0, 0, 0, 0, 0, 0, 0, 0]]
VAL16 = [[0.5, 0.0625, 0.0625, 0.0625, 0.0625, 0.0625, 0.0625, 0.0625, 0.0625, 0.0],
         [0.5, 0.375, 0.125, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],   # compact: exact halves
         [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
CLS = [3, 11, 7]


def payload(codec: str = "compact8", **change: object) -> dict:
    """The §4.5 map for the example above, keys in the encoder's order."""
    val = arr("|u1", [3, 10], "B", sum(VAL8, [])) if codec == "compact8" else \
        arr("<f2", [3, 10], "e", sum(VAL16, []))
    obj = {
        "format": "owdl.sampleset", "codec": codec, "v": 1, "kind": "probs",
        "n_classes": C, "n": 3, "n_inputs": N, "k": 2,
        "khot": bytes([0b1010_0000]),                        # samples 0 and 2, MSB first
        "xidx": arr("|u1", [2, 2], "B", sum(XIDX, [])),
        "xdense": arr("<f4", [1, N], "f", DENSE),
        "y": {"m": 10, "idx": arr("|u1", [3, 10], "B", sum(IDX, [])), "val": val},
        "cls": arr("|u1", [3], "B", CLS),
        "source": bytes([0b0010_0000]),                      # sample 2 is a replay sample
    }
    obj.update(change)
    return obj


def expected_y(codec: str) -> np.ndarray:
    y = np.zeros((3, C), np.float32)
    for i in range(3):
        p = [np.float32(v) / np.float32(255) for v in VAL8[i]] if codec == "compact8" else \
            [np.float32(v) for v in VAL16[i]]
        rest = max(0.0, 1.0 - sum(float(v) for v in p)) / (C - 10)
        y[i, :] = np.float32(rest)
        for j, c in enumerate(IDX[i]):
            y[i, c] = p[j]
    return y


@pytest.mark.parametrize("codec", ["compact8", "compact"])
def test_a_hand_built_payload_decodes_as_documented(codec):
    s = SampleSet.decode(mp(payload(codec)))
    x = np.zeros((3, N), np.float32)
    x[0, 4], x[0, 1] = 1.0, np.float32(1) / np.float32(2)
    x[2, 0], x[2, 5] = 1.0, 0.5
    x[1] = DENSE
    assert s.x.tobytes() == x.tobytes()                                   # bit for bit
    np.testing.assert_allclose(s.y, expected_y(codec), rtol=0, atol=1e-7)  # the sum order may differ
    assert s.cls.tolist() == CLS and s.source.tolist() == [0, 0, 1]
    assert s.kind == "probs" and s.n_classes == C


@pytest.mark.parametrize("codec", ["compact8", "compact"])
def test_the_encoder_writes_the_documented_bytes(codec):
    raw = mp(payload(codec))
    assert SampleSet.decode(raw).encode(codec) == raw


@pytest.mark.parametrize("kind", ["ranks", "label"])
def test_ids_answers_and_the_three_bit_question(kind):
    # k = 3 weights 1, 1/2, float32(1/3) = 0x3EAAAAAB; ids answers; no dense row
    third = struct.unpack("<f", struct.pack("<I", 0x3EAAAAAB))[0]
    y = arr("|u1", [2, 3], "B", [5, 1, 0, 2, 3, 4]) if kind == "ranks" else arr("|u1", [2], "B", [5, 2])
    obj = payload("compact", kind=kind, n=2, k=3, khot=bytes([0b1100_0000]), source=bytes([0]),
                  xidx=arr("|u1", [2, 3], "B", [0, 1, 2, 5, 4, 3]),
                  xdense=arr("<f4", [0, N], "f", []), y=y, cls=arr("|u1", [2], "B", [5, 2]))
    s = SampleSet.decode(mp(obj))
    assert s.x[0].tolist() == [1.0, 0.5, third, 0, 0, 0] and s.x[1].tolist() == [0, 0, 0, third, 0.5, 1.0]
    assert s.y.tolist() == ([[5, 1, 0], [2, 3, 4]] if kind == "ranks" else [5, 2])
    assert s.encode("compact") == mp(obj)


def test_wide_ids_use_u2_little_endian():
    # C = 300 > 256: class ids are <u2 (little-endian); N = 6 keeps |u1 input indices
    obj = payload("compact", kind="label", n_classes=300, n=1, k=0, khot=b"\x00", source=b"\x00",
                  xidx=arr("|u1", [0, 0], "B", []), xdense=arr("<f4", [1, N], "f", DENSE),
                  y=arr("<u2", [1], "H", [299]), cls=arr("<u2", [1], "H", [258]))
    s = SampleSet.decode(mp(obj))
    assert s.y.tolist() == [299] and s.cls.tolist() == [258]
    assert s.encode("compact") == mp(obj)
    with pytest.raises(DecodeError, match="dtype"):   # ids must be exactly <u2 here
        SampleSet.decode(mp({**obj, "cls": arr("<u4", [1], "I", [258])}))


def _y(**change: object) -> dict:
    return {**payload()["y"], **change}


@pytest.mark.parametrize(("change", "match"), [
    ({"v": True}, "version"), ({"v": 1.0}, "version"), ({"v": 2}, "version"),
    ({"n": True}, "n / n_classes"), ({"n_classes": 0}, "n / n_classes"),
    ({"kind": "logits"}, "kind"), ({"k": 7}, "k must be"), ({"n_inputs": 0}, "n_inputs"),
    ({"khot": bytes([0b1010_0001])}, "padding"), ({"khot": b"\xa0\x00"}, "bytes of bits"),
    ({"source": "x"}, "raw bytes"), ({"k": 0}, "k is 0"),
    ({"xidx": arr("<u2", [2, 2], "H", [4, 1, 0, 5])}, "dtype"),
    ({"xidx": arr("|u1", [2, 2], "B", [4, 4, 0, 5])}, "repeats"),
    ({"xidx": arr("|u1", [2, 2], "B", [4, 6, 0, 5])}, "ids must be in 0..5"),
    ({"xdense": arr("<f4", [1, N], "f", [float("nan")] * N)}, "NaN|finite"),
    ({"xdense": arr("<f4", [2, N], "f", DENSE * 2)}, "shape"),
    ({"y": _y(m=11)}, "shape"), ({"y": _y(m=True)}, "samples.y.m"),
    ({"y": {**_y(), "extra": 1}}, "keys"),
    ({"y": _y(idx=arr("|u1", [3, 10], "B", [3, 3] + sum(IDX, [])[2:]))}, "repeats"),
    ({"y": _y(idx=arr("|u1", [3, 10], "B", [12] + sum(IDX, [])[1:]))}, "ids must be in 0..11"),
    ({"cls": arr("|u1", [3], "B", [3, 11, 12])}, "ids must be in"),
    ({"extra": 1}, "fields must be"),
])
def test_a_decoder_refuses_what_the_doc_lists(change, match):
    with pytest.raises(DecodeError, match=match):
        SampleSet.decode(mp(payload(**change)))


def test_compact_values_must_be_finite_and_non_negative():
    for bad in (float("nan"), float("inf"), -0.5):
        val = arr("<f2", [3, 10], "e", [bad] + sum(VAL16, [])[1:])
        with pytest.raises(DecodeError):
            SampleSet.decode(mp(payload("compact", y=_y(val=val))))


def test_the_size_cap_is_checked_before_any_array():
    # 2**24 / 6 + 1 samples would decode past the cap: refused from the header alone
    n = (1 << 24) // N + 1
    with pytest.raises(OversizeError):
        SampleSet.decode(mp(payload(n=n)))
