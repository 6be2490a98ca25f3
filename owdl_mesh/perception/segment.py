"""Semantic segmentation: camera images in, label maps of Cityscapes trainIds out.

The paper's front end starts at a camera image: a semantic segmentation network labels every
pixel, the labels are grouped into the seven scene-graph categories
(:data:`~owdl_mesh.perception.labels.CATEGORIES`), and scene graphs follow. This module is
that first step.

Contract
--------
A :class:`Segmenter` takes a batch of RGB images ``(B, H, W, 3)`` ``uint8`` and returns a
batch of label maps ``(B, H, W)`` ``uint8`` of the same height and width. Its
:attr:`~Segmenter.outputs` says what the numbers are:

``"train_ids"``
    Cityscapes trainIds 0..18, 255 = void (what any Cityscapes-trained network gives after
    ``argmax``). The 19 → 7 grouping is the table
    :data:`~owdl_mesh.perception.labels.CATEGORY_OF_TRAIN_ID` (documented in docs/world.md).
``"categories"``
    The seven category indices 0..6 directly (255 = void), for a segmenter trained on the
    seven categories only. :func:`segment` maps each to its representative trainId
    (:data:`TRAIN_ID_OF_CATEGORY`), so the scene graph is the same as if it had said trainIds.

:func:`segment` is what callers use: it checks the images, runs the segmenter in batches,
checks what came back (shape, dtype, labels) and returns trainIds; a segmenter that breaks
the contract raises :class:`~owdl_mesh.errors.SegmenterError` naming itself.

Built-ins (:func:`load_segmenter` names)
----------------------------------------
``palette``
    Nearest colour of the Cityscapes palette (:data:`PALETTE`). Exact on images drawn in
    flat palette colours (the synthetic world's ``flat`` style); a baseline, not a model.
``segformer[:MODEL][@WxH]``
    SegFormer through Hugging Face ``transformers`` (``pip install -e '.[images]'``);
    ``MODEL`` is a hub id or a local directory, default :data:`SEGFORMER_DEFAULT`
    (SegFormer-B0 fine-tuned on Cityscapes, 3.7 M parameters). The weights come by the
    library's own download on first use, or from the local directory. ``@WxH`` resizes
    images to ``W×H`` before the network (e.g. ``segformer@320x240``: about four times
    faster than 640×480 on a CPU); label maps come back at the image's own size.

A custom segmenter plugs in the way questioners do: a ``.py`` file, ``module:attr``, or an
entry point of group :data:`ENTRY_POINT_GROUP`. The object found is a :class:`Segmenter`
or a zero-argument callable that returns one. Unlike a questioner it runs in this process
(it is the robot's own perception, not a stranger's program), so loading it imports it.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np

from owdl_mesh.errors import ImageError, SegmenterError
from owdl_mesh.perception.labels import CATEGORIES, TRAIN_IDS, VOID

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "Segmenter", "PALETTE", "TRAIN_ID_OF_CATEGORY", "ENTRY_POINT_GROUP", "SEGFORMER_DEFAULT",
    "check_images", "segment", "PaletteSegmenter", "TorchSegmenter", "SegFormerSegmenter",
    "builtin_segmenters", "load_segmenter",
]

#: Entry point group of installed segmenter plug-ins.
ENTRY_POINT_GROUP = "owdl_mesh.segmenters"

#: The hub id of the built-in network: SegFormer-B0 fine-tuned on Cityscapes at 1024×1024.
SEGFORMER_DEFAULT = "nvidia/segformer-b0-finetuned-cityscapes-1024-1024"

#: Cityscapes' own colour per trainId (row ``i`` = trainId ``i``); void (255) is black.
PALETTE = np.array([
    (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153),
    (153, 153, 153), (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152),
    (70, 130, 180), (220, 20, 60), (255, 0, 0), (0, 0, 142), (0, 0, 70), (0, 60, 100),
    (0, 80, 100), (0, 0, 230), (119, 11, 32),
], dtype=np.uint8)
#: Void's colour.
VOID_COLOUR = np.array((0, 0, 0), dtype=np.uint8)

#: Category index -> the trainId that stands for it when a segmenter says categories.
TRAIN_ID_OF_CATEGORY: dict[str, int] = {
    "sky": 10, "tree": 8, "building": 2, "pole": 5, "road": 0, "sign": 7, "others": 13,
}
_CATEGORY_LUT = np.full(256, VOID, dtype=np.uint8)
for _ci, _cat in enumerate(CATEGORIES):
    _CATEGORY_LUT[_ci] = TRAIN_ID_OF_CATEGORY[_cat]

_VALID = {"train_ids": np.zeros(256, dtype=bool), "categories": np.zeros(256, dtype=bool)}
_VALID["train_ids"][list(TRAIN_IDS)] = True
_VALID["categories"][: len(CATEGORIES)] = True
for _v in _VALID.values():
    _v[VOID] = True


@runtime_checkable
class Segmenter(Protocol):
    """What :func:`segment` runs (see the module docstring for the contract).

    Attributes
    ----------
    name:
        Short, printable; progress lines and error messages use it.
    identity:
        What the label maps depend on: the network and its weights' source (e.g. the hub id
        or a digest of a local file). Caches of label maps are keyed by it.
    outputs:
        ``"train_ids"`` or ``"categories"``.
    batch_size:
        How many images one :meth:`__call__` should get at most (memory).
    """

    name: str
    identity: str
    outputs: Literal["train_ids", "categories"]
    batch_size: int

    def __call__(self, images: np.ndarray) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 RGB -> ``(B, H, W)`` integer labels."""
        ...


