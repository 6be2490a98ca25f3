"""The world cache on disk: where it lives, how it is read, how it is written.

Layout of one cached world, ``<cache>/world-<WorldConfig.cache_key()>/`` (synthetic) or
``<cache>/nclt-<key>/`` (NCLT)::

    meta.json               config, sessions, accuracy, sizes, timings (format FORMAT_VERSION)
    gcn.pt                  the embedding GCN: {"hparams": …, "state": state dict}
    sessions/<name>.npz     cls int64 (n,), pose float32 (n, 3), probs float32 (n, N),
                            and the packed scene graphs (node_codes, node_ptr, edges, edge_ptr)

The k-hot RRF ``x`` is derived from ``probs`` on load
(:func:`owdl_mesh.perception.rrf.khot_rrf`), so it can never disagree with them.

Holds
-----
:func:`default_cache_dir`, :func:`cache_root`
    Where caches live (``$OWDL_CACHE`` or ``~/.cache/owdl_mesh``).
:class:`FeatureSet`, :class:`World`
    The reader: a built world's grid, sessions and per-session arrays, read lazily.
:func:`write_world`, :func:`publish_dir`
    The writer: predict ``P(c | view)`` for every session, write the layout into a temp
    dir, then rename it into place atomically.

Building the data the writer is given is :mod:`owdl_mesh.world.build`'s job.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from owdl_mesh.errors import DataError, WorldError
from owdl_mesh.perception.rrf import khot_rrf
from owdl_mesh.perception.scene_graph import PackedGraphs, SceneGraph
from owdl_mesh.places import PlaceGrid
from owdl_mesh.world.config import FORMAT_VERSION, WorldConfig

if TYPE_CHECKING:  # pragma: no cover
    from owdl_mesh.perception.gcn import GCN

__all__ = ["FeatureSet", "World", "default_cache_dir", "cache_root", "cached_worlds", "preset_of",
           "write_world", "publish_dir"]

#: The presets of :class:`WorldConfig`, in the order ``owdl world`` lists them.
PRESETS = ("default", "quick", "tiny")


def default_cache_dir() -> Path:
    """``$OWDL_CACHE`` if set, else ``~/.cache/owdl_mesh``."""
    env = os.environ.get("OWDL_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "owdl_mesh"


def cache_root(cache_dir: str | Path | None) -> Path:
    """``cache_dir`` (``~`` expanded), or :func:`default_cache_dir` when it is ``None``."""
    return Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()


def preset_of(cache_key: str | None) -> str | None:
    """The :class:`WorldConfig` preset whose cache key is ``cache_key``, else ``None``."""
    for name in PRESETS:
        if getattr(WorldConfig, name)().cache_key() == cache_key:
            return name
    return None


def cached_worlds(cache_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """What the cache holds: one entry per built world, presets first (``owdl world info``).

    Each entry: ``path``, ``cache_key``, ``source`` (synthetic / nclt), ``preset`` (a
    :class:`WorldConfig` preset name, or ``None`` for a custom synthetic config or NCLT data),
    ``n_classes``, ``sessions``, ``views`` (all sessions), ``views_per_class`` (synthetic),
    ``seed`` and ``built_s`` (build time, seconds). Unreadable entries are listed with an
    ``error``; half-built temporary directories are not listed.
    """
    root = cache_root(cache_dir)
    out: list[dict[str, Any]] = []
    if not root.is_dir():
        return out
    for d in sorted(root.iterdir()):
        if d.name.startswith(".") or not d.is_dir() or not (d / "meta.json").exists():
            continue
        try:
            meta = json.loads((d / "meta.json").read_text())
            cfg = meta.get("config") or {}
            g = meta["grid"]
            key = meta.get("cache_key")
            entry: dict[str, Any] = {
                "path": str(d), "cache_key": key, "source": meta.get("source", "synthetic"),
                "preset": preset_of(key) if meta.get("source", "synthetic") == "synthetic" else None,
                "n_classes": int(g["rows"]) * int(g["cols"]), "sessions": len(meta["sessions"]),
                "views": int(sum(meta.get("sizes", {}).values())),
                "views_per_class": cfg.get("views_per_class"), "seed": cfg.get("seed"),
                "built_s": (meta.get("timings_s") or {}).get("total"),
            }
        except (OSError, ValueError, KeyError, TypeError) as exc:
            entry = {"path": str(d), "cache_key": None, "source": "?", "preset": None,
                     "error": f"unreadable: {exc}"}
        out.append(entry)
    rank = {name: i for i, name in enumerate(PRESETS)}
    out.sort(key=lambda e: (rank.get(e["preset"], len(PRESETS)), e["path"]))
    return out


# ---------------------------------------------------------------------------------------
# FeatureSet
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FeatureSet:
    """Views of one session as localizer inputs.

    ``x`` float32 (n, N): k-hot RRF of ``probs``; ``probs`` float32 (n, N): the embedding
    GCN's ``P(c | view)``; ``cls`` int64 (n,): true place class; ``pose`` float32 (n, 3):
    ``(x, y, yaw)`` in metres and radians.

    ``World.features`` hands out the world's own arrays (no copy): copy before modifying.
    """

    x: np.ndarray
    probs: np.ndarray
    cls: np.ndarray
    pose: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.cls)
        if not (len(self.x) == len(self.probs) == len(self.pose) == n):
            raise DataError(
                f"FeatureSet arrays must have one row per view (got x {len(self.x)}, "
                f"probs {len(self.probs)}, cls {n}, pose {len(self.pose)})")

    def __len__(self) -> int:
        return int(len(self.cls))

    def select(self, mask_or_index: np.ndarray) -> FeatureSet:
        """Rows by boolean mask (n,) or integer index."""
        m = np.asarray(mask_or_index)
        if m.dtype == np.bool_ and m.shape != (len(self),):
            raise DataError(f"mask must have shape ({len(self)},) (got {m.shape})")
        return FeatureSet(self.x[m], self.probs[m], self.cls[m], self.pose[m])

    def of_classes(self, classes: np.ndarray | list[int]) -> FeatureSet:
        """The rows whose class is in ``classes``, in their original order."""
        return self.select(np.isin(self.cls, np.asarray(classes, dtype=np.int64)))

    def per_class(self, limit: int, seed: int = 0) -> FeatureSet:
        """At most ``limit`` rows per class, drawn without replacement (seeded), original order."""
        if limit < 1:
            raise DataError(f"limit must be >= 1 (got {limit})")
        rng = np.random.default_rng(seed)
        keep = []
        for c in np.unique(self.cls):
            idx = np.flatnonzero(self.cls == c)
            keep.append(idx if len(idx) <= limit else rng.choice(idx, limit, replace=False))
        return self.select(np.sort(np.concatenate(keep)) if keep else np.zeros(0, np.int64))


# ---------------------------------------------------------------------------------------
# World
# ---------------------------------------------------------------------------------------
class World:
    """A built world: grid, sessions and per-session datasets (read lazily from ``path``).

    Attributes
    ----------
    config: the :class:`WorldConfig` (or NCLT settings) it was built from.
    grid: the :class:`~owdl_mesh.places.PlaceGrid`.
    sessions: all session names, date order.
    test_session, embedding_session: docs/design.md §5.
    training_sessions: the training sessions in docs/design.md §5 order (present ones).
    gcn_accuracy: top-1 accuracy of the embedding GCN per session.
    path: the cache directory it reads from.
    """

    def __init__(self, path: Path, config: Any) -> None:
        self.path = Path(path)
        try:
            meta = json.loads((self.path / "meta.json").read_text())
        except (OSError, ValueError) as exc:
            raise WorldError(f"world cache {self.path} is unreadable: {exc}") from None
        if meta.get("format") != FORMAT_VERSION:
            raise WorldError(f"world cache {self.path} has format {meta.get('format')} "
                             f"(expected {FORMAT_VERSION}); delete it to rebuild")
        self.meta = meta
        self.config = config
        g = meta["grid"]
        self.grid = PlaceGrid(**g)
        self.sessions: list[str] = list(meta["sessions"])
        self.test_session: str = meta["test_session"]
        self.embedding_session: str = meta["embedding_session"]
        self.training_sessions: list[str] = list(meta["training_sessions"])
        self.gcn_accuracy: dict[str, float] = {k: float(v) for k, v in meta["gcn_accuracy"].items()}
        self.k: int = int(meta["k"])
        self._cache: dict[str, dict[str, np.ndarray]] = {}
        self._campus: Any = None

    @property
    def n_classes(self) -> int:
        """C, the number of places: the grid's ``rows * cols`` (the RRF's length too)."""
        return self.grid.n_classes

    def __repr__(self) -> str:
        return (f"World({len(self.sessions)} sessions, {self.n_classes} classes, "
                f"path={str(self.path)!r})")

    def _arrays(self, session: str) -> dict[str, np.ndarray]:
        if session not in self.sessions:
            raise WorldError(f"unknown session {session!r} (have {', '.join(self.sessions)})")
        if session not in self._cache:
            f = self.path / "sessions" / f"{session}.npz"
            try:
                with np.load(f, allow_pickle=False) as z:
                    self._cache[session] = {k: z[k] for k in z.files}
            except (OSError, ValueError) as exc:
                raise WorldError(f"cannot read {f}: {exc}") from None
        return self._cache[session]

    def features(self, session: str) -> FeatureSet:
        """The session's :class:`FeatureSet` (x = k-hot RRF with ``k`` of the config)."""
        a = self._arrays(session)
        if "x" not in a:
            a["x"] = khot_rrf(a["probs"], self.k) if len(a["probs"]) else np.zeros_like(a["probs"])
        return FeatureSet(a["x"], a["probs"], a["cls"], a["pose"])

    def packed_graphs(self, session: str) -> tuple[PackedGraphs, np.ndarray]:
        """The session's scene graphs as stored (packed, not copied) and their classes,
        int64 ``(n,)``.

        Raises
        ------
        WorldError
            ``session`` is not one of the world's, or its file cannot be read.
        """
        a = self._arrays(session)
        return (PackedGraphs(a["node_codes"], a["node_ptr"], a["edges"], a["edge_ptr"]), a["cls"])

    def graphs(self, session: str) -> tuple[list[SceneGraph], np.ndarray]:
        """The session's scene graphs and their classes (for the per-robot-GCN route)."""
        pg, cls = self.packed_graphs(session)
        return pg.to_list(), cls

    def label_map(self, session: str, index: int) -> np.ndarray:
        """Re-render view ``index`` of a synthetic session: ``(H, W)`` uint8 trainIds.

        Views are stored as scene graphs only; the label map is rendered again from the
        seeds (byte-identical to the one the graph was built from).
        """
        from owdl_mesh.world.synthetic import render_view

        if not isinstance(self.config, WorldConfig):
            raise WorldError("label maps of NCLT worlds are the PNG files under the NCLT root")
        a = self._arrays(session)
        n_views = self.config.views_in(session)
        if not 0 <= index < len(a["cls"]):
            raise WorldError(f"view index must be in 0..{len(a['cls']) - 1} (got {index})")
        c, v = divmod(int(index), n_views)
        if self._campus is None:
            from owdl_mesh.world.synthetic import Campus

            self._campus = Campus(self.config)
        return render_view(self.config, session, c, v, self._campus)[0]

    def image(self, session: str, index: int, style: str = "textured") -> np.ndarray:
        """The camera image ``(H, W, 3)`` uint8 of view ``index`` of a synthetic session.

        Drawn from :meth:`label_map` by :func:`owdl_mesh.world.images.render_images`
        (``style`` ``textured`` or ``flat``); deterministic from the world's seeds.
        """
        from owdl_mesh.world.images import image_rng, render_images

        lm = self.label_map(session, index)
        c, v = divmod(int(index), self.config.views_in(session))
        image: np.ndarray = render_images(lm[None], seed=self.config.seed, session=session,
                             rngs=[image_rng(self.config.seed, session, c, v)], style=style)[0]  # type: ignore[arg-type]
        return image

    def gcn(self) -> GCN:
        """The frozen embedding GCN (imports torch)."""
        import torch

        from owdl_mesh.perception.gcn import GCN

        blob = torch.load(self.path / "gcn.pt", weights_only=True)
        model = GCN(**blob["hparams"])
        model.load_state_dict(blob["state"])
        model.eval()
        return model

    @property
    def feature_space(self) -> str:
        """The digest of this world's feature space (:mod:`owdl_mesh.perception.feature_space`).

        Written into ``meta.json`` when the world is built; computed from ``gcn.pt`` (once
        per process) for a cache built before digests existed.
        """
        fs = self.meta.get("feature_space")
        if not isinstance(fs, str):
            import torch

            from owdl_mesh.perception.feature_space import feature_space_digest

            blob = torch.load(self.path / "gcn.pt", weights_only=True)
            fs = feature_space_digest(gcn_hparams=blob["hparams"], gcn_state=blob["state"],
                                      grid=self.meta["grid"], k=self.k)
            self.meta["feature_space"] = fs
        return fs

    def info(self) -> dict[str, Any]:
        """Sessions, classes, sizes and accuracy, as plain data (``owdl world info``)."""
        sizes = self.meta.get("sizes", {})
        return {
            "path": str(self.path), "source": self.meta.get("source", "synthetic"),
            "cache_key": self.meta.get("cache_key"),
            "n_classes": self.n_classes, "grid": self.meta["grid"], "k": self.k,
            "feature_space": self.feature_space, "sessions": self.sessions, "test_session": self.test_session,
            "embedding_session": self.embedding_session,
            "training_sessions": self.training_sessions,
            "views": {s: int(sizes.get(s, 0)) for s in self.sessions},
            "populated_classes": {s: int(v) for s, v in self.meta.get("populated", {}).items()},
            "gcn_accuracy": self.gcn_accuracy,
            "timings_s": self.meta.get("timings_s", {}),
            "skipped": self.meta.get("skipped", {}),
        }


