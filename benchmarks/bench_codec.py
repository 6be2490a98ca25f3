"""Bytes per sample and encode/decode speed of the compact sample-set codecs.

Reference (same run): the ``plain`` codec, and the bare float32 baseline of the issue
(``4·N`` bytes of question + ``4·C`` bytes of probabilities per sample, no framing).
Samples: random k-hot RR questions (k = 10, N = C = 100) answered by a
:class:`~owdl_mesh.localizers.prototype.PrototypeLocalizer` of 10 classes, the shape of a
data-free reply; the ``mixed`` rows make 10 % of the questions dense (the ``random``
scheme's noise), which the codec sends as float32.

Run: ``.venv/bin/python benchmarks/bench_codec.py [--n 1000] [--repeat 20]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from owdl_mesh.localizers.base import top1
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.transfer.samples import SampleSet


def _samples(kind: str, n: int, dense_share: float, seed: int = 0) -> SampleSet:
    rng = np.random.default_rng(seed)
    x = random_rr(rng, n, 100, 10)
    dense = rng.random(n) < dense_share
    x[dense] = rng.random((int(dense.sum()), 100)).astype(np.float32)
    loc = PrototypeLocalizer.random(np.arange(10) * 9 + 4, seed=3)
    y = loc.answer(x, kind)
    return SampleSet(x, y, top1(y, kind), np.zeros(n, np.uint8), kind, 100)


def _rate(fn, n: int, repeat: int) -> float:
    fn()  # warm
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return n * repeat / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="samples per set (default 1000)")
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    baseline = 100 * 4 + 100 * 4
    print(f"sample sets of {a.n} samples, N = C = 100, k = 10; baseline float32 x + float32 probs "
          f"= {baseline} B/sample")
    print(f"{'kind':6} {'rows':6} {'codec':9} {'B/sample':>9} {'plain B/s':>9} {'vs f32':>7} "
          f"{'vs plain':>8} {'enc ksmp/s':>10} {'plain enc':>9} {'dec ksmp/s':>10} {'plain dec':>9} "
          f"{'max|dy|':>8}")
    for kind in ("probs", "ranks", "label"):
        for rows, share in (("k-hot", 0.0), ("mixed", 0.1)):
            s = _samples(kind, a.n, share)
            plain = s.encode("plain")
            enc_p = _rate(lambda: s.encode("plain"), a.n, a.repeat)
            dec_p = _rate(lambda: SampleSet.decode(plain), a.n, a.repeat)
            for codec in ("compact", "compact8"):
                if kind != "probs" and codec == "compact8":
                    continue  # identical to compact for ranks/label
                buf = s.encode(codec)
                d = SampleSet.decode(buf)
                dy = float(np.abs(d.y.astype(np.float64) - s.y).max())
                enc = _rate(lambda: s.encode(codec), a.n, a.repeat)
                dec = _rate(lambda: SampleSet.decode(buf), a.n, a.repeat)
                bps, pbps = len(buf) / a.n, len(plain) / a.n
                print(f"{kind:6} {rows:6} {codec:9} {bps:9.1f} {pbps:9.1f} {baseline / bps:6.1f}x "
                      f"{pbps / bps:7.1f}x {enc / 1e3:10.0f} {enc_p / 1e3:9.0f} {dec / 1e3:10.0f} "
                      f"{dec_p / 1e3:9.0f} {dy:8.5f}")


if __name__ == "__main__":
    main()
