"""Segmenters: the 19 -> 7 table, the contract segment() enforces, the built-ins, plug-ins."""

import os
import socket
import sys
import textwrap

import numpy as np
import pytest

from owdl_mesh.errors import ImageError, SegmenterError
from owdl_mesh.perception.labels import CATEGORIES, CATEGORY_OF_TRAIN_ID, TRAIN_IDS
from owdl_mesh.perception.scene_graph import build_scene_graphs
from owdl_mesh.perception.segment import (
    ENTRY_POINT_GROUP,
    PALETTE,
    TRAIN_ID_OF_CATEGORY,
    PaletteSegmenter,
    Segmenter,
    load_segmenter,
    segment,
)

#: The table docs/world.md prints: Cityscapes' 19 trainIds -> the paper's seven categories.
DOCUMENTED_TABLE = {
    "road": "road", "sidewalk": "road", "building": "building", "wall": "others",
    "fence": "others", "pole": "pole", "traffic light": "sign", "traffic sign": "sign",
    "vegetation": "tree", "terrain": "others", "sky": "sky", "person": "others",
    "rider": "others", "car": "others", "truck": "others", "bus": "others", "train": "others",
    "motorcycle": "others", "bicycle": "others",
}


def test_the_19_to_7_table_is_the_documented_one():
    got = {TRAIN_IDS[t]: CATEGORIES[CATEGORY_OF_TRAIN_ID[t]] for t in range(19)}
    assert got == DOCUMENTED_TABLE
    assert CATEGORY_OF_TRAIN_ID[255] == 255 and (CATEGORY_OF_TRAIN_ID[19:255] == 255).all()
    # each category's stand-in trainId maps back to it
    for ci, name in enumerate(CATEGORIES):
        assert CATEGORY_OF_TRAIN_ID[TRAIN_ID_OF_CATEGORY[name]] == ci
    with open(os.path.join(os.path.dirname(__file__), "..", "..", "docs", "world.md")) as f:
        doc = f.read()
    for train_name, cat in DOCUMENTED_TABLE.items():
        assert f"| {train_name} | {cat} |" in doc, train_name


def _palette_image():
    """Every trainId and void as a flat colour block, 20 x 40 px."""
    labels = np.array(list(range(19)) + [255], dtype=np.uint8)
    lm = np.repeat(np.repeat(labels.reshape(4, 5), 5, 0), 8, 1)
    lut = np.zeros((256, 3), np.uint8)
    lut[:19] = PALETTE
    return lut[lm], lm


def test_palette_segmenter_is_exact_on_flat_colours_and_batches():
    img, lm = _palette_image()
    seg = PaletteSegmenter()
    assert isinstance(seg, Segmenter)
    out = segment(seg, np.stack([img] * 37))   # more than one batch of 16
    assert out.dtype == np.uint8 and out.shape == (37, *lm.shape)
    assert (out == lm).all()


class _Fixed:
    """A segmenter that answers whatever it was built with (to test the checks)."""

    name = "fixed"
    identity = "fixed"
    batch_size = 3

    def __init__(self, answer, outputs="train_ids"):
        self.answer, self.outputs, self.calls = answer, outputs, []

    def __call__(self, images):
        self.calls.append(len(images))
        return self.answer(images)


def test_segment_checks_what_a_segmenter_returns():
    imgs = np.zeros((5, 6, 8, 3), np.uint8)
    ok = _Fixed(lambda im: np.full(im.shape[:3], 8, np.int64))
    assert (segment(ok, imgs) == 8).all() and ok.calls == [3, 2]
    for answer, match in [
        (lambda im: np.zeros(im.shape[:3], np.float32), "dtype float32"),
        (lambda im: np.zeros((len(im), 6, 7), np.uint8), r"returned shape \(\d, 6, 7\)"),
        (lambda im: np.full(im.shape[:3], 19, np.uint8), r"labels \[19\]"),
        (lambda im: [[0]], "must return a numpy array"),
        (lambda im: 1 / 0, "failed: ZeroDivisionError"),
    ]:
        with pytest.raises(SegmenterError, match=match):
            segment(_Fixed(answer), imgs)
    # categories 0..6 come out as their stand-in trainIds, so the graph is the same
    cats = np.arange(7, dtype=np.uint8).repeat(8).reshape(1, 7, 8).repeat(1, 0)
    seg = _Fixed(lambda im: np.broadcast_to(cats, im.shape[:3]).copy(), outputs="categories")
    out = segment(seg, np.zeros((1, 7, 8, 3), np.uint8))
    assert out[0, :, 0].tolist() == [TRAIN_ID_OF_CATEGORY[c] for c in CATEGORIES]
    with pytest.raises(SegmenterError, match=r"labels \[7\]"):
        segment(_Fixed(lambda im: np.full(im.shape[:3], 7, np.uint8), outputs="categories"),
                np.zeros((1, 2, 2, 3), np.uint8))


