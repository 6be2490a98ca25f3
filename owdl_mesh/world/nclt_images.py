"""NCLT from raw camera images: segment them, cache the label maps, then read as usual.

Layout under ``root`` (besides the ground truth of :mod:`owdl_mesh.world.nclt`)::

    root/images/<date>/lb3/<camera>/<utime>.<ext>     NCLT's own layout (Ladybug3)
    root/images/<date>/<camera>/<utime>.<ext>         or without the lb3 level

``<ext>`` is one of :data:`IMAGE_SUFFIXES`. :func:`segment_nclt_images` runs a segmenter
over every image and writes one label map PNG per image into
``<cache>/nclt-labels-<key>/<date>/<camera>/<utime>.png``, where ``key`` digests the root,
the camera and the segmenter's ``identity``; :func:`owdl_mesh.world.nclt.load_nclt` then
reads that folder as its ``labels_dir``.

* **Resume**: a label map that exists is not made again, and each is written to a
  temporary name and renamed into place, so an interrupted run (Ctrl-C, a crash, a full
  disk) leaves only whole maps and the next run carries on where it stopped.
* **Bad images** are skipped, each with one line on stderr naming the file and why, and
  counted by reason (:data:`SKIP_REASONS`): ``corrupt`` (not a decodable image),
  ``wrong_size`` (not the most common size of the camera's images), ``missing`` (listed but
  gone: a dangling link, or deleted since the listing). The run never stops for them;
  the counts come back in :class:`SegmentReport` and the CLI prints them at the end.
* **Progress**: a bar with images per second (``tqdm``), on stderr.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from owdl_mesh.errors import NCLTError
from owdl_mesh.perception.segment import Segmenter, segment

__all__ = ["IMAGE_SUFFIXES", "SKIP_REASONS", "SegmentReport", "image_folder", "labels_cache_dir",
           "segment_nclt_images"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".ppm", ".bmp")
SKIP_REASONS = ("corrupt", "wrong_size", "missing")


@dataclass
class SegmentReport:
    """What :func:`segment_nclt_images` did: counts over all sessions.

    ``segmented`` maps made now; ``cached`` maps found from an earlier run; ``skipped``
    images per reason of :data:`SKIP_REASONS`; ``seconds`` wall time; ``labels_dir`` the
    folder to hand to ``load_nclt``.
    """

    labels_dir: Path
    segmented: int = 0
    cached: int = 0
    skipped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SKIP_REASONS, 0))
    seconds: float = 0.0

    @property
    def n_skipped(self) -> int:
        """Images skipped for any reason (the sum over :data:`SKIP_REASONS`)."""
        return sum(self.skipped.values())

    def summary(self) -> str:
        """One line: images made, found, skipped by reason, and the rate."""
        rate = self.segmented / self.seconds if self.seconds > 0 else 0.0
        skipped = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in self.skipped.items())
        return (f"segmented {self.segmented} images ({rate:.1f} images/s), {self.cached} from "
                f"an earlier run, skipped {self.n_skipped} ({skipped}); label maps in {self.labels_dir}")


def image_folder(root: Path, session: str, camera: str) -> Path:
    """``images/<date>/lb3/<camera>`` when it exists, else ``images/<date>/<camera>``."""
    lb3 = root / "images" / session / "lb3" / camera
    return lb3 if lb3.is_dir() else root / "images" / session / camera


def labels_cache_dir(root: Path, camera: str, segmenter: Segmenter, cache_dir: Path) -> Path:
    """Where the label maps of ``segmenter`` on ``root``'s ``camera`` images are cached."""
    blob = f"{Path(root).resolve()}\0{camera}\0{segmenter.identity}"
    return cache_dir / f"nclt-labels-{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


