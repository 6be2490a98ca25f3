"""Reader for NCLT-format data (the University of Michigan North Campus Long-Term dataset).

NCLT itself cannot be downloaded here; users who have it (and a Cityscapes segmenter) get
the same :class:`~owdl_mesh.world.World` interface as the synthetic campus.

Expected layout under ``root`` (``<date>`` is a session name such as ``2012-04-29``)::

    root/
      ground_truth/groundtruth_<date>.csv      (or root/groundtruth_<date>.csv)
      labels/<date>/<camera>/<utime>.png       semantic label maps, one per image

* ``groundtruth_<date>.csv`` is NCLT's own file: no header, one row per pose,
  ``utime, x, y, z, roll, pitch, yaw`` with ``utime`` in microseconds and the pose in NCLT's
  NED frame (metres, radians). Rows with NaN (NCLT has some at the start) are skipped and
  counted; rows that do not have 7 numeric fields are counted as bad and skipped.
* Each PNG is a single-channel 8-bit image of Cityscapes trainIds (0..18, 255 = void) —
  what any Cityscapes segmenter gives after ``argmax`` and mapping to trainIds; its name is
  the image's ``utime``. NCLT's Ladybug3 has six cameras ``Cam0..Cam5``; which one looks
  forward depends on how the head was mounted, so ``camera`` is a setting
  (:attr:`NCLTConfig.camera`, default ``Cam1``). Other files in the folder are counted as
  skipped.
* Each label map is given the pose with the nearest ``utime``; maps with no pose within
  ``tolerance_us`` are skipped and counted. A session with no matched map is an error.

The grid is the bounding box of all loaded trajectories (NED ``x`` north, ``y`` east),
``rows × cols`` cells; a view's class is the cell of its matched position; pose ``yaw`` is
NCLT's yaw. Skip counts are in ``World.info()["skipped"]`` and printed by the CLI.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from owdl_mesh.errors import ConfigError, LabelMapError, NCLTError
from owdl_mesh.perception.labels import check_label_map
from owdl_mesh.perception.scene_graph import PackedGraphs, build_scene_graphs
from owdl_mesh.places import PlaceGrid
from owdl_mesh.spec import RRF_K
from owdl_mesh.world.config import FORMAT_VERSION
from owdl_mesh.world.gcn_settings import GCNSettings
from owdl_mesh.world.sessions import EMBEDDING_SESSION, TEST_SESSION, TRAINING_SESSIONS

if TYPE_CHECKING:
    from owdl_mesh.world.cache import World

__all__ = ["NCLTConfig", "load_nclt", "read_groundtruth", "match_utimes", "discover_sessions"]


@dataclass(frozen=True, kw_only=True)
class NCLTConfig(GCNSettings):
    """Settings of the NCLT reader (see the module docstring for the layout); the
    ``gcn_*`` fields are :class:`~owdl_mesh.world.gcn_settings.GCNSettings`."""

    camera: str = "Cam1"
    sessions: tuple[str, ...] | None = None
    tolerance_us: int = 100_000
    rows: int = 10
    cols: int = 10
    k: int = RRF_K
    views_per_class: int | None = None
    seed: int = 0
    embedding_session: str = EMBEDDING_SESSION
    test_session: str = TEST_SESSION

    def __post_init__(self) -> None:
        if not self.camera or "/" in self.camera:
            raise ConfigError(f"camera must be a folder name such as 'Cam1' (got {self.camera!r})")
        if self.tolerance_us < 0:
            raise ConfigError(f"tolerance_us must be >= 0 (got {self.tolerance_us})")
        self.check_gcn_settings()
        for name in ("rows", "cols", "k"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1 (got {getattr(self, name)})")
        if self.views_per_class is not None and self.views_per_class < 1:
            raise ConfigError(f"views_per_class must be >= 1 or None (got {self.views_per_class})")
        if self.sessions is not None:
            object.__setattr__(self, "sessions", tuple(sorted(self.sessions)))

    def to_dict(self) -> dict[str, Any]:
        """Every setting by name, JSON-ready (``sessions`` as a list or None); what the
        world's cache key and ``meta.json`` record."""
        d = dataclasses.asdict(self)
        if d["sessions"] is not None:
            d["sessions"] = list(d["sessions"])
        return d


def _gt_path(root: Path, date: str) -> Path | None:
    for p in (root / "ground_truth" / f"groundtruth_{date}.csv", root / f"groundtruth_{date}.csv"):
        if p.is_file():
            return p
    return None


