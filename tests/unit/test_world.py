"""The synthetic world: config, determinism, cache, datasets and the `owdl world` CLI."""

import dataclasses
import hashlib
import json
import time

import numpy as np
import pytest

from owdl_mesh.cli.main import main
from owdl_mesh.errors import ConfigError, DataError, WorldError
from owdl_mesh.perception.labels import TRAIN_IDS
from owdl_mesh.perception.rrf import khot_rrf
from owdl_mesh.perception.scene_graph import SceneGraph, build_scene_graph
from owdl_mesh.world import (
    ALL_SESSIONS,
    TRAINING_SESSIONS,
    FeatureSet,
    WorldConfig,
    cached_world,
    load_world,
)
from owdl_mesh.world.synthetic import Campus, render_view

PAPER_TRAINING_ORDER = [
    "2012-03-25", "2012-03-31", "2013-04-05", "2012-05-11", "2012-05-26", "2012-06-15",
    "2012-08-20", "2012-09-28", "2012-10-28", "2012-11-04", "2012-11-16", "2012-11-17",
    "2012-12-01", "2012-01-08", "2013-01-10", "2012-01-15", "2012-01-22", "2012-02-02",
    "2012-02-04", "2012-02-05", "2012-02-12", "2012-02-18", "2012-02-19", "2013-02-23",
    "2012-03-17"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("owdl_cache")


@pytest.fixture(scope="module")
def world(cache):
    return load_world(WorldConfig.tiny(), cache_dir=cache, progress=False, workers=1)


# -- config -------------------------------------------------------------------------------
def test_config_validates_and_keys_change_with_every_setting(tmp_path):
    base = WorldConfig.default()
    assert base.n_classes == 100 and base.views_per_class == 100 and len(base.sessions) == 27
    keys = {base.cache_key()}
    for change in ({"seed": 1}, {"difficulty": 0.3}, {"resolution": (80, 60)}, {"k": 5},
                   {"gcn_epochs": 3}):
        keys.add(dataclasses.replace(base, **change).cache_key())
    assert len(keys) == 6
    assert WorldConfig().cache_key() == base.cache_key()
    # Pinned: the default world's cache stays valid unless its data really changes.
    assert base.cache_key() == "120a459be1e64905"
    assert dataclasses.replace(base, embedding_views_per_class=100).cache_key() not in keys
    with pytest.raises(ConfigError, match="difficulty must be in 0..1"):
        WorldConfig(difficulty=1.5)
    with pytest.raises(ConfigError, match="unknown sessions"):
        WorldConfig(sessions=("2012-04-29", "1999-01-01"))
    with pytest.raises(ConfigError, match="embedding session"):
        WorldConfig(sessions=("2012-08-04",))
    with pytest.raises(TypeError):
        WorldConfig(0)  # keyword-only


def test_from_toml_reads_and_rejects_unknown_keys(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text("[world]\nseed = 4\nresolution = [80, 60]\ndifficulty = 0.4\n")
    cfg = WorldConfig.from_toml(p)
    assert (cfg.seed, cfg.resolution, cfg.difficulty) == (4, (80, 60), 0.4)
    p.write_text("seed = 4\ncolour = 'red'\n")
    with pytest.raises(ConfigError, match=r"unknown world setting\(s\): colour"):
        WorldConfig.from_toml(p)
    p.write_text("seed = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        WorldConfig.from_toml(p)


# -- rendering ----------------------------------------------------------------------------
def test_views_are_deterministic_valid_and_session_dependent():
    cfg = WorldConfig.tiny()
    campus = Campus(cfg)
    a, pa = render_view(cfg, "2012-08-04", 5, 3, campus)
    b, pb = render_view(cfg, "2012-08-04", 5, 3, Campus(cfg))
    assert a.dtype == np.uint8 and a.shape == (30, 40)
    assert np.array_equal(a, b) and np.array_equal(pa, pb)
    assert set(np.unique(a).tolist()) <= set(TRAIN_IDS) | {255}
    assert not np.array_equal(a, render_view(cfg, "2012-08-04", 5, 4, campus)[0])
    assert not np.array_equal(a, render_view(cfg, "2012-02-12", 5, 3, campus)[0])
    assert isinstance(build_scene_graph(a), SceneGraph)


def test_view_bytes_are_pinned():
    # Golden digest: the same seed gives byte-identical label maps on any machine.
    cfg = WorldConfig(resolution=(64, 48))
    img, pose = render_view(cfg, "2012-04-29", 42, 7)
    digest = hashlib.sha256(img.tobytes() + pose.astype("<f8").tobytes()).hexdigest()
    assert digest == GOLDEN_VIEW_DIGEST


GOLDEN_VIEW_DIGEST = "38ab3c1987e54eb1d8f9881a08b599d811421df2188052023616c63718d89724"


# -- built world --------------------------------------------------------------------------
def test_world_interface(world):
    cfg = WorldConfig.tiny()
    assert world.sessions == sorted(ALL_SESSIONS) and len(world.sessions) == 27
    assert world.test_session == "2012-08-04" and world.embedding_session == "2012-04-29"
    assert world.training_sessions == PAPER_TRAINING_ORDER == list(TRAINING_SESSIONS)
    assert world.n_classes == 16 and world.grid.n_classes == 16
    assert set(world.gcn_accuracy) == set(world.sessions)
    # Far above chance (1/16) on the test session, even for the tiny world.
    assert world.gcn_accuracy[world.test_session] > 0.25
    f = world.features(world.test_session)
    n = 16 * cfg.views_per_class
    assert len(f) == n
    assert f.x.shape == f.probs.shape == (n, 16) and f.x.dtype == f.probs.dtype == np.float32
    assert f.cls.dtype == np.int64 and f.pose.shape == (n, 3) and f.pose.dtype == np.float32
    assert np.array_equal(f.x, khot_rrf(f.probs, cfg.k))
    assert (np.count_nonzero(f.x, axis=1) == cfg.k).all()
    assert np.array_equal(np.bincount(f.cls), np.full(16, cfg.views_per_class))
    # Poses lie in their class's cell.
    assert np.array_equal(world.grid.class_of(f.pose[:, 0], f.pose[:, 1]), f.cls)
    acc = float((f.probs.argmax(1) == f.cls).mean())
    assert acc == pytest.approx(world.gcn_accuracy[world.test_session])
    graphs, cls = world.graphs(world.embedding_session)
    assert len(graphs) == n and isinstance(graphs[0], SceneGraph) and np.array_equal(
        cls, world.features(world.embedding_session).cls)
    with pytest.raises(WorldError, match="unknown session"):
        world.features("2011-01-01")


def test_label_maps_rerender_to_the_stored_graphs(world):
    pg, cls = world.packed_graphs("2012-02-12")
    for i in (0, 37, len(cls) - 1):
        assert build_scene_graph(world.label_map("2012-02-12", i)) == pg.graph(i)
    with pytest.raises(WorldError, match="view index"):
        world.label_map("2012-02-12", len(cls))


def test_gcn_reloads_and_reproduces_probs(world):
    from owdl_mesh.perception.gcn import predict_probs

    graphs, _ = world.graphs(world.test_session)
    p = predict_probs(world.gcn(), graphs[:20])
    assert np.allclose(p, world.features(world.test_session).probs[:20], atol=1e-6)


def test_second_load_comes_from_cache(world, cache):
    meta = world.path / "meta.json"
    before = meta.stat().st_mtime_ns
    t = time.perf_counter()
    w2 = load_world(WorldConfig.tiny(), cache_dir=cache, progress=False)
    f = w2.features(w2.test_session)
    assert time.perf_counter() - t < 2.0
    assert meta.stat().st_mtime_ns == before and w2.path == world.path
    assert np.array_equal(f.probs, world.features(world.test_session).probs)
    other = dataclasses.replace(WorldConfig.tiny(), seed=9)
    assert cached_world(other, cache) is None


def test_workers_do_not_change_the_data(tmp_path):
    cfg = WorldConfig(rows=2, cols=2, views_per_class=6, embedding_views_per_class=9,
                      resolution=(32, 24), k=2, sessions=("2012-04-29", "2012-08-04"),
                      gcn_width=16, gcn_epochs=2)
    w1 = load_world(cfg, cache_dir=tmp_path / "a", progress=False, workers=1)
    w2 = load_world(cfg, cache_dir=tmp_path / "b", progress=False, workers=2)
    for s in w1.sessions:
        for a, b in zip(w1.packed_graphs(s)[0].__dict__.values(), w2.packed_graphs(s)[0].__dict__.values()):
            assert np.array_equal(a, b)
        assert np.array_equal(w1.features(s).probs, w2.features(s).probs)
    assert w1.sessions == ["2012-04-29", "2012-08-04"] and w1.training_sessions == []
    assert len(w1.features("2012-04-29")) == 36 and len(w1.features("2012-08-04")) == 24
    # The views a world shares with a bigger one are the same bytes.
    small = dataclasses.replace(cfg, views_per_class=3, embedding_views_per_class=None)
    w3 = load_world(small, cache_dir=tmp_path / "a", progress=False, workers=1)
    p3, c3 = w3.packed_graphs("2012-08-04")
    p1, c1 = w1.packed_graphs("2012-08-04")
    first3 = np.flatnonzero(np.tile(np.arange(6) < 3, 4))
    assert [p3.graph(i) for i in range(len(p3))] == [p1.graph(int(i)) for i in first3]


def test_feature_set_selection(world):
    f = world.features(world.embedding_session)
    sub = f.of_classes([3, 1])
    assert set(np.unique(sub.cls).tolist()) == {1, 3} and len(sub) == 32
    pc = f.per_class(5, seed=1)
    assert np.array_equal(np.bincount(pc.cls), np.full(16, 5))
    assert np.array_equal(pc.cls, f.per_class(5, seed=1).cls)
    assert np.array_equal(pc.pose, f.per_class(5, seed=1).pose)
    assert not np.array_equal(pc.pose, f.per_class(5, seed=2).pose)
    assert len(f.select(f.cls == 0)) == 16 and len(f.select(np.array([0, 5, 9]))) == 3
    with pytest.raises(DataError, match="mask must have shape"):
        f.select(np.ones(3, dtype=bool))
    with pytest.raises(DataError, match="one row per view"):
        FeatureSet(f.x[:2], f.probs, f.cls, f.pose)


def test_cli_build_and_info(world, cache, capsys):
    assert main(["world", "build", "--preset", "tiny", "--cache-dir", str(cache),
                 "--no-progress", "--format", "json"]) == 0
    built = json.loads(capsys.readouterr().out)
    assert built["path"] == str(world.path)
    assert main(["world", "info", "--preset", "tiny", "--cache-dir", str(cache)]) == 0
    text = capsys.readouterr().out
    assert "2012-08-04   test" in text and "GCN top-1" in text
    assert main(["world", "info", "--preset", "tiny", "--seed", "77", "--cache-dir",
                 str(cache)]) == 2
    assert "not built yet" in capsys.readouterr().err


def test_the_world_records_its_feature_space_digest(world):
    import torch

    from owdl_mesh.perception.feature_space import feature_space_digest

    blob = torch.load(world.path / "gcn.pt", weights_only=True)
    want = feature_space_digest(gcn_hparams=blob["hparams"], gcn_state=blob["state"],
                                grid=world.meta["grid"], k=world.k)
    assert world.meta["feature_space"] == want == world.feature_space == world.info()["feature_space"]
    # a cache written before digests existed computes it from its gcn.pt
    old = type(world)(world.path, world.config)
    del old.meta["feature_space"]
    assert old.feature_space == want
