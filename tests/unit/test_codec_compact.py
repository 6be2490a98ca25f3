"""The compact sample-set codecs: exact round trips, documented loss, strict decoding."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh import wire
from owdl_mesh.errors import BudgetExceeded, DecodeError, OversizeError, WireError
from owdl_mesh.localizers.base import top1
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import khot_rrf, random_rr
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.codec_compact import MAX_DECODED_ELEMENTS, index_dtype, khot_rankings
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner
from owdl_mesh.transfer.samples import CODECS, SampleSet

TEACHER_CLASSES = np.arange(10) * 9 + 4


def _teacher(kinds=frozenset({"probs", "ranks", "label"})):
    return PrototypeLocalizer.random(TEACHER_CLASSES, seed=3, kinds=kinds)


def _set(kind: str, n: int = 64, seed: int = 0, x: np.ndarray | None = None) -> SampleSet:
    rng = np.random.default_rng(seed)
    if x is None:
        x = random_rr(rng, n, 100, 10)
    y = _teacher().answer(x, kind)
    src = (rng.random(len(x)) < 0.3).astype(np.uint8)
    return SampleSet(x, y, top1(y, kind), src, kind, 100)


def _roundtrip(s: SampleSet, codec: str) -> SampleSet:
    return SampleSet.decode(s.encode(codec), n_inputs=s.n_inputs)


def test_both_codecs_are_always_registered():
    assert {"plain", "compact", "compact8"} <= set(CODECS)
    assert not CODECS["compact"].lossless and not CODECS["compact8"].lossless


@pytest.mark.parametrize("codec", ["compact", "compact8"])
@pytest.mark.parametrize("kind", ["probs", "ranks", "label"])
def test_khot_questions_classes_and_sources_are_exact(kind, codec):
    s = _set(kind)
    d = _roundtrip(s, codec)
    assert d.kind == kind and d.n_classes == 100 and len(d) == len(s)
    assert d.x.view(np.uint32).tolist() == s.x.view(np.uint32).tolist()  # bit for bit
    np.testing.assert_array_equal(d.cls, s.cls)
    np.testing.assert_array_equal(d.source, s.source)
    if kind != "probs":  # ranks and labels are lossless
        np.testing.assert_array_equal(d.y, s.y)
        assert d.y.dtype == np.int32


def test_float16_probs_loss_is_within_the_documented_bound():
    s = _set("probs", n=200)
    d = _roundtrip(s, "compact")
    top = np.argsort(-s.y, axis=1, kind="stable")[:, :10]
    p, q = np.take_along_axis(s.y, top, 1), np.take_along_axis(d.y, top, 1)
    err = np.abs(p - q)
    assert (err <= np.maximum(p * 2.0 ** -11, 3e-8)).all()
    np.testing.assert_allclose(d.y.sum(axis=1), 1.0, atol=2e-3)
    # the top-1 class survives wherever it leads by more than the float16 step
    srt = np.sort(s.y, axis=1)
    clear = srt[:, -1] - srt[:, -2] > srt[:, -1] * 2.0 ** -10
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(top1(d.y, "probs")[clear], top1(s.y, "probs")[clear])
    np.testing.assert_array_equal(d.cls, s.cls)  # the class a sample stands for never changes


def test_8bit_probs_loss_is_within_the_documented_bound():
    s = _set("probs", n=200)
    d = _roundtrip(s, "compact8")
    top = np.argsort(-s.y, axis=1, kind="stable")[:, :10]
    err = np.abs(np.take_along_axis(s.y, top, 1) - np.take_along_axis(d.y, top, 1))
    assert err.max() <= 1 / 510 + 1e-7
    assert (d.y >= 0).all()


def test_mass_outside_top_m_is_shared_by_the_other_classes():
    y = np.full((1, 100), 0.3 / 90, np.float32)
    y[0, :10] = 0.07
    s = SampleSet(random_rr(np.random.default_rng(1), 1, 100, 10), y, np.array([0]),
                  np.zeros(1, np.uint8), "probs", 100)
    d = _roundtrip(s, "compact")
    np.testing.assert_allclose(d.y[0, 10:], 0.3 / 90, rtol=1e-3)
    assert d.y.sum() == pytest.approx(1.0, abs=1e-3)


def test_probs_bytes_per_sample_are_at_least_8x_below_float32_x_plus_probs():
    n = 100
    s = _set("probs", n=n)
    float32_baseline = n * (100 * 4 + 100 * 4)  # x and probabilities only, no framing
    for codec, want in (("compact", 8), ("compact8", 8)):
        assert float32_baseline / s.count_bytes(codec) >= want, codec
    assert s.count_bytes("compact") == len(s.encode("compact"))


def test_rows_that_are_not_khot_rrf_travel_dense_and_exact():
    rng = np.random.default_rng(2)
    x = random_rr(rng, 6, 100, 10)
    x[1] = rng.random(100).astype(np.float32)             # the random scheme's noise
    x[2] = khot_rrf(rng.random((1, 100)), k=5)[0]          # another k (a replay feature)
    x[3, np.flatnonzero(x[3] == 0)[0]] = -0.0              # not bit-identical to a rebuilt row
    x[4] = 0.0                                             # all-zero question
    x[5] *= np.float32(1.0000001)                          # almost, but not exactly, k-hot
    s = _set("ranks", x=x)
    k, mask, _ = khot_rankings(s.x)
    assert k == 10 and mask.tolist() == [True, False, False, False, False, False]
    d = _roundtrip(s, "compact")
    assert d.x.view(np.uint32).tolist() == s.x.view(np.uint32).tolist()


def test_empty_and_single_sample_sets_roundtrip():
    for kind in ("probs", "ranks", "label"):
        e = SampleSet.empty(kind, 100, 100)
        assert len(_roundtrip(e, "compact")) == 0
        one = _set(kind, n=1)
        assert len(_roundtrip(one, "compact")) == 1


def test_more_than_256_classes_use_16_bit_ids():
    assert index_dtype(256) == np.uint8 and index_dtype(257) == np.dtype("<u2")
    rng = np.random.default_rng(3)
    x = random_rr(rng, 20, 300, 10)
    lab = rng.integers(0, 300, 20).astype(np.int32)
    s = SampleSet(x, lab, lab, np.zeros(20, np.uint8), "label", 300)
    d = _roundtrip(s, "compact")
    np.testing.assert_array_equal(d.y, lab)
    assert d.x.view(np.uint32).tolist() == s.x.view(np.uint32).tolist()


def test_reply_bytes_are_the_compact_bytes_and_the_byte_cap_uses_them():
    loc = _teacher()
    prog = load_questioner("rr")
    run = InProcessRunner().run
    plain = run(prog, TeacherModel(loc), Budget(max_questions=300, max_per_class=3), seed=0)
    comp = run(prog, TeacherModel(loc), Budget(max_questions=300, max_per_class=3), seed=0,
               codec="compact")
    assert plain.ok and comp.ok
    assert comp.reply_bytes == comp.samples.count_bytes("compact") < plain.reply_bytes / 8
    # a byte cap the plain reply breaks but the compact one meets
    cap = (comp.reply_bytes + plain.reply_bytes) // 2
    b = Budget(max_questions=300, max_per_class=3, max_reply_bytes=cap)
    assert run(prog, TeacherModel(loc), b, seed=0, codec="compact").ok
    refused = run(prog, TeacherModel(loc), b, seed=0)
    assert not refused.ok and refused.error_code == BudgetExceeded.code


# -- strict decoding -----------------------------------------------------------------------

def _obj(kind="probs", codec="compact"):
    return wire.unpackb(_set(kind, n=8).encode(codec))


def _decode(obj) -> SampleSet:
    return SampleSet.decode(wire.packb(obj))


def test_refuses_unknown_and_missing_fields():
    o = _obj()
    o["extra"] = 1
    with pytest.raises(DecodeError, match="fields"):
        _decode(o)
    o = _obj()
    del o["k"]
    with pytest.raises(DecodeError, match="fields"):
        _decode(o)


def test_refuses_a_wider_index_dtype_than_the_header_implies():
    o = _obj("label")
    o["cls"] = wire.pack_array(np.zeros(8, "<u2"))
    with pytest.raises(DecodeError, match="samples.cls: dtype"):
        _decode(o)


def test_refuses_out_of_range_and_repeated_ids():
    o = _obj("ranks")
    idx = np.zeros((8, 10), np.uint8) + np.arange(10, dtype=np.uint8)
    idx[0, 0] = 200
    o["xidx"] = wire.pack_array(idx)
    with pytest.raises(DecodeError, match="ids must be in 0..99"):
        _decode(o)
    idx[0, 0] = idx[0, 1]
    o["xidx"] = wire.pack_array(idx)
    with pytest.raises(DecodeError, match="repeats a class id"):
        _decode(o)
    o = _obj("probs")
    y = o["y"]
    bad = np.zeros((8, 10), np.uint8)
    y["idx"] = wire.pack_array(bad)
    with pytest.raises(DecodeError, match="repeats a class id"):
        _decode(o)


def test_refuses_bad_masks_counts_and_values():
    o = _obj()
    o["khot"] = b"\xff\xff"  # 8 samples need exactly one byte
    with pytest.raises(DecodeError, match="bits"):
        _decode(o)
    o = _obj()
    o["source"] = bytes([o["source"][0] | 0])  # fine
    _decode(o)
    o = _obj()
    o["n"] = 7  # one byte still, but a padding bit is set if sample 8 was k-hot
    with pytest.raises(DecodeError):
        _decode(o)
    o = _obj("probs")
    o["y"]["val"] = wire.pack_array(np.full((8, 10), np.inf, "<f2"))
    with pytest.raises(DecodeError, match="NaN or infinite"):
        _decode(o)
    o = _obj("probs")
    o["y"]["m"] = 0
    with pytest.raises(DecodeError, match="samples.y.m"):
        _decode(o)
    o = _obj("probs", "compact8")
    o["y"]["val"] = wire.pack_array(np.zeros((8, 10), "<f2"))  # compact8 must carry uint8
    with pytest.raises(DecodeError, match="samples.y.val: dtype"):
        _decode(o)


def test_refuses_a_header_that_would_expand_past_the_cap_before_allocating():
    o = _obj("label")
    o["n_inputs"] = 1_000_000
    o["n"] = MAX_DECODED_ELEMENTS // 1_000_000 + 1
    with pytest.raises(OversizeError, match="cap"):
        _decode(o)


def test_garbage_truncations_and_bit_flips_only_ever_raise_wire_errors():
    rng = np.random.default_rng(4)
    goods = [_set(k, n=12, seed=i).encode(c) for i, k in enumerate(("probs", "ranks", "label"))
             for c in ("compact", "compact8")]
    tried = 0
    for buf in goods:
        for cut in range(0, len(buf), 7):
            with pytest.raises(WireError):
                SampleSet.decode(buf[:cut])
            tried += 1
        for _ in range(150):
            b = bytearray(buf)
            for pos in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
                b[pos] = int(rng.integers(0, 256))
            try:
                d = SampleSet.decode(bytes(b))
            except WireError:
                pass
            else:  # a flip inside raw data may still decode: then it must be a valid set
                assert isinstance(d, SampleSet) and len(d) == 12
            tried += 1
    for _ in range(200):
        with pytest.raises(WireError):
            SampleSet.decode(rng.bytes(int(rng.integers(0, 300))))
    assert tried > 500


def test_a_lossy_transfer_hands_over_exactly_what_the_wire_carries():
    # the student must learn from the decoded reply, not from the teacher's exact arrays
    loc = _teacher()
    prog = load_questioner("rr")
    b = Budget(max_questions=300, max_per_class=3)
    plain = InProcessRunner().run(prog, TeacherModel(loc), b, seed=0).samples
    comp = InProcessRunner().run(prog, TeacherModel(loc), b, seed=0, codec="compact").samples
    wire_copy = SampleSet.decode(plain.encode("compact"))
    np.testing.assert_array_equal(comp.y, wire_copy.y)
    assert not np.array_equal(comp.y, plain.y)  # probs were really trimmed
    np.testing.assert_array_equal(comp.x, plain.x)
    np.testing.assert_array_equal(comp.cls, plain.cls)