def read_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Read ``groundtruth_<date>.csv``: ``(utime int64 (n,), pose float64 (n, 6), skips)``.

    ``pose`` columns are ``x, y, z, roll, pitch, yaw``; rows with NaN or that are not 7
    numbers are dropped and counted in ``skips`` (``nan_rows``, ``bad_rows``). Rows are
    returned sorted by utime.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise NCLTError(f"cannot read ground truth {p}: {exc}") from None
    utimes, poses = [], []
    nan_rows = bad_rows = 0
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split(",")
        try:
            vals = [float(v) for v in fields]
        except ValueError:
            bad_rows += 1
            continue
        if len(vals) != 7:
            bad_rows += 1
            continue
        if not np.isfinite(vals).all():
            nan_rows += 1
            continue
        utimes.append(int(round(vals[0])))
        poses.append(vals[1:])
    if not utimes:
        raise NCLTError(f"{p} has no usable pose rows (expected 'utime,x,y,z,roll,pitch,yaw'; "
                        f"{nan_rows} NaN rows, {bad_rows} bad rows)")
    u = np.asarray(utimes, dtype=np.int64)
    order = np.argsort(u, kind="stable")
    return u[order], np.asarray(poses, dtype=np.float64)[order], {
        "nan_rows": nan_rows, "bad_rows": bad_rows}


def match_utimes(gt_utime: np.ndarray, img_utime: np.ndarray, tolerance_us: int) -> np.ndarray:
    """Index into ``gt_utime`` (sorted) of the nearest pose per image; -1 beyond tolerance."""
    g = np.asarray(gt_utime, dtype=np.int64)
    q = np.asarray(img_utime, dtype=np.int64)
    if len(g) == 0:
        return np.full(len(q), -1, dtype=np.int64)
    j = np.clip(np.searchsorted(g, q), 1, max(1, len(g) - 1)) if len(g) > 1 else np.zeros(len(q), np.int64)
    if len(g) > 1:
        left, right = g[j - 1], g[j]
        j = np.where(np.abs(q - left) <= np.abs(right - q), j - 1, j)
    best = np.abs(g[j] - q)
    return np.where(best <= tolerance_us, j, -1).astype(np.int64)


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.mode not in ("L", "P", "I;16", "I"):
                raise NCLTError(f"{path}: label maps must be single-channel images of trainIds "
                                f"(got PIL mode {im.mode})")
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError) as exc:
        raise NCLTError(f"cannot read label map {path}: {exc}") from None
    try:
        return check_label_map(arr)
    except LabelMapError as exc:
        raise LabelMapError(f"{path}: {exc}") from None


def discover_sessions(root: Path) -> list[str]:
    """The dates that have a ground-truth file under ``root`` (or ``root/ground_truth``), sorted."""
    found = set()
    for d in (root / "ground_truth", root):
        if d.is_dir():
            for p in d.glob("groundtruth_*.csv"):
                found.add(p.stem[len("groundtruth_"):])
    return sorted(found)


def _fingerprint(root: Path, sessions: list[str], camera: str, labels: Path) -> str:
    h = hashlib.sha256()
    for s in sessions:
        gt = _gt_path(root, s)
        if gt is not None:
            st = gt.stat()
            h.update(f"{gt}:{st.st_size}:{st.st_mtime_ns}".encode())
        d = labels / s / camera
        if d.is_dir():
            for p in sorted(d.iterdir()):
                st = p.stat()
                h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


