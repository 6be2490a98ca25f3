"""MLP, retrieval and label-only localizers; model files (atomic, never execute code)."""

from __future__ import annotations

import os
import pickle
import threading

import numpy as np
import pytest
import torch

from owdl_mesh.errors import KindUnavailable, ModelError
from owdl_mesh.localizers import LabelOnlyLocalizer, RetrievalLocalizer
from owdl_mesh.localizers.mlp import MLPLocalizer, SupervisedConfig
from owdl_mesh.localizers.model_file import load_model_file
from owdl_mesh.perception.rrf import random_rr

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _data(n_per=20, classes=(3, 7, 11), seed=0):
    rng = np.random.default_rng(seed)
    protos = random_rr(rng, len(classes))
    x = np.repeat(protos, n_per, axis=0)
    x = x + 0.05 * rng.random(x.shape).astype(np.float32)
    return x.astype(np.float32), np.repeat(np.array(classes), n_per)


@pytest.fixture(scope="module")
def trained():
    x, c = _data()
    m = MLPLocalizer(hidden=64, seed=1)
    m.train_supervised(x, c, SupervisedConfig(epochs=15, batch_size=16), seed=2, session="s0")
    return m, x, c


def test_mlp_answers_every_kind_over_the_global_class_space(trained):
    m, x, c = trained
    p = m.answer(x[:5], "probs")
    assert p.shape == (5, 100) and p.dtype == np.float32
    np.testing.assert_allclose(p.sum(1), 1, rtol=1e-5)
    assert m.answer(x[:5], "ranks").shape == (5, 10)
    assert (m.answer(x, "label") == c).mean() == 1.0
    assert m.meta.classes == (3, 7, 11) and m.meta.session == "s0" and m.meta.lineage == ("supervised",)


def test_mlp_training_is_deterministic_for_a_seed():
    x, c = _data()
    a, b, d = (MLPLocalizer(hidden=32, seed=4) for _ in range(3))
    a.train_supervised(x, c, SupervisedConfig(epochs=3), seed=9)
    b.train_supervised(x, c, SupervisedConfig(epochs=3), seed=9)
    d.train_supervised(x, c, SupervisedConfig(epochs=3), seed=10)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k])
    assert not all(torch.equal(v, d.state_dict()[k]) for k, v in a.state_dict().items())


def test_mlp_answer_is_safe_from_threads(trained):
    m, x, _ = trained
    want = m.answer(x, "probs")
    got, errors = [], []

    def work():
        try:
            got.append(m.answer(x, "probs"))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    ts = [threading.Thread(target=work) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    # equal up to float rounding: a new thread may run torch's kernels with another number
    # of intra-op threads (OpenMP's setting is per thread), which reorders the sums
    assert not errors and len(got) == 4
    assert all(np.allclose(g, want, rtol=1e-5, atol=1e-7) for g in got)


def test_model_file_round_trip_keeps_weights_and_metadata(trained, tmp_path):
    m, x, _ = trained
    path = tmp_path / "m.pt"
    m.save(path)
    back = MLPLocalizer.load(path)
    assert back.meta == m.meta
    np.testing.assert_array_equal(back.answer(x, "probs"), m.answer(x, "probs"))
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # no temp file left behind


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ.get('OWDL_EVIL_MARK', '/nonexistent/x')}",))


def test_loading_never_executes_code_from_the_file(tmp_path, monkeypatch):
    mark = tmp_path / "pwned"
    monkeypatch.setenv("OWDL_EVIL_MARK", str(mark))
    bad = tmp_path / "evil.pt"
    torch.save({"format": "owdl.model", "version": 1, "meta": "{}", "state": _Evil()}, bad,
               pickle_module=pickle)
    with pytest.raises(ModelError):
        MLPLocalizer.load(bad)
    assert not mark.exists()


def test_loading_rejects_foreign_and_malformed_files(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ModelError):
        load_model_file(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="not an owdl model"):
        load_model_file(tmp_path / "other.pt")
    with pytest.raises(ModelError, match="does not exist"):
        load_model_file(tmp_path / "missing.pt")


def test_retrieval_ranks_classes_by_nearest_stored_view():
    x, c = _data(n_per=3)
    r = RetrievalLocalizer(x, c, 100)
    assert r.kinds == frozenset({"ranks", "label"})
    np.testing.assert_array_equal(r.answer(x, "label"), c)
    ranks = r.answer(x[:1], "ranks")
    assert ranks.shape == (1, 10) and ranks[0, 0] == 3 and set(ranks[0, :3]) == {3, 7, 11}
    with pytest.raises(KindUnavailable):
        r.answer(x, "probs")


def test_label_only_wrapper_hides_richer_kinds(trained):
    m, x, c = trained
    lo = LabelOnlyLocalizer(m)
    np.testing.assert_array_equal(lo.answer(x, "label"), m.answer(x, "label"))
    with pytest.raises(KindUnavailable):
        lo.answer(x, "probs")


def test_mlp_answers_read_only_questions_as_decoded_off_the_wire(trained):
    # Arrays from owdl_mesh.wire are read-only views of the payload (sandbox frames, Zenoh
    # envelopes); the MLP must answer them without torch's non-writable warning (an error here).
    from owdl_mesh import wire

    m, _, _ = trained
    x = random_rr(np.random.default_rng(5), 8, 100, 10)
    ro = wire.unpack_array(wire.pack_array(x), "x")
    assert not ro.flags.writeable
    np.testing.assert_array_equal(m.answer(ro, "probs"), m.answer(x.copy(), "probs"))


def test_a_save_sweeps_temp_files_that_killed_writers_left(tmp_path):
    """Issue 11.9: checkpoints interrupted by SIGKILL left .stage-N.pt.*.tmp files forever."""
    import os
    import time

    from owdl_mesh.localizers.mlp import MLPLocalizer

    target = tmp_path / "stage-1.pt"
    stale, fresh = tmp_path / ".stage-1.pt.abc.tmp", tmp_path / ".stage-1.pt.def.tmp"
    other = tmp_path / ".stage-2.pt.xyz.tmp"
    for p in (stale, fresh, other):
        p.write_bytes(b"x" * 10)
    old = time.time() - 3600
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    MLPLocalizer(100, 100, 8, seed=0).save(target)
    assert target.is_file() and not stale.exists()
    assert fresh.exists() and other.exists()  # a live writer's file, another target's file
