"""Camera images of the synthetic world through the front end: image -> ... -> RRF features."""

import numpy as np
import pytest
import torch
from torch import nn

from owdl_mesh.errors import ConfigError
from owdl_mesh.perception.frontend import STAGES, FrontEnd
from owdl_mesh.perception.segment import PaletteSegmenter, TorchSegmenter, segment
from owdl_mesh.world import tiny_world
from owdl_mesh.world.images import image_rng, render_images


@pytest.fixture(scope="module")
def world():
    return tiny_world()


def _views(world, session, index):
    maps = np.stack([world.label_map(session, int(i)) for i in index])
    return maps


def test_flat_images_through_the_palette_segmenter_give_the_label_map_features(world):
    """The image path and the label-map path are the same code after segmentation: with an
    exact segmenter, the features are the world's own, bit for bit."""
    s = world.test_session
    index = np.arange(0, len(world.features(s)), 3)
    images = np.stack([world.image(s, int(i), style="flat") for i in index])
    out = FrontEnd.of_world(world, PaletteSegmenter())(images)
    feats = world.features(s).select(index)
    assert (out.label_maps == _views(world, s, index)).all()
    pg, _ = world.packed_graphs(s)
    assert out.graphs.to_list() == pg.select(index).to_list()
    np.testing.assert_allclose(out.probs, feats.probs, rtol=0, atol=1e-6)
    assert np.array_equal(out.x, feats.x)
    assert set(out.seconds) == set(STAGES)


def test_textured_images_are_deterministic_per_view_and_need_a_real_segmenter(world):
    s_dark, s_bright = "2012-02-12", world.embedding_session
    a = world.image(s_dark, 5)
    assert np.array_equal(a, world.image(s_dark, 5))
    assert not np.array_equal(a, world.image(s_dark, 6))
    # same label map under two sessions' light: different pictures
    lm = world.label_map(s_bright, 5)[None]
    one = render_images(lm, seed=0, session=s_bright, rngs=[image_rng(0, s_bright, 0, 5)])
    two = render_images(lm, seed=0, session=s_dark, rngs=[image_rng(0, s_dark, 0, 5)])
    assert np.abs(one.astype(int) - two.astype(int)).mean() > 10
    # nearest palette colour gets a sizeable share of pixels wrong in the dark
    index = np.arange(0, 256, 8)
    imgs = np.stack([world.image(s_dark, int(i)) for i in index])
    acc = (segment(PaletteSegmenter(), imgs) == _views(world, s_dark, index)).mean()
    assert acc < 0.8
    with pytest.raises(ConfigError, match="image style"):
        render_images(lm, seed=0, session=s_dark, rngs=[], style="sketch")
    with pytest.raises(ConfigError, match="one generator per label map"):
        render_images(lm, seed=0, session=s_dark, rngs=[])


def _train_small_net(world, sessions, steps=240):
    """A three-layer CNN trained on textured images of a few sessions (about 5 s on one core)."""
    torch.manual_seed(0)
    images, maps = [], []
    for s in sessions:
        for i in range(0, 256, 4):
            images.append(world.image(s, i))
            maps.append(world.label_map(s, i))
    net = nn.Sequential(nn.Conv2d(3, 24, 3, padding=1), nn.ReLU(), nn.Conv2d(24, 24, 3, padding=1),
                        nn.ReLU(), nn.Conv2d(24, 19, 1))
    seg = TorchSegmenter(net, name="small-cnn", identity="small-cnn:test", batch_size=64)
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div(255)
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    x = (x - mean) / std
    y = torch.from_numpy(np.stack(maps).astype(np.int64))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    net.train()
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        idx = torch.randint(0, len(x), (32,), generator=gen)
        loss = nn.functional.cross_entropy(net(x[idx]), y[idx], ignore_index=255)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    return seg


@pytest.mark.slow
def test_a_small_network_trained_on_rendered_images_gives_features_close_to_the_label_maps(world):
    """Stated distance: on the test session (light it was not trained on), the GCN's
    P(c | view) from segmented images is within a mean total-variation distance of 0.25 of
    the one from the true label maps, and the two agree on the top-1 place for at least 70 %
    of views; nearest palette colour is far worse (TV > 0.3), so the test is not trivial.
    Measured when written: TV 0.13, agreement 0.80, pixels 97.5 % (palette: 0.43, 0.33, 70 %)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seg = _train_small_net(world, [world.embedding_session, "2012-02-12", "2012-01-22", "2012-11-04"])
        s = world.test_session
        index = np.arange(0, 256, 2)
        images = np.stack([world.image(s, int(i)) for i in index])
        maps = _views(world, s, index)
        net_fe = FrontEnd.of_world(world, seg)
        ref = net_fe.from_label_maps(maps)
        got = net_fe(images)
        base = FrontEnd.of_world(world, PaletteSegmenter())(images)
    finally:
        torch.set_num_threads(prev)

    def tv(p):
        return float((0.5 * np.abs(p - ref.probs).sum(axis=1)).mean())

    assert (got.label_maps == maps).mean() > 0.93
    assert tv(got.probs) < 0.25
    assert (got.probs.argmax(1) == ref.probs.argmax(1)).mean() >= 0.70
    assert tv(base.probs) > 0.3


def test_world_show_draws_the_image_its_label_map_and_its_scene_graph(tmp_path, capsys):
    from PIL import Image

    from owdl_mesh.cli.main import main
    from owdl_mesh.cli.world_show import _centroids
    from owdl_mesh.perception.scene_graph import build_scene_graph

    out = tmp_path / "show.png"
    assert main(["world", "show", "--preset", "tiny", "--resolution", "160x120", "--style", "flat",
                 "--place", "3", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    with Image.open(out) as im:
        assert im.width > 1000 and im.height > 200
    # an image file through a segmenter: the same picture of the same view
    flat = tmp_path / "flat.png"
    import dataclasses

    from owdl_mesh.world import WorldConfig
    from owdl_mesh.world.images import render_images
    from owdl_mesh.world.synthetic import Campus, render_view

    cfg = dataclasses.replace(WorldConfig.tiny(), resolution=(160, 120))
    lm, _ = render_view(cfg, "2012-08-04", 3, 3, Campus(cfg))
    Image.fromarray(render_images(lm[None], seed=0, session="2012-08-04", rngs=[], style="flat")[0]).save(flat)
    assert main(["world", "show", "--image", str(flat), "--segmenter", "palette", "--out", str(out)]) == 0
    g = build_scene_graph(lm)
    assert f"{g.n_nodes} nodes, {len(g.edges)} edges" in said
    assert said.split(": ", 1)[1] == capsys.readouterr().out.split(": ", 1)[1]
    assert len(_centroids(lm)) == g.n_nodes
    assert main(["world", "show", "--resolution", "640", "--out", str(out)]) == 2
    assert "--resolution is WIDTHxHEIGHT" in capsys.readouterr().err