def check_images(images: Any, *, batch: bool = True) -> np.ndarray:
    """Validate RGB images and return them as a C-contiguous ``uint8`` array.

    ``batch``: ``(B, H, W, 3)``; otherwise one ``(H, W, 3)`` image.

    Raises
    ------
    ImageError
        Not a numpy array, not ``uint8``, wrong number of dimensions or channels, or an empty
        side; the message says which and what it got.
    """
    if not isinstance(images, np.ndarray):
        raise ImageError(f"images must be a numpy array (got {type(images).__name__})")
    want = 4 if batch else 3
    shape_txt = "(B, H, W, 3)" if batch else "(H, W, 3)"
    if images.ndim != want or images.shape[-1] != 3:
        raise ImageError(f"RGB images must have shape {shape_txt} (got shape {images.shape})")
    if images.dtype != np.uint8:
        raise ImageError(f"RGB images must be uint8 (got dtype {images.dtype})")
    if min(images.shape[-3:-1]) < 1:
        raise ImageError(f"image has an empty side (got shape {images.shape})")
    return np.ascontiguousarray(images)


def segment(segmenter: Segmenter, images: np.ndarray) -> np.ndarray:
    """Label maps of Cityscapes trainIds ``(B, H, W)`` uint8 for ``images`` ``(B, H, W, 3)``.

    Runs ``segmenter`` on slices of at most ``segmenter.batch_size`` images and checks each
    answer; ``"categories"`` outputs are mapped to trainIds (:data:`TRAIN_ID_OF_CATEGORY`).

    Raises
    ------
    ImageError
        The images are not ``(B, H, W, 3)`` uint8.
    SegmenterError
        The segmenter raised, or answered with the wrong shape, dtype or labels.
    """
    imgs = check_images(images)
    n, h, w, _ = imgs.shape
    out = np.empty((n, h, w), dtype=np.uint8)
    step = max(1, int(getattr(segmenter, "batch_size", 8) or 8))
    kind = getattr(segmenter, "outputs", "train_ids")
    if kind not in _VALID:
        raise SegmenterError(f"segmenter {_name(segmenter)}: outputs must be 'train_ids' or "
                             f"'categories' (got {kind!r})")
    for s in range(0, n, step):
        part = imgs[s:s + step]
        try:
            got = segmenter(part)
        except (SegmenterError, ImageError):
            raise
        except Exception as exc:
            raise SegmenterError(f"segmenter {_name(segmenter)} failed: {type(exc).__name__}: {exc}") from exc
        out[s:s + step] = _checked(segmenter, got, part.shape[:3], kind)
    if kind == "categories":
        mapped: np.ndarray = _CATEGORY_LUT[out]
        return mapped
    return out


def _name(segmenter: object) -> str:
    return repr(getattr(segmenter, "name", type(segmenter).__name__))


def _checked(segmenter: object, got: Any, shape: tuple[int, ...], kind: str) -> np.ndarray:
    if not isinstance(got, np.ndarray):
        raise SegmenterError(f"segmenter {_name(segmenter)} must return a numpy array "
                             f"(got {type(got).__name__})")
    if got.shape != shape:
        raise SegmenterError(f"segmenter {_name(segmenter)} returned shape {got.shape} for images "
                             f"of shape {(*shape, 3)} (expected {shape})")
    if got.dtype == np.bool_ or not np.issubdtype(got.dtype, np.integer):
        raise SegmenterError(f"segmenter {_name(segmenter)} returned dtype {got.dtype} "
                             f"(expected integer labels)")
    if got.dtype != np.uint8:
        if got.size and (got.min() < 0 or got.max() > 255):
            raise SegmenterError(f"segmenter {_name(segmenter)} returned labels outside 0..255")
        got = got.astype(np.uint8)
    present = np.zeros(256, dtype=bool)
    present[np.unique(got)] = True
    bad = np.flatnonzero(present & ~_VALID[kind])
    if bad.size:
        want = "trainIds 0..18" if kind == "train_ids" else "categories 0..6"
        raise SegmenterError(f"segmenter {_name(segmenter)} returned labels {bad[:8].tolist()} "
                             f"(expected {want} or 255)")
    labels: np.ndarray = got
    return labels