@pytest.mark.parametrize("images, match", [
    (np.zeros((2, 4, 4), np.uint8), r"shape \(B, H, W, 3\)"),
    (np.zeros((2, 4, 4, 3), np.float32), "must be uint8"),
    (np.zeros((2, 0, 4, 3), np.uint8), "empty side"),
    ([[1, 2, 3]], "numpy array"),
])
def test_bad_images_are_refused(images, match):
    with pytest.raises(ImageError, match=match):
        segment(PaletteSegmenter(), images)


PLUGIN = textwrap.dedent("""
    import numpy as np

    class Sky:
        name = "sky-only"
        identity = "sky-only:1"
        outputs = "categories"
        batch_size = 4

        def __call__(self, images):
            return np.zeros(images.shape[:3], np.uint8)

    def make_segmenter():
        return Sky()
""")


def test_custom_segmenters_plug_in_by_file_module_attr_and_entry_point(tmp_path, monkeypatch):
    (tmp_path / "skyseg.py").write_text(PLUGIN)
    by_file = load_segmenter(str(tmp_path / "skyseg.py"))
    assert by_file.name == "sky-only"
    monkeypatch.syspath_prepend(str(tmp_path))
    assert load_segmenter("skyseg:make_segmenter").identity == "sky-only:1"
    assert load_segmenter("skyseg:Sky").outputs == "categories"
    # an installed distribution's entry point, found by importlib.metadata on sys.path
    dist = tmp_path / "skyseg_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: skyseg-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nsky = skyseg:make_segmenter\n")
    seg = load_segmenter("sky")
    assert (segment(seg, np.zeros((1, 3, 3, 3), np.uint8)) == TRAIN_ID_OF_CATEGORY["sky"]).all()
    with pytest.raises(SegmenterError, match="unknown segmenter 'skyy'"):
        load_segmenter("skyy")
    with pytest.raises(SegmenterError, match="does not exist"):
        load_segmenter(str(tmp_path / "missing.py"))
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(SegmenterError, match="neither 'segmenter' nor 'make_segmenter'"):
        load_segmenter(str(tmp_path / "empty.py"))
    with pytest.raises(SegmenterError, match="is not a segmenter"):
        load_segmenter("skyseg:np")
    sys.modules.pop("skyseg", None)


@pytest.mark.slow  # importing transformers' SegFormer takes seconds
def test_segformer_plumbing_with_random_weights():
    pytest.importorskip("transformers")
    from owdl_mesh.perception.segment import SegFormerSegmenter

    seg = SegFormerSegmenter.random(0, hidden_sizes=[8, 16, 24, 32], decoder_hidden_size=16,
                                    num_attention_heads=[1, 1, 1, 1])
    imgs = np.random.default_rng(0).integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    out = segment(seg, imgs)
    assert out.shape == (3, 48, 64) and out.dtype == np.uint8 and out.max() <= 18
    assert len(build_scene_graphs(out)) == 3
    again = segment(seg, imgs)
    assert (again == out).all()
    small = SegFormerSegmenter.random(0, input_size=(128, 96), hidden_sizes=[8, 16, 24, 32],
                                      decoder_hidden_size=16, num_attention_heads=[1, 1, 1, 1])
    assert segment(small, imgs).shape == (3, 48, 64)   # back at the image's size
    with pytest.raises(SegmenterError, match="cannot load SegFormer weights"):
        SegFormerSegmenter("/nonexistent/segformer", local_files_only=True)
    with pytest.raises(SegmenterError, match="cannot load SegFormer weights '/nonexistent/dir'"):
        load_segmenter("segformer:/nonexistent/dir@320x240")
    with pytest.raises(SegmenterError, match="at least 32x32"):
        load_segmenter("segformer@16x12")


def _hub_reachable() -> bool:
    try:
        socket.create_connection(("huggingface.co", 443), timeout=3).close()
        return True
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("OWDL_REAL_WEIGHTS") != "1",
                    reason="downloads SegFormer-B0 (15 MB): OWDL_REAL_WEIGHTS=1 and network")
def test_real_segformer_weights_label_a_synthetic_street():
    """How a user runs the real weights (README): the sky is up and the road is down."""
    pytest.importorskip("transformers")
    if not _hub_reachable():
        pytest.skip("no network to the model hub")
    import dataclasses

    from owdl_mesh.world import WorldConfig
    from owdl_mesh.world.images import image_rng, render_images
    from owdl_mesh.world.synthetic import Campus, render_view

    cfg = dataclasses.replace(WorldConfig.quick(), resolution=(640, 480))
    lm, _ = render_view(cfg, "2012-04-29", 5, 3, Campus(cfg))
    img = render_images(lm[None], seed=0, session="2012-04-29", rngs=[image_rng(0, "2012-04-29", 5, 3)])
    out = segment(load_segmenter("segformer"), img)[0]
    cats = CATEGORY_OF_TRAIN_ID[out]
    assert np.bincount(cats[:60].ravel(), minlength=256).argmax() == CATEGORIES.index("sky")
    assert np.bincount(cats[-60:].ravel(), minlength=256).argmax() == CATEGORIES.index("road")
