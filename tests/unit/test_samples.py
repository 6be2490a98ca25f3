"""SampleSet: validation, plain codec round trip, count_bytes, hostile input."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OversizeError
from owdl_mesh.transfer.samples import SampleSet


def _set(kind="probs", n=4):
    rng = np.random.default_rng(0)
    y = {"probs": rng.dirichlet(np.ones(10), n).astype(np.float32),
         "ranks": np.argsort(rng.random((n, 10)), 1)[:, :3].astype(np.int32),
         "label": rng.integers(0, 10, n).astype(np.int32)}[kind]
    return SampleSet(rng.random((n, 6)).astype(np.float32), y, rng.integers(0, 10, n),
                     np.array([0, 1] * (n // 2), np.uint8), kind, 10)


@pytest.mark.parametrize("kind", ["probs", "ranks", "label"])
def test_round_trip_and_count_bytes(kind):
    s = _set(kind)
    buf = s.encode()
    assert s.count_bytes() == len(buf)
    back = SampleSet.decode(buf, n_inputs=6)
    for f in ("x", "y", "cls", "source"):
        np.testing.assert_array_equal(getattr(back, f), getattr(s, f))
    assert back.kind == kind and back.per_class_counts() == s.per_class_counts()


def test_decoding_rejects_bad_input():
    s = _set()
    with pytest.raises(OversizeError):
        SampleSet.decode(s.encode(), max_bytes=100)
    with pytest.raises(DecodeError, match="columns"):
        SampleSet.decode(s.encode(), n_inputs=7)
    obj = wire.unpackb(s.encode())
    obj["x"] = wire.pack_array(np.full((4, 6), np.nan, np.float32))
    with pytest.raises(DecodeError, match="NaN"):
        SampleSet.decode(wire.packb(obj))
    obj = wire.unpackb(s.encode())
    obj["codec"] = "zip-bomb"
    with pytest.raises(DecodeError, match="unknown sample-set codec"):
        SampleSet.decode(wire.packb(obj))
    obj = wire.unpackb(s.encode())
    obj["x"]["dtype"] = "|O"
    with pytest.raises(DecodeError, match="dtype"):
        SampleSet.decode(wire.packb(obj))
    with pytest.raises(DecodeError):
        SampleSet(np.zeros((2, 3), np.float32), np.zeros((2, 10), np.float32), np.array([0, 10]),
                  np.zeros(2, np.uint8), "probs", 10)