# ---------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------
# Everything meta.json records is a parameter; all but the first five are keyword-only.
def write_world(out: Path, data: dict[str, tuple[PackedGraphs, np.ndarray, np.ndarray]],  # noqa: PLR0913
                model: GCN, grid: PlaceGrid, k: int, *, source: str, cache_key: str,
                config: dict[str, Any], test_session: str, embedding_session: str,
                training_sessions: list[str], timings: dict[str, float],
                extra: dict[str, Any] | None = None, t0: float | None = None) -> None:
    """Predict ``P(c | view)`` for every session and write the cache layout into ``out``.

    ``data[session] = (graphs, pose (n, 3), cls (n,))``.
    """
    import torch

    (out / "sessions").mkdir(parents=True)
    acc: dict[str, float] = {}
    sizes: dict[str, int] = {}
    populated: dict[str, int] = {}
    t2 = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # same numbers whatever the machine's thread count
    try:
        _predict_all(out, data, model, grid, acc=acc, sizes=sizes, populated=populated)
    finally:
        torch.set_num_threads(threads)
    times = {key: round(v, 2) for key, v in timings.items()}
    times["predict"] = round(time.perf_counter() - t2, 2)
    if t0 is not None:
        times["total"] = round(time.perf_counter() - t0, 2)
    torch.save({"hparams": model.hparams(), "state": model.state_dict()}, out / "gcn.pt")
    from owdl_mesh.perception.feature_space import feature_space_digest

    grid_d = {"x_min": grid.x_min, "y_min": grid.y_min, "x_max": grid.x_max,
              "y_max": grid.y_max, "rows": grid.rows, "cols": grid.cols}
    meta = {
        "format": FORMAT_VERSION, "source": source, "cache_key": cache_key, "config": config,
        "grid": grid_d,
        "feature_space": feature_space_digest(gcn_hparams=model.hparams(),
                                              gcn_state=model.state_dict(), grid=grid_d, k=k),
        "sessions": sorted(data), "test_session": test_session,
        "embedding_session": embedding_session, "training_sessions": training_sessions,
        "k": k, "gcn_accuracy": acc, "sizes": sizes, "populated": populated,
        "timings_s": times, **(extra or {}),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))


def _predict_all(out: Path, data: dict[str, tuple[PackedGraphs, np.ndarray, np.ndarray]], model: GCN,
                 grid: PlaceGrid, *, acc: dict[str, float], sizes: dict[str, int],
                 populated: dict[str, int]) -> None:
    from owdl_mesh.perception.gcn import predict_probs

    for s, (pg, pose, cls) in data.items():
        probs = predict_probs(model, pg) if len(cls) else np.zeros((0, grid.n_classes), np.float32)
        acc[s] = float((probs.argmax(1) == cls).mean()) if len(cls) else float("nan")
        sizes[s], populated[s] = int(len(cls)), int(len(np.unique(cls)))
        np.savez(out / "sessions" / f"{s}.npz", cls=cls.astype(np.int64),
                 pose=pose.astype(np.float32), probs=probs, node_codes=pg.node_codes,
                 node_ptr=pg.node_ptr, edges=pg.edges, edge_ptr=pg.edge_ptr)


def publish_dir(tmp: Path, final: Path) -> None:
    """Rename a finished temp dir into place; if another process won the race, keep theirs."""
    try:
        os.replace(tmp, final)
    except OSError:
        if (final / "meta.json").exists():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            raise WorldError(f"cannot move the built world to {final}") from None