def _read_rgb(path: Path) -> np.ndarray:
    """The image as ``(H, W, 3)`` uint8; raises FileNotFoundError (missing) or ValueError (corrupt)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            rgb = im.convert("RGB")
    except FileNotFoundError:
        raise
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        raise ValueError(f"{type(exc).__name__}: {exc}") from None
    return np.asarray(rgb, dtype=np.uint8)


def _write_png(path: Path, label_map: np.ndarray) -> None:
    from PIL import Image

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    Image.fromarray(label_map, mode="L").save(tmp, format="PNG")
    os.replace(tmp, path)


def segment_nclt_images(root: str | Path, segmenter: Segmenter, sessions: list[str], *,
                        camera: str = "Cam1", cache_dir: str | Path, progress: bool = True,
                        say: Callable[[str], None] | None = None) -> SegmentReport:
    """Segment every camera image of ``sessions`` under ``root`` into the label-map cache.

    Parameters
    ----------
    root: the NCLT root (see the module docstring for where images are looked for).
    segmenter: any :class:`~owdl_mesh.perception.segment.Segmenter`.
    sessions: the dates to do.
    camera: the camera folder.
    cache_dir: where ``nclt-labels-<key>/`` goes.
    progress: show the bar.
    say: where one-line notices go (default: stderr).

    Raises
    ------
    NCLTError
        A session has no image folder.
    SegmenterError
        The segmenter fails or breaks its contract (images already done stay done).
    """
    rt = Path(root).expanduser()
    out = labels_cache_dir(rt, camera, segmenter, Path(cache_dir).expanduser())
    report = SegmentReport(labels_dir=out)
    tell = say or (lambda line: print(line, file=sys.stderr, flush=True))
    todo: list[tuple[str, Path, Path]] = []
    listed: list[Path] = []
    for s in sessions:
        folder = image_folder(rt, s, camera)
        if not folder.is_dir():
            raise NCLTError(f"session {s}: no camera images in {rt / 'images' / s / 'lb3' / camera} "
                            f"or {rt / 'images' / s / camera}")
        dest = out / s / camera
        dest.mkdir(parents=True, exist_ok=True)
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() not in IMAGE_SUFFIXES or not p.stem.isdigit():
                continue
            listed.append(p)
            target = dest / f"{p.stem}.png"
            if target.is_file():
                report.cached += 1
            else:
                todo.append((s, p, target))
    from tqdm import tqdm

    # The camera's size is the most common one among all its images (headers only), so it
    # neither depends on which image sorts first nor changes when a run resumes.
    sizes = {camera: _common_shape(listed)} if todo else {}
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), desc=f"segmenting {camera} ({segmenter.name})", unit="img",
               file=sys.stderr, disable=not progress, leave=False, dynamic_ncols=True)
    try:
        for batch in _batches(todo, camera, sizes, report, tell, max(1, int(segmenter.batch_size))):
            maps = segment(segmenter, np.stack([img for _, img in batch]))
            for (target, _), lm in zip(batch, maps):
                _write_png(target, lm)
            report.segmented += len(batch)
            bar.update(len(batch))
    finally:
        bar.close()
        report.seconds = time.perf_counter() - t0
    return report


def _common_shape(paths: list[Path]) -> tuple[int, ...]:
    """The most common ``(H, W, 3)`` among the images' headers (unreadable ones ignored)."""
    from collections import Counter

    from PIL import Image

    seen: Counter[tuple[int, ...]] = Counter()
    for p in paths:
        try:
            with Image.open(p) as im:
                seen[(im.height, im.width, 3)] += 1
        # Only a guess of the common size: a corrupt or missing image is reported, with its
        # reason, by the reading pass that follows; here it just does not vote.
        except Exception:  # noqa: S112
            continue
    return seen.most_common(1)[0][0] if seen else (0, 0, 3)


def _batches(todo: list[tuple[str, Path, Path]], camera: str, sizes: dict[str, tuple[int, ...]],
             report: SegmentReport, tell: Callable[[str], None],
             size: int) -> Iterator[list[tuple[Path, np.ndarray]]]:
    """Read images in order, skipping bad ones; yield batches of one size."""
    batch: list[tuple[Path, np.ndarray]] = []
    for _, path, target in todo:
        try:
            img = _read_rgb(path)
        except FileNotFoundError:
            _skip(report, tell, "missing", path, "listed but not there (a dangling link, or deleted)")
            continue
        except ValueError as exc:
            _skip(report, tell, "corrupt", path, f"not a readable image ({exc})")
            continue
        want = sizes.get(camera, img.shape)
        if img.shape != want:
            _skip(report, tell, "wrong_size", path,
                  f"{img.shape[1]}x{img.shape[0]} (most of this camera's images are {want[1]}x{want[0]})")
            continue
        batch.append((target, img))
        if len(batch) >= size:
            yield batch
            batch = []
    if batch:
        yield batch


def _skip(report: SegmentReport, tell: Callable[[str], None], reason: str, path: Path, why: str) -> None:
    from owdl_mesh.cli.safe_text import printable

    report.skipped[reason] += 1
    tell(printable(f"owdl: skipped {path}: {why}"))
