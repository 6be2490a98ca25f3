"""A world build shows progress while the embedding GCN trains (issue 13: the bar froze ~60 s)."""

from __future__ import annotations

import dataclasses

from owdl_mesh.world import EMBEDDING_SESSION, TEST_SESSION, WorldConfig
from owdl_mesh.world.build import build_world_dir


def test_the_gcn_trains_under_its_own_per_epoch_bar(tmp_path, capsys):
    cfg = dataclasses.replace(WorldConfig.tiny(), sessions=(EMBEDDING_SESSION, TEST_SESSION),
                              views_per_class=4, gcn_epochs=3)
    build_world_dir(cfg, tmp_path / "w", progress=True, workers=1)
    err = capsys.readouterr().err
    assert "train GCN" in err and "/3 [" in err and "epoch" in err, err[-2000:]
    assert "training the GCN on " + EMBEDDING_SESSION in err


def test_no_bar_without_progress(tmp_path, capsys):
    cfg = dataclasses.replace(WorldConfig.tiny(), sessions=(EMBEDDING_SESSION, TEST_SESSION),
                              views_per_class=4, gcn_epochs=2)
    build_world_dir(cfg, tmp_path / "w", progress=False, workers=1)
    assert "train GCN" not in capsys.readouterr().err
