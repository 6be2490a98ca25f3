"""The NCLT-format reader, on a small fixture in NCLT's own layout that the tests generate."""

import numpy as np
import pytest
from PIL import Image

from owdl_mesh.errors import LabelMapError, NCLTError
from owdl_mesh.world import NCLTConfig, WorldConfig, load_nclt
from owdl_mesh.world.nclt import match_utimes, read_groundtruth
from owdl_mesh.world.synthetic import Campus, render_view

SESSIONS = ("2012-04-29", "2012-08-04")
T0 = 1_335_700_000_000_000  # µs


def make_fixture(root, *, views=12, cfg=None):
    """Ground truth at 10 Hz along a line through 4 cells; label maps at 2 Hz, jittered."""
    cfg = cfg or WorldConfig(rows=2, cols=2, k=2, resolution=(40, 30))
    campus = Campus(cfg)
    (root / "ground_truth").mkdir(parents=True)
    for si, s in enumerate(SESSIONS):
        n = views * 4 * 5
        u = T0 + si * 10**12 + np.arange(n) * 100_000
        frac = np.arange(n) / n
        c_of = np.minimum((frac * 4).astype(int), 3)
        x = (c_of % 2) * 40 + 20 + 15 * np.sin(frac * 40)  # stays in its cell
        y = (c_of // 2) * 40 + 20.0
        lines = [f"{u[0] - 50},nan,nan,nan,nan,nan,nan", f"{u[0] - 20},nan,nan,nan,nan,nan,nan"]
        lines += [f"{u[i]},{x[i]:.3f},{y[i]:.3f},0.1,0.0,0.0,{0.01 * i:.4f}" for i in range(n)]
        lines.insert(5, "garbage,row")
        (root / "ground_truth" / f"groundtruth_{s}.csv").write_text("\n".join(lines) + "\n")
        cam = root / "labels" / s / "Cam1"
        cam.mkdir(parents=True)
        for i in range(0, n, 5):
            img, _ = render_view(cfg, s, int(c_of[i]), i, campus)
            Image.fromarray(img, mode="L").save(cam / f"{u[i] + 3_000}.png")
        Image.fromarray(img, mode="L").save(cam / f"{u[-1] + 10**9}.png")  # no pose near it
        (cam / "README.txt").write_text("not a label map")
    return root


def small(**kw):
    return NCLTConfig(rows=2, cols=2, k=2, gcn_width=16, gcn_epochs=3, **kw)


def test_reads_matches_and_reports_skips(tmp_path):
    root = make_fixture(tmp_path / "nclt")
    w = load_nclt(root, small(), cache_dir=tmp_path / "cache", progress=False)
    assert w.sessions == list(SESSIONS) and w.n_classes == 4
    assert w.embedding_session == "2012-04-29" and w.test_session == "2012-08-04"
    info = w.info()
    assert info["source"] == "nclt"
    assert info["skipped"]["2012-04-29"] == {"nan_rows": 2, "bad_rows": 1,
                                              "unmatched_images": 1, "other_files": 1}
    f = w.features("2012-08-04")
    assert len(f) == 48 and f.x.shape == (48, 4)
    assert np.array_equal(np.bincount(f.cls), [12, 12, 12, 12])
    assert np.array_equal(w.grid.class_of(f.pose[:, 0], f.pose[:, 1]), f.cls)
    assert set(w.gcn_accuracy) == set(SESSIONS)
    # an NCLT import is a feature space of its own (its own embedding GCN), recorded in its cache
    assert w.feature_space.startswith("fs1-") and info["feature_space"] == w.feature_space
    assert w.meta["feature_space"] == w.feature_space
    again = load_nclt(root, small(), cache_dir=tmp_path / "cache", progress=False)
    assert again.path == w.path and again.feature_space == w.feature_space
    # Changed data invalidates the cache.
    (root / "labels" / "2012-08-04" / "Cam1" / "README.txt").write_text("changed!")
    assert load_nclt(root, small(), cache_dir=tmp_path / "cache", progress=False).path != w.path


def test_groundtruth_and_matching_units(tmp_path):
    p = tmp_path / "groundtruth_2012-01-08.csv"
    p.write_text("30,1,2,3,0,0,0.5\n10,nan,nan,nan,nan,nan,nan\n20,4,5,6,0,0,0.1\n1,2,3\n")
    u, pose, skips = read_groundtruth(p)
    assert u.tolist() == [20, 30] and pose[:, 0].tolist() == [4.0, 1.0]
    assert skips == {"nan_rows": 1, "bad_rows": 1}
    idx = match_utimes(np.array([100, 200, 300]), np.array([90, 149, 151, 420, 300]), 50)
    assert idx.tolist() == [0, 0, 1, -1, 2]


def test_errors_are_clear(tmp_path):
    root = make_fixture(tmp_path / "nclt", views=2)
    cache = tmp_path / "cache"
    with pytest.raises(NCLTError, match="not a directory"):
        load_nclt(tmp_path / "nope", small(), cache_dir=cache)
    with pytest.raises(NCLTError, match="missing label-map folder .*Cam5"):
        load_nclt(root, small(camera="Cam5"), cache_dir=cache)
    with pytest.raises(NCLTError, match="missing .*groundtruth_2012-05-11.csv"):
        load_nclt(root, small(sessions=("2012-04-29", "2012-05-11")), cache_dir=cache)
    with pytest.raises(NCLTError, match="embedding session 2012-04-29"):
        load_nclt(root, small(sessions=("2012-08-04",)), cache_dir=cache)
    with pytest.raises(NCLTError, match="none of .* has a pose within 0"):
        load_nclt(root, small(tolerance_us=0), cache_dir=cache, progress=False)
    cam = root / "labels" / "2012-08-04" / "Cam1"
    bad = np.zeros((30, 40), dtype=np.uint8)
    bad[0, 0] = 50
    first = sorted(cam.glob("*.png"))[0]
    Image.fromarray(bad, mode="L").save(first)
    with pytest.raises(LabelMapError, match=rf"{first.name}.*unknown labels \[50\]"):
        load_nclt(root, small(), cache_dir=cache, progress=False)
    Image.fromarray(np.zeros((30, 40, 3), dtype=np.uint8)).save(first)
    with pytest.raises(NCLTError, match="single-channel"):
        load_nclt(root, small(), cache_dir=cache, progress=False)
    first.write_bytes(b"not a png")
    with pytest.raises(NCLTError, match="cannot read label map"):
        load_nclt(root, small(), cache_dir=cache, progress=False)
    assert not list(cache.glob(".nclt-*"))  # failed builds leave no temp dirs
