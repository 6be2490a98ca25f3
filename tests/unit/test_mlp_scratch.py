"""The MLP's inference scratch: the same bits as the plain network, and no big allocation
per call once warm, even where a serving peer pins glibc's mmap threshold."""

from __future__ import annotations

import platform
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from owdl_mesh.localizers.base import softmax
from owdl_mesh.localizers.mlp import SCRATCH, MLPLocalizer, Scratch
from owdl_mesh.perception.rrf import random_rr


def _plain(model: MLPLocalizer, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model.net(torch.from_numpy(x)).numpy()


@pytest.mark.parametrize("rows", [0, 1, 3, 1024, 2049, 5000])
def test_scratch_answers_carry_the_same_bits_as_the_plain_network(rows):
    model = MLPLocalizer(100, 100, 512, seed=3)
    x = random_rr(np.random.default_rng(rows), rows, 100, 10).astype(np.float32)
    ref = _plain(model, x) if rows else np.empty((0, 100), np.float32)
    assert np.array_equal(model.logits(x), ref)
    if rows:
        assert np.array_equal(model.probs(x), softmax(ref.astype(np.float64)).astype(np.float32))
        assert np.array_equal(model.logits(x, batch_size=700), ref)  # chunks: same bits


def test_a_busy_scratch_falls_back_to_fresh_buffers_with_the_same_answer():
    model = MLPLocalizer(100, 100, 256, seed=1)
    x = random_rr(np.random.default_rng(0), 512, 100, 10).astype(np.float32)  # 512 KiB hidden
    want = model.probs(x)
    assert SCRATCH.nbytes >= 512 * 256 * 4  # the scratch path, not the small-batch one
    assert SCRATCH.borrow()  # another thread holds it: this call must not wait
    try:
        got = [None]
        t = threading.Thread(target=lambda: got.__setitem__(0, model.probs(x)))
        t.start()
        t.join(10)
        assert not t.is_alive(), "a call waited for the busy scratch"
    finally:
        SCRATCH.give_back()
    assert np.array_equal(got[0], want)


def test_the_scratch_keeps_no_more_than_its_bound():
    s = Scratch(max_bytes=1 << 20)
    assert s.borrow()
    try:
        small = s.tensor("a", 16, 1024, torch.float32)  # 64 KiB: kept
        assert small.shape == (16, 1024) and s.nbytes == 64 << 10
        big = s.tensor("a", 512, 1024, torch.float32)   # 2 MiB: this call's own
        assert big.shape == (512, 1024) and s.nbytes == 64 << 10
        assert s.tensor("b", 4, 4, torch.float64).dtype == torch.float64
    finally:
        s.give_back()


FAULTS = r'''
import resource, sys, numpy as np, torch
torch.set_num_threads(1)
from owdl_mesh.mesh.heap import tune_heap
assert tune_heap()
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.perception.rrf import random_rr
m = MLPLocalizer(100, 100, 4096, seed=0)
x = random_rr(np.random.default_rng(0), 1024, 100, 10).astype(np.float32)
m.answer(x, "probs")  # warm: the scratch is sized here
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    m.answer(x, "probs")
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 10)
'''


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc's mmap threshold and page-fault counts are what this is about")
def test_a_warm_model_faults_in_no_fresh_hidden_layer_per_call_under_a_pinned_heap():
    # Under tune_heap every buffer over 128 KiB is a fresh mapping; the 16 MiB hidden layer
    # of a batch of 1024 used to be faulted in page by page on every call (4,096 faults,
    # +45 % time). Now only the answer-sized buffers (400 KiB each) are fresh.
    r = subprocess.run([sys.executable, "-c", FAULTS], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    per_call = float(r.stdout)
    assert per_call < 1500, f"{per_call:.0f} page faults per call (the hidden layer is 4,096 pages)"
