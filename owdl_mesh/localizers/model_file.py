"""Model files: weights plus metadata, written atomically, loaded without running code.

Format: one file written by ``torch.save`` holding a plain dict
``{"format": "owdl.model", "version": 1, "meta": <JSON text>, "state": {name: tensor}}``
and read back with ``torch.load(weights_only=True)`` — the restricted unpickler that
accepts only tensors and primitive containers, so a model file can never execute code.
The metadata is JSON text (not a pickled object) and is validated on load with unknown
keys rejected.

Writes go to a temporary file in the same directory, are fsync'ed, then ``os.replace``d
over the target (and the directory fsync'ed), so a crash leaves either the old file or
the new one, never a torn one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from owdl_mesh.config import known_fields
from owdl_mesh.errors import ModelError
from owdl_mesh.spec import RANK_DEPTH

__all__ = ["ModelMeta", "MODEL_FORMAT", "save_model_file", "load_model_file", "atomic_write"]

MODEL_FORMAT = "owdl.model"
_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class ModelMeta:
    """What a model file says about its model.

    ``kind`` the model family (``mlp``); ``classes`` the global class ids it was trained on
    (its known classes); ``session`` the data session of its own training data, if any;
    ``lineage`` the steps that made it, oldest first (e.g. ``("supervised",
    "distil:teacher-7")``); ``n_inputs``/``n_classes``/``hidden``/``rank_depth`` its shape;
    ``kinds`` the answer kinds it offers; ``feature_space`` the digest of the feature
    space its inputs live in (:mod:`owdl_mesh.perception.feature_space`; ``None``: not
    known, e.g. a model trained on a user's own features without one); ``extra`` free
    JSON-able notes.
    """

    kind: str
    n_inputs: int
    n_classes: int
    kinds: tuple[str, ...]
    hidden: int = 0
    rank_depth: int = RANK_DEPTH
    classes: tuple[int, ...] = ()
    session: str | None = None
    lineage: tuple[str, ...] = ()
    feature_space: str | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    def evolve(self, *, classes: tuple[int, ...] | None = None, session: str | None = None,
               step: str | None = None) -> ModelMeta:
        """A copy with new known classes / session and ``step`` appended to the lineage."""
        return dataclasses.replace(
            self, classes=self.classes if classes is None else tuple(classes),
            session=self.session if session is None else session,
            lineage=self.lineage + ((step,) if step else ()))

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (tuples as lists); :meth:`from_dict` inverts it."""
        d = dataclasses.asdict(self)
        d["kinds"], d["classes"], d["lineage"] = list(self.kinds), list(self.classes), list(self.lineage)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> ModelMeta:
        """Metadata from a decoded file header (the inverse of :meth:`to_dict`).

        Raises
        ------
        ModelError
            ``d`` holds a key that is not a field, or lacks a required one.
        """
        known_fields(cls, d, "model metadata key", error=ModelError)
        try:
            return cls(**{**d, "kinds": tuple(d.get("kinds", ())),
                          "classes": tuple(int(c) for c in d.get("classes", ())),
                          "lineage": tuple(str(s) for s in d.get("lineage", ()))})
        except TypeError as exc:
            raise ModelError(f"model metadata is incomplete: {exc}") from None


def atomic_write(path: str | os.PathLike[str], write: Any) -> Path:
    """Call ``write(fileobj)`` on a temp file beside ``path``, fsync, ``os.replace`` it in."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _sweep_abandoned(target)
    try:  # make the rename itself durable
        dfd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return target


#: A temp file of a write that is older than this was abandoned (its writer was killed).
ABANDONED_TMP_S = 600.0


def _sweep_abandoned(target: Path) -> None:
    """Remove temp files that killed writers of ``target`` left behind (``.<name>.*.tmp``).

    Only ones untouched for :data:`ABANDONED_TMP_S`: a live writer's file is never older
    than its write.
    """
    horizon = time.time() - ABANDONED_TMP_S
    for tmp in target.parent.glob(f".{glob.escape(target.name)}.*.tmp"):
        try:
            if tmp.stat().st_mtime < horizon:
                tmp.unlink()
        except OSError:
            pass  # gone already, or not ours to remove


def save_model_file(path: str | os.PathLike[str], meta: ModelMeta,
                    state: dict[str, torch.Tensor]) -> Path:
    """Atomically write ``meta`` and the tensors of ``state`` (CPU, contiguous) to ``path``."""
    payload = {"format": MODEL_FORMAT, "version": _VERSION,
               "meta": json.dumps(meta.to_dict(), sort_keys=True),
               "state": {k: v.detach().cpu().contiguous() for k, v in state.items()}}
    try:
        return atomic_write(path, lambda f: torch.save(payload, f))
    except (OSError, RuntimeError) as exc:  # torch's zip writer re-raises a full disk as RuntimeError
        cause: BaseException | None = exc
        while cause is not None and not isinstance(cause, OSError):
            cause = cause.__context__
        why = (cause.strerror or str(cause)) if isinstance(cause, OSError) else str(exc)
        raise ModelError(f"cannot write model file {path}: {why} (the old file, if any, is "
                         f"unchanged; nothing partial is left)") from None


def _not_a_model_file(p: Path, exc: Exception) -> str:
    """Why ``p`` did not load, in owdl's words: torch's own message for a file that is not a
    weights-only archive advises ``weights_only=False``, which would run the file's code."""
    where = str(p) if p.is_absolute() else f"{p} ({p.resolve()})"
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as err:
        return f"model file {where} cannot be read: {err.strerror or err}"
    if head != b"PK\x03\x04":  # torch.save writes a zip archive
        why = "it is not a PyTorch archive at all"
    elif type(exc).__name__ == "UnpicklingError":
        why = "it holds Python objects besides tensors, which a model file never does (not loaded)"
    else:
        why = f"the archive does not read as one ({type(exc).__name__})"
    return (f"{where} is not an owdl model file: {why}. Model files are written by `owdl model "
            f"train` (or `owdl peer student --out`); `owdl model info FILE` checks one")


def load_model_file(path: str | os.PathLike[str],
                    expect_kind: str | None = None) -> tuple[ModelMeta, dict[str, torch.Tensor]]:
    """Read a model file; raise :class:`ModelError` for anything that is not one of ours."""
    p = Path(path)
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ModelError(f"model file {p} does not exist") from None
    except Exception as exc:  # the restricted unpickler refuses anything but tensors/containers
        raise ModelError(_not_a_model_file(p, exc)) from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise ModelError(f"{p} is not an owdl model file (expected format {MODEL_FORMAT!r})")
    if payload.get("version") != _VERSION:
        raise ModelError(f"{p}: unsupported model file version {payload.get('version')!r} "
                         f"(expected {_VERSION})")
    if set(payload) != {"format", "version", "meta", "state"}:
        raise ModelError(f"{p}: unexpected fields {sorted(set(payload) - {'format', 'version', 'meta', 'state'})}")
    try:
        meta = ModelMeta.from_dict(json.loads(payload["meta"]))
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{p}: metadata is not valid JSON: {exc}") from None
    state = payload["state"]
    if not isinstance(state, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise ModelError(f"{p}: state must map names to tensors")
    if expect_kind is not None and meta.kind != expect_kind:
        raise ModelError(f"{p} holds a {meta.kind!r} model, expected {expect_kind!r}")
    return meta, state
