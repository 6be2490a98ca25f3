"""NCLT from raw camera images: segment, cache, resume, skip bad images, same world as from maps."""

import os
import shutil

import numpy as np
import pytest
from PIL import Image
from test_nclt import SESSIONS, make_fixture, small

from owdl_mesh.cli.main import main
from owdl_mesh.errors import NCLTError, SegmenterError
from owdl_mesh.perception.segment import PALETTE, PaletteSegmenter
from owdl_mesh.world import load_nclt
from owdl_mesh.world.nclt_images import labels_cache_dir, segment_nclt_images

_LUT = np.zeros((256, 3), np.uint8)
_LUT[:19] = PALETTE


def images_fixture(root, views=6):
    """make_fixture's label maps drawn as flat-colour camera images in NCLT's images/ layout,
    plus one corrupt file, one image of the wrong size and one dangling link per session."""
    make_fixture(root, views=views)
    for s in SESSIONS:
        cam = root / "images" / s / "lb3" / "Cam1"
        cam.mkdir(parents=True)
        for p in sorted((root / "labels" / s / "Cam1").glob("*.png")):
            Image.fromarray(_LUT[np.asarray(Image.open(p))]).save(cam / p.name)
        (cam / "1000000000000001.png").write_bytes(b"\x89PNG not really")
        Image.fromarray(np.zeros((10, 20, 3), np.uint8)).save(cam / "1000000000000002.png")
        os.symlink(cam / "gone.png", cam / "1000000000000003.png")
        (cam / "notes.txt").write_text("not an image")
    labels = root / "labels"
    shutil.move(labels, root / "labels-reference")
    return root


class Interrupting:
    """The palette segmenter, Ctrl-C'd on its ``stop_at``-th call."""

    name, identity, outputs, batch_size = "palette", "palette:cityscapes", "train_ids", 4

    def __init__(self, stop_at=None):
        self.inner, self.calls, self.stop_at = PaletteSegmenter(), 0, stop_at

    def __call__(self, images):
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt
        return self.inner(images)


def test_segmented_images_give_the_world_the_label_maps_give(tmp_path):
    root = images_fixture(tmp_path / "nclt")
    lines = []
    rep = segment_nclt_images(root, PaletteSegmenter(), list(SESSIONS), cache_dir=tmp_path / "c",
                              progress=False, say=lines.append)
    n_good = sum(len(list((root / "labels-reference" / s / "Cam1").glob("*.png"))) for s in SESSIONS)
    assert rep.segmented == n_good and rep.cached == 0
    assert rep.skipped == {"corrupt": 2, "wrong_size": 2, "missing": 2}
    assert len(lines) == 6 and all(line.startswith("owdl: skipped ") for line in lines)
    assert sum("not a readable image" in line for line in lines) == 2
    assert sum("20x10 (most of this camera's images are 40x30)" in line for line in lines) == 2
    assert sum("listed but not there" in line for line in lines) == 2
    for s in SESSIONS:
        for p in (root / "labels-reference" / s / "Cam1").glob("*.png"):
            assert np.array_equal(np.asarray(Image.open(rep.labels_dir / s / "Cam1" / p.name)),
                                  np.asarray(Image.open(p)))
    from_images = load_nclt(root, small(), cache_dir=tmp_path / "c", progress=False, labels_dir=rep.labels_dir)
    shutil.copytree(root / "labels-reference", root / "labels")
    from_maps = load_nclt(root, small(), cache_dir=tmp_path / "c", progress=False)
    assert from_images.path != from_maps.path
    for s in SESSIONS:
        a, b = from_images.features(s), from_maps.features(s)
        assert np.array_equal(a.cls, b.cls) and np.array_equal(a.x, b.x)


def test_an_interrupted_run_resumes_where_it_stopped(tmp_path):
    root = images_fixture(tmp_path / "nclt")
    first = Interrupting(stop_at=3)
    with pytest.raises(KeyboardInterrupt):
        segment_nclt_images(root, first, list(SESSIONS), cache_dir=tmp_path / "c", progress=False,
                            say=lambda _: None)
    out = labels_cache_dir(root, "Cam1", first, tmp_path / "c")
    done = sorted(out.rglob("*.png"))
    assert len(done) == 8                       # two whole batches of 4
    assert not list(out.rglob(".*tmp*"))        # no torn file
    again = segment_nclt_images(root, Interrupting(), list(SESSIONS), cache_dir=tmp_path / "c",
                                progress=False, say=lambda _: None)
    n_good = len(list((root / "labels-reference").rglob("*.png")))
    assert again.cached == 8 and again.segmented == n_good - 8
    # the wrong-size image is still wrong next time: the size is the camera's most common one
    assert again.skipped["wrong_size"] == 2


def test_world_build_segments_nclt_images_from_the_command_line(tmp_path, capsys):
    root = images_fixture(tmp_path / "nclt", views=4)
    argv = ["world", "build", "--nclt", str(root), "--segmenter", "palette",
            "--cache-dir", str(tmp_path / "c"), "--no-progress", "--format", "json"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "owdl: skipped " in err
    assert "segmented 34 images" in err and "skipped 6 (corrupt 2, wrong size 2, missing 2)" in err
    assert main(argv) == 0                       # second run: every map from the cache
    assert "segmented 0 images" in capsys.readouterr().err
    assert main(["world", "build", "--nclt", str(root), "--segmenter", "nosuch",
                 "--cache-dir", str(tmp_path / "c"), "--no-progress"]) == 2
    assert "owdl: error [segmenter]: unknown segmenter 'nosuch'" in capsys.readouterr().err
    assert main(["world", "build", "--preset", "tiny", "--segmenter", "palette"]) == 2
    assert "--segmenter goes with --nclt" in capsys.readouterr().err


def test_segmenting_errors_are_clear(tmp_path):
    root = images_fixture(tmp_path / "nclt", views=2)
    with pytest.raises(NCLTError, match="it has camera images: `owdl world build --nclt ROOT --segmenter NAME`"):
        load_nclt(root, small(), cache_dir=tmp_path / "c", progress=False)
    with pytest.raises(NCLTError, match="no camera images in"):
        segment_nclt_images(root, PaletteSegmenter(), ["2012-01-08"], cache_dir=tmp_path / "c",
                            progress=False)

    class Broken(Interrupting):
        def __call__(self, images):
            return np.zeros((1, 1, 1), np.uint8)

    with pytest.raises(SegmenterError, match="returned shape"):
        segment_nclt_images(root, Broken(), list(SESSIONS), cache_dir=tmp_path / "c", progress=False,
                            say=lambda _: None)


def test_the_progress_bar_shows_images_per_second(tmp_path, capsys):
    root = images_fixture(tmp_path / "nclt", views=2)
    segment_nclt_images(root, PaletteSegmenter(), list(SESSIONS), cache_dir=tmp_path / "c",
                        progress=True, say=lambda _: None)
    err = capsys.readouterr().err
    assert "segmenting Cam1 (palette)" in err and "img/s" in err