# ---------------------------------------------------------------------------------------
# Built-ins
# ---------------------------------------------------------------------------------------
class PaletteSegmenter:
    """Nearest Cityscapes palette colour per pixel (void = black, within ``void_radius``).

    Exact on images in flat palette colours; on textured, lit, noisy images it is the
    baseline a learned segmenter must beat. Pure numpy.
    """

    name = "palette"
    identity = "palette:cityscapes"
    outputs: Literal["train_ids", "categories"] = "train_ids"
    batch_size = 16

    def __init__(self, void_radius: float = 12.0) -> None:
        self.void_radius = float(void_radius)
        self._colours = PALETTE.astype(np.int32)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 RGB -> ``(B, H, W)`` uint8 trainIds: each pixel's nearest
        palette colour, :data:`VOID` where it is within ``void_radius`` of black."""
        px = images.reshape(-1, 3).astype(np.int32)
        # squared distance to each of the 19 colours, in chunks to bound memory
        out = np.empty(len(px), dtype=np.uint8)
        for s in range(0, len(px), 1 << 18):
            p = px[s:s + (1 << 18)]
            d = ((p[:, None, :] - self._colours[None, :, :]) ** 2).sum(axis=2)
            lab = d.argmin(axis=1).astype(np.uint8)
            dark = (p ** 2).sum(axis=1) <= self.void_radius ** 2
            lab[dark] = VOID
            out[s:s + len(p)] = lab
        return out.reshape(images.shape[:3])


_MEAN = (0.485, 0.456, 0.406)  # ImageNet statistics: what SegFormer and most backbones expect
_STD = (0.229, 0.224, 0.225)


class TorchSegmenter:
    """Any torch module that maps normalised images to per-pixel class logits.

    ``module(x)`` gets ``x`` float32 ``(B, 3, h, w)`` (ImageNet mean/std normalised; ``h, w``
    = the image size, or ``input_size`` when given) and returns logits ``(B, C, h', w')`` at
    any resolution, or an object with a ``.logits`` attribute (as ``transformers`` models
    do). Logits are resized bilinearly to the image size, then ``argmax``; ``C`` is 19
    (trainIds) or 7 (categories, ``outputs="categories"``).

    Parameters
    ----------
    module: the network; put in eval mode here.
    name, identity: see :class:`Segmenter`.
    input_size: ``(width, height)`` to resize images to before the network, or None.
    upsample: ``"logits"`` resizes the logits to the image (bilinear) before ``argmax``, as
        the networks' own post-processing does; ``"labels"`` takes ``argmax`` at the
        network's output size and resizes the labels (nearest): C times less to resize, and
        region boundaries a few pixels coarser (the scene graph's 3×3 bearings and size
        classes hardly notice).
    threads: torch intra-op threads while it runs (None: leave torch's setting).
    """

    def __init__(self, module: torch.nn.Module, *, name: str, identity: str,
                 outputs: Literal["train_ids", "categories"] = "train_ids",
                 input_size: tuple[int, int] | None = None, batch_size: int = 4,
                 threads: int | None = None, device: str = "cpu",
                 upsample: Literal["logits", "labels"] = "logits") -> None:
        if upsample not in ("logits", "labels"):
            raise SegmenterError(f"upsample must be 'logits' or 'labels' (got {upsample!r})")
        self.module = module.eval().to(device)
        self.name, self.identity, self.outputs = name, identity, outputs
        self.upsample = upsample
        self.input_size = input_size
        self.batch_size = batch_size
        self.threads = threads
        self.device = device

    def logits(self, images: np.ndarray, *, resize: bool = True) -> torch.Tensor:
        """Logits ``(B, C, H, W)`` float32 at the image size (``resize``) or as the network
        gives them (no grad)."""
        import torch
        import torch.nn.functional as F

        x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device)
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
        mean = torch.tensor(_MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(_STD, device=self.device).view(1, 3, 1, 1)
        x = (x - mean) / std
        h, w = images.shape[1:3]
        if self.input_size is not None and (w, h) != tuple(self.input_size):
            iw, ih = self.input_size
            x = F.interpolate(x, size=(ih, iw), mode="bilinear", align_corners=False)
        with torch.inference_mode():
            y = self.module(x)
            y = getattr(y, "logits", y)
            if resize and tuple(y.shape[-2:]) != (h, w):
                y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
        out: torch.Tensor = y.float()
        return out

    def __call__(self, images: np.ndarray) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 RGB -> ``(B, H, W)`` uint8 labels: ``argmax`` of
        :meth:`logits`, brought to the image's size (bilinear logits or nearest labels, by
        ``upsample``); torch's thread count is restored afterwards even if it raises."""
        import torch

        before = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            lab = self.logits(images, resize=self.upsample == "logits").argmax(dim=1)
        finally:
            if self.threads is not None:
                torch.set_num_threads(before)
        out: np.ndarray = lab.to(torch.uint8).cpu().numpy()
        h, w = images.shape[1:3]
        if out.shape[1:] != (h, w):  # nearest: pixel centre -> the output cell it falls in
            rows = ((np.arange(h) + 0.5) * out.shape[1] / h).astype(np.intp)
            cols = ((np.arange(w) + 0.5) * out.shape[2] / w).astype(np.intp)
            out = np.ascontiguousarray(out[:, rows[:, None], cols[None, :]])
        return out


class SegFormerSegmenter(TorchSegmenter):
    """SegFormer (Xie et al., 2021) through Hugging Face ``transformers``.

    Why this network: SegFormer-B0 fine-tuned on Cityscapes has 3.7 M parameters (DeepLabV3+
    with a ResNet-101, the paper's network, about 60 M); its authors report 76.2 % mIoU on
    Cityscapes val (DeepLabV3+/R101: about 80 %); its all-MLP decoder runs at 1/4
    resolution; and its classes are Cityscapes' 19 trainIds in order, so no remapping is
    needed (checked on load). Its CPU speed is measured by benchmarks/bench_frontend.py.

    Parameters
    ----------
    model: hub id (downloaded by ``transformers`` into its cache on first use) or a local
        directory holding ``config.json`` and the weights.
    input_size: ``(width, height)`` the network sees (None: the image's own size).
    """

    def __init__(self, model: str = SEGFORMER_DEFAULT, *, input_size: tuple[int, int] | None = None,
                 batch_size: int = 2, threads: int | None = None, device: str = "cpu",
                 local_files_only: bool = False, upsample: Literal["logits", "labels"] = "logits") -> None:
        try:
            from transformers import SegformerForSemanticSegmentation
        except ImportError:
            raise SegmenterError("the segformer segmenter needs transformers: "
                                 "pip install -e '.[images]'") from None
        try:
            net = SegformerForSemanticSegmentation.from_pretrained(model, local_files_only=local_files_only)
        except (OSError, ValueError) as exc:
            raise SegmenterError(f"cannot load SegFormer weights {model!r}: {exc}") from None
        self._check_labels(net, model)
        size = "" if input_size is None else f"@{input_size[0]}x{input_size[1]}"
        super().__init__(net, name=f"segformer:{model}{size}",
                         identity=f"segformer:{model}{size}|upsample={upsample}",
                         input_size=input_size, batch_size=batch_size, threads=threads, device=device,
                         upsample=upsample)

    @staticmethod
    def _check_labels(net: Any, model: str) -> None:
        labels = getattr(net.config, "id2label", {}) or {}
        if int(getattr(net.config, "num_labels", 0)) != 19:
            raise SegmenterError(f"SegFormer {model!r} has {net.config.num_labels} classes; the "
                                 f"segformer segmenter needs a Cityscapes (19 trainIds) head")
        names = [str(labels.get(i, labels.get(str(i), ""))).lower() for i in range(19)]
        if names and all(names) and names != [TRAIN_IDS[i] for i in range(19)]:
            raise SegmenterError(f"SegFormer {model!r} classes {names} are not Cityscapes' trainIds")

    @classmethod
    def random(cls, seed: int = 0, *, input_size: tuple[int, int] | None = None,
               threads: int | None = None, upsample: Literal["logits", "labels"] = "logits",
               **config: Any) -> TorchSegmenter:
        """A SegFormer with B0's shape (or ``config`` overrides) and random weights.

        No download: for tests of the plumbing and for timing the real network's shape.
        """
        import torch
        from transformers import SegformerConfig, SegformerForSemanticSegmentation

        settings: dict[str, Any] = {"num_labels": 19, "id2label": {i: TRAIN_IDS[i] for i in range(19)},
                                    "label2id": {TRAIN_IDS[i]: i for i in range(19)}, **config}
        cfg = SegformerConfig(**settings)
        torch.manual_seed(seed)
        net = SegformerForSemanticSegmentation(cfg)
        return TorchSegmenter(net, name="segformer:random", identity=f"segformer:random:{seed}",
                              input_size=input_size, threads=threads, upsample=upsample)


def builtin_segmenters() -> dict[str, str]:
    """Built-in segmenter names and what each is (``owdl world build --segmenter``)."""
    return {"palette": "nearest Cityscapes palette colour (exact on flat synthetic images)",
            "segformer": f"SegFormer through transformers; segformer:MODEL for another hub id or "
                         f"a local directory (default {SEGFORMER_DEFAULT}), @WxH for the size "
                         f"the network sees"}


def load_segmenter(ref: str | Segmenter) -> Segmenter:
    """Find a segmenter by reference (see the module docstring).

    Resolution order: a ``.py`` file (or any existing file); a built-in name
    (``palette``, ``segformer[:MODEL]``); an entry point of :data:`ENTRY_POINT_GROUP`;
    ``module:attr``. The object found is a :class:`Segmenter` or a zero-argument callable
    returning one.

    Raises
    ------
    SegmenterError
        Nothing by that name, the file or module cannot be imported, or what it names is
        not a segmenter; the message says what was tried.
    """
    if not isinstance(ref, str):
        return _as_segmenter(ref, repr(ref))
    text = ref.strip()
    p = Path(text)
    if text.endswith(".py") or p.is_file():
        if not p.is_file():
            raise SegmenterError(f"segmenter file {text!r} does not exist")
        return _from_file(p)
    head, _, arg = text.partition(":")
    if head == "palette" and not arg:
        return PaletteSegmenter()
    if head == "segformer" or head.startswith("segformer@"):
        return _segformer_spec(text)
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == text:
            try:
                obj = ep.load()
            except Exception as exc:
                raise SegmenterError(f"cannot load segmenter entry point {text!r} ({ep.value}): {exc}") from None
            return _as_segmenter(obj, f"entry point {text!r}")
    if re.match(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$", text):
        modname, _, attr = text.partition(":")
        try:
            obj = getattr(importlib.import_module(modname), attr)
        except (ImportError, AttributeError) as exc:
            raise SegmenterError(f"cannot load segmenter {text}: {exc}") from None
        return _as_segmenter(obj, text)
    raise SegmenterError(
        f"unknown segmenter {text!r}: not a file, not a built-in ({', '.join(builtin_segmenters())}), "
        f"not an entry point in {ENTRY_POINT_GROUP!r}, not module:attr")


def _segformer_spec(text: str) -> Segmenter:
    """``segformer[:MODEL][@WxH]``: the hub id or directory, and the size the network sees."""
    m = re.match(r"^segformer(?::(?P<model>.+?))?(?:@(?P<w>\d+)x(?P<h>\d+))?$", text)
    if m is None:
        raise SegmenterError(f"segmenter {text!r}: expected segformer[:MODEL][@WIDTHxHEIGHT]")
    size = (int(m["w"]), int(m["h"])) if m["w"] else None
    if size is not None and min(size) < 32:
        raise SegmenterError(f"segmenter {text!r}: the input size must be at least 32x32")
    return SegFormerSegmenter(m["model"] or SEGFORMER_DEFAULT, input_size=size)


def _from_file(path: Path) -> Segmenter:
    """Import a segmenter file and take its ``segmenter`` (or ``make_segmenter``) attribute."""
    spec = importlib.util.spec_from_file_location(f"owdl_segmenter_{abs(hash(str(path.resolve())))}", path)
    if spec is None or spec.loader is None:
        raise SegmenterError(f"cannot import segmenter file {path}")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise SegmenterError(f"segmenter file {path} failed to import: {type(exc).__name__}: {exc}") from None
    for attr in ("segmenter", "make_segmenter"):
        if hasattr(module, attr):
            return _as_segmenter(getattr(module, attr), f"{path}:{attr}")
    raise SegmenterError(f"segmenter file {path} defines neither 'segmenter' nor 'make_segmenter'")


def _as_segmenter(obj: Any, origin: str) -> Segmenter:
    if not isinstance(obj, Segmenter) and callable(obj) and not hasattr(obj, "outputs"):
        factory: Callable[[], Any] = obj
        try:
            obj = factory()
        except Exception as exc:
            raise SegmenterError(f"segmenter factory {origin} failed: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, Segmenter):
        raise SegmenterError(f"{origin} is not a segmenter (needs name, identity, outputs, batch_size "
                             f"and __call__(images) -> label maps)")
    return obj