def load_nclt(root: str | Path, config: NCLTConfig | None = None,
              cache_dir: str | Path | None = None, progress: bool = True,
              labels_dir: str | Path | None = None) -> World:
    """A :class:`~owdl_mesh.world.World` from NCLT-format data under ``root``.

    ``labels_dir`` is where the ``<date>/<camera>/<utime>.png`` label maps are (default
    ``root/labels``; :func:`owdl_mesh.world.nclt_images.segment_nclt_images` makes one from
    the camera images).

    Builds (scene graphs, embedding GCN on ``config.embedding_session``, features) on first
    use and caches the result under ``cache_dir`` keyed by the settings and the files' names,
    sizes and modification times.

    Raises
    ------
    NCLTError
        ``root`` or a session's files are missing, a session has no matched label map, or
        the embedding session is absent.
    LabelMapError
        A label map has the wrong shape, dtype or unknown labels (the message names the file).
    """
    from owdl_mesh.world.cache import World, cache_root, publish_dir

    cfg = config or NCLTConfig()
    rt = Path(root).expanduser()
    if not rt.is_dir():
        raise NCLTError(f"NCLT root {rt} is not a directory")
    labels = Path(labels_dir).expanduser() if labels_dir is not None else rt / "labels"
    sessions = list(cfg.sessions) if cfg.sessions is not None else discover_sessions(rt)
    if not sessions:
        raise NCLTError(f"no groundtruth_<date>.csv under {rt} or {rt / 'ground_truth'}")
    for s in sessions:
        if _gt_path(rt, s) is None:
            raise NCLTError(f"session {s}: missing {rt / 'ground_truth' / f'groundtruth_{s}.csv'}")
        if not (labels / s / cfg.camera).is_dir():
            hint = ("; it has camera images: `owdl world build --nclt ROOT --segmenter NAME` "
                    "segments them" if labels_dir is None and (rt / "images" / s).is_dir() else "")
            raise NCLTError(f"session {s}: missing label-map folder {labels / s / cfg.camera}{hint}")
    if cfg.embedding_session not in sessions:
        raise NCLTError(f"the embedding session {cfg.embedding_session} is not among {sessions}")
    blob: dict[str, Any] = {"format": FORMAT_VERSION, "nclt": cfg.to_dict(), "root": str(rt.resolve()),
                            "files": _fingerprint(rt, sessions, cfg.camera, labels)}
    if labels_dir is not None:  # only a labels dir elsewhere than root/labels enters the key
        blob["labels"] = str(labels.resolve())
    key_blob = json.dumps(blob, sort_keys=True)
    key = hashlib.sha256(key_blob.encode()).hexdigest()[:16]
    croot = cache_root(cache_dir)
    final = croot / f"nclt-{key}"
    if not (final / "meta.json").exists():
        croot.mkdir(parents=True, exist_ok=True)
        tmp = croot / f".nclt-{key}.tmp-{os.getpid()}-{time.time_ns()}"
        try:
            _build(rt, cfg, sessions, tmp, key, progress=progress, labels=labels)
            publish_dir(tmp, final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return World(final, cfg)


def _build(root: Path, cfg: NCLTConfig, sessions: list[str], out: Path, key: str,
           *, progress: bool, labels: Path) -> None:
    from tqdm import tqdm

    from owdl_mesh.world.build import train_embedding
    from owdl_mesh.world.cache import write_world

    t0 = time.perf_counter()
    skipped: dict[str, dict[str, int]] = {}
    matched: dict[str, tuple[list[Path], np.ndarray]] = {}
    for s in sessions:
        gt = _gt_path(root, s)
        if gt is None:  # load_nclt checked it; the file went away since
            raise NCLTError(f"session {s}: missing {root / 'ground_truth' / f'groundtruth_{s}.csv'}")
        gt_u, gt_pose, skips = read_groundtruth(gt)
        folder = labels / s / cfg.camera
        files, utimes, other = [], [], 0
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() == ".png" and p.stem.isdigit():
                files.append(p)
                utimes.append(int(p.stem))
            else:
                other += 1
        idx = match_utimes(gt_u, np.asarray(utimes, dtype=np.int64), cfg.tolerance_us)
        ok = idx >= 0
        skips.update(unmatched_images=int((~ok).sum()), other_files=other)
        skipped[s] = skips
        if not ok.any():
            raise NCLTError(f"session {s}: none of {len(files)} label maps in {folder} has a "
                            f"pose within {cfg.tolerance_us} µs")
        pose = gt_pose[idx[ok]]
        matched[s] = ([f for f, k in zip(files, ok) if k],
                      np.stack([pose[:, 0], pose[:, 1], pose[:, 5]], axis=1))
    grid = PlaceGrid.from_trajectories([m[1][:, :2] for m in matched.values()],
                                       rows=cfg.rows, cols=cfg.cols)
    if cfg.k > grid.n_classes:
        raise ConfigError(f"k must be <= the number of classes {grid.n_classes} (got {cfg.k})")
    data: dict[str, tuple[PackedGraphs, np.ndarray, np.ndarray]] = {}
    total = sum(len(m[0]) for m in matched.values())
    bar = tqdm(total=total, desc="label maps → scene graphs", unit="map", file=sys.stderr,
               disable=not progress, leave=False)
    try:
        for s, (files, pose) in matched.items():
            cls = grid.class_of(pose[:, 0], pose[:, 1])
            keep = np.arange(len(files))
            if cfg.views_per_class is not None:
                rng = np.random.default_rng([cfg.seed, sessions.index(s)])
                sel = []
                for c in np.unique(cls):
                    members = np.flatnonzero(cls == c)
                    sel.append(members if len(members) <= cfg.views_per_class
                               else rng.choice(members, cfg.views_per_class, replace=False))
                keep = np.sort(np.concatenate(sel))
            parts = []
            for i in keep:
                parts.append(build_scene_graphs(_read_png(files[i])[None], checked=True))
                bar.update(1)
            data[s] = (PackedGraphs.concatenate(parts), pose[keep], cls[keep])
    finally:
        bar.close()
    t1 = time.perf_counter()
    pg, _, cls = data[cfg.embedding_session]
    model = train_embedding(cfg, pg, cls, grid.n_classes, progress=progress)
    t2 = time.perf_counter()
    test = cfg.test_session if cfg.test_session in data else sessions[-1]
    write_world(out, data, model, grid, cfg.k, source="nclt", cache_key=key,
                config=cfg.to_dict(), test_session=test,
                embedding_session=cfg.embedding_session,
                training_sessions=[s for s in TRAINING_SESSIONS if s in data]
                + sorted(s for s in data if s not in TRAINING_SESSIONS
                         and s not in (cfg.embedding_session, test)),
                timings={"graphs": t1 - t0, "train_gcn": t2 - t1},
                extra={"skipped": skipped, "root": str(root)}, t0=t0)
