"""The MLP localizer (docs/design.md §2.5): ``N → hidden → C``, ReLU, over the global class space.

A robot's model in the paper: a two-layer perceptron on k-hot RRF inputs (``N = 100``)
with ``hidden = 4096`` units and one output per *global* place class (``C = 100``), so
students and teachers share the class space and a student can grow into classes it has
never seen. It offers every answer kind (``probs``, ``ranks``, ``label``).

Training here is the supervised route (cross-entropy on a robot's own labelled RRF
features); knowledge distillation lives in :mod:`owdl_mesh.learning.kd`, which trains the
same :attr:`MLPLocalizer.net`.

Threads: :meth:`answer` takes a lock and runs under ``torch.no_grad`` so a teacher may
serve several transfers from worker threads; training must not overlap serving. This
module never changes ``torch.set_num_threads`` (a process-wide setting): the experiment's
worker processes set it to 1 so two workers use two cores without oversubscription.

Answering allocates nothing large once warm: the hidden activations and the float64
scores of the softmax live in one process-wide :class:`Scratch` (up to
:data:`SCRATCH_BYTES`), borrowed for each call. A serving peer pins glibc's mmap threshold
(:func:`owdl_mesh.mesh.heap.tune_heap`), and there every fresh 16 MB hidden layer was a new
mapping faulted in page by page: +45 % on a batch of 1024 (docs/performance.md).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from owdl_mesh.errors import ConfigError, KindUnavailable
from owdl_mesh.localizers.base import DEFAULT_RANK_DEPTH, answers_from_probs, softmax, validate_questions
from owdl_mesh.localizers.model_file import ModelMeta, load_model_file, save_model_file
from owdl_mesh.spec import KINDS

__all__ = ["MLPLocalizer", "SCRATCH_BYTES", "Scratch", "seeded_generator"]

ALL_KINDS = frozenset(KINDS)

#: The most memory the process-wide inference :class:`Scratch` keeps: 8/9 of it for hidden
#: activations (2,048 rows at the paper's width 4,096), the rest for float64 scores.
SCRATCH_BYTES = 36 << 20

#: Smaller buffers are allocated afresh (cheaper than borrowing; glibc's pinned mmap
#: threshold, under which only larger ones become fresh mappings, is 128 KiB).
SCRATCH_MIN_BYTES = 128 << 10


class Scratch:
    """Buffers for inference that outlive one call, so a warm process allocates nothing big.

    One per process (:data:`SCRATCH`); a call borrows it whole with :meth:`borrow`, which
    never waits: if another thread holds it, that call works in fresh buffers, as before.
    Each buffer grows to the largest size asked so far, and :data:`SCRATCH_BYTES` bounds
    them all together (a larger ask gets a fresh tensor, not kept). Calls whose buffers are
    under :data:`SCRATCH_MIN_BYTES` do not borrow it.
    """

    def __init__(self, max_bytes: int = SCRATCH_BYTES) -> None:
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._bufs: dict[str, torch.Tensor] = {}

    def borrow(self) -> bool:
        """Take the scratch if it is free; pair a ``True`` with :meth:`give_back`."""
        return self._lock.acquire(blocking=False)

    def give_back(self) -> None:
        """Return the scratch taken by a successful :meth:`borrow`."""
        self._lock.release()

    def tensor(self, name: str, rows: int, cols: int, dtype: torch.dtype) -> torch.Tensor:
        """A ``(rows, cols)`` tensor of ``dtype`` from buffer ``name`` (contents undefined);
        call only while holding the scratch."""
        n = rows * cols
        buf = self._bufs.get(name)
        if buf is None or buf.dtype != dtype or buf.numel() < n:
            fresh = torch.empty(n, dtype=dtype)
            others = self.nbytes - (0 if buf is None else buf.numel() * buf.element_size())
            if others + fresh.numel() * fresh.element_size() > self.max_bytes:
                return fresh.view(rows, cols)  # too big to keep: this call's own
            self._bufs[name] = buf = fresh
        return buf[:n].view(rows, cols)

    @property
    def nbytes(self) -> int:
        """What the scratch keeps now, in bytes."""
        return sum(b.numel() * b.element_size() for b in self._bufs.values())


#: The process's inference scratch (see :class:`Scratch`).
SCRATCH = Scratch()


def seeded_generator(seed: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``seed`` (shuffles and inits never touch the global RNG)."""
    g = torch.Generator()
    g.manual_seed(int(seed) & 0xFFFF_FFFF_FFFF_FFFF)
    return g


def _init_linear(layer: nn.Linear, g: torch.Generator) -> None:
    # torch's default Linear init (Kaiming-uniform with a=sqrt(5), i.e. U(±1/sqrt(fan_in))
    # for both weight and bias), drawn from our own generator for reproducibility.
    bound = 1.0 / float(np.sqrt(layer.in_features))
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound, generator=g)
        layer.bias.uniform_(-bound, bound, generator=g)


@dataclass(frozen=True, kw_only=True)
class SupervisedConfig:
    """Supervised training of a robot's initial MLP (cross-entropy, Adam).

    ``epochs`` passes over the data in minibatches of ``batch_size``; ``lr`` Adam step size;
    ``weight_decay`` L2 coefficient. Defaults chosen for the experiment's 2-core budget
    (benchmarks/bench_learning.py), not tuned toward any result.
    """

    epochs: int = 30
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.epochs, int) or self.epochs <= 0:
            raise ConfigError(f"epochs must be an integer > 0 (got {self.epochs!r})")
        if not isinstance(self.batch_size, int) or self.batch_size <= 0:
            raise ConfigError(f"batch_size must be an integer > 0 (got {self.batch_size!r})")
        if not self.lr > 0:
            raise ConfigError(f"lr must be > 0 (got {self.lr!r})")
        if self.weight_decay < 0:
            raise ConfigError(f"weight_decay must be >= 0 (got {self.weight_decay!r})")


class MLPLocalizer:
    """``P(c|x) = softmax(W2 · relu(W1 x + b1) + b2)`` over ``n_classes`` global classes.

    Parameters
    ----------
    n_inputs:
        N, the RRF width (100).
    n_classes:
        C, the global class space (100); outputs for classes never trained keep whatever
        the loss pushed them to (in practice very low).
    hidden:
        Width of the hidden layer (paper: 4096).
    seed:
        Seed of the weight initialisation (deterministic).
    meta:
        What the model is (classes it knows, session, lineage); updated by training.
    rank_depth:
        Length r of ``ranks`` answers.
    """

    def __init__(self, n_inputs: int = 100, n_classes: int = 100, hidden: int = 4096, *,
                 seed: int = 0, meta: ModelMeta | None = None,
                 rank_depth: int = DEFAULT_RANK_DEPTH) -> None:
        for name, v in (("n_inputs", n_inputs), ("n_classes", n_classes), ("hidden", hidden),
                        ("rank_depth", rank_depth)):
            if not isinstance(v, int) or v <= 0:
                raise ConfigError(f"{name} must be an integer > 0 (got {v!r})")
        self.n_inputs = n_inputs
        self.n_classes = n_classes
        self.hidden = hidden
        self.rank_depth = min(rank_depth, n_classes)
        self.kinds = ALL_KINDS
        g = seeded_generator(seed)
        l1, l2 = nn.Linear(n_inputs, hidden), nn.Linear(hidden, n_classes)
        _init_linear(l1, g)
        _init_linear(l2, g)
        self.net = nn.Sequential(l1, nn.ReLU(), l2)
        self.net.eval()
        self.meta = meta or ModelMeta(kind="mlp", n_inputs=n_inputs, n_classes=n_classes,
                                      kinds=KINDS, hidden=hidden,
                                      rank_depth=self.rank_depth)
        self._lock = threading.Lock()

    # -- answering ------------------------------------------------------------------------
    def logits(self, x: Any, batch_size: int = 8192) -> np.ndarray:
        """Raw logits, float32 ``(n, n_classes)``; ``x`` is validated first.

        Rows go through in chunks of at most ``batch_size`` (fewer where the hidden layer
        would outgrow the process's :class:`Scratch`), split evenly so no chunk is tiny:
        the matrix products then give the same bits as one call over all rows.
        """
        q = validate_questions(x, self.n_inputs)
        if not q.flags.writeable:
            # Questions decoded off the wire are read-only views of the payload; torch
            # cannot share non-writable memory, so give it a private copy.
            q = q.copy()
        out = np.empty((q.shape[0], self.n_classes), np.float32)
        with self._lock, torch.no_grad():
            self._forward(q, out, batch_size)
        return out

    def _forward(self, q: np.ndarray, out: np.ndarray, batch_size: int) -> None:
        """``out[:] = net(q)``, chunked; the hidden layer in :data:`SCRATCH` when it is free."""
        n = q.shape[0]
        layers = list(self.net)
        pair = None  # the two linear layers, where the net is the plain Linear-ReLU-Linear
        if (len(layers) == 3 and isinstance(layers[0], nn.Linear)
                and isinstance(layers[1], nn.ReLU) and isinstance(layers[2], nn.Linear)):
            pair = (layers[0], layers[2])
        held = (pair is not None and n * self.hidden * 4 >= SCRATCH_MIN_BYTES
                and SCRATCH.borrow())
        try:
            cap = batch_size
            if held:
                cap = max(1, min(cap, SCRATCH.max_bytes * 8 // 9 // (4 * self.hidden)))
            chunks = max(1, -(-n // cap))
            step = max(1, -(-n // chunks))
            for i in range(0, n, step):
                xi = torch.from_numpy(q[i:i + step])
                if pair is None or not held:
                    out[i:i + step] = self.net(xi).numpy()
                    continue
                l1, l2 = pair
                h = SCRATCH.tensor("hidden", xi.shape[0], self.hidden, torch.float32)
                torch.addmm(l1.bias, xi, l1.weight.t(), out=h)
                h.relu_()
                torch.addmm(l2.bias, h, l2.weight.t(), out=torch.from_numpy(out[i:i + step]))
        finally:
            if held:
                SCRATCH.give_back()

    def probs(self, x: Any) -> np.ndarray:
        """Softmax of :meth:`logits`, float32 ``(n, n_classes)``, rows sum to 1 (computed in
        float64, in the process's :class:`Scratch` when it is free)."""
        z = self.logits(x)
        held = z.size * 8 >= SCRATCH_MIN_BYTES and SCRATCH.borrow()
        try:
            if held:
                z64 = SCRATCH.tensor("scores", z.shape[0], z.shape[1], torch.float64).numpy()
                np.copyto(z64, z)
                np.copyto(z, softmax(z64, inplace=True), casting="same_kind")
                return z
            p: np.ndarray = softmax(z.astype(np.float64)).astype(np.float32)
            return p
        finally:
            if held:
                SCRATCH.give_back()

    def answer(self, x: np.ndarray, kind: str) -> np.ndarray:
        """Answers for questions ``x`` in ``kind``, as :meth:`Localizer.answer`.

        ``probs`` float32 ``(n, n_classes)``; ``ranks`` int32 ``(n, rank_depth)``; ``label``
        int32 ``(n,)``. Derived from :meth:`probs` (ties: lower class id first); takes the model's lock.

        Raises
        ------
        KindUnavailable
            ``kind`` is not in ``self.kinds``.
        """
        if kind not in self.kinds:
            raise KindUnavailable(f"this localizer offers {sorted(self.kinds)}, not {kind!r}")
        return answers_from_probs(self.probs(x), kind, self.rank_depth)

    def predict(self, x: Any) -> np.ndarray:
        """Top-1 class ids, int64 ``(n,)``."""
        best: np.ndarray = np.argmax(self.logits(x), axis=1).astype(np.int64)
        return best

    # -- supervised training --------------------------------------------------------------
    def train_supervised(self, x: Any, cls: Any, config: SupervisedConfig | None = None, *,
                         seed: int = 0, session: str | None = None) -> list[float]:
        """Cross-entropy training on labelled RRF features (the robot's own data).

        ``x`` float ``(n, n_inputs)``, ``cls`` int ``(n,)`` global class ids. Deterministic
        for a given ``seed`` and thread count. Returns the mean loss of each epoch.
        ``meta.classes`` becomes the classes present in ``cls``.
        """
        cfg = config or SupervisedConfig()
        q = validate_questions(x, self.n_inputs)
        c = np.asarray(cls, dtype=np.int64).reshape(-1)
        if c.shape[0] != q.shape[0] or (c.size and (c.min() < 0 or c.max() >= self.n_classes)):
            raise ConfigError(f"cls must be ({q.shape[0]},) ids in 0..{self.n_classes - 1} "
                              f"(got shape {c.shape})")
        if q.shape[0] == 0:
            raise ConfigError("train_supervised needs at least one sample")
        xt, ct = torch.from_numpy(q), torch.from_numpy(c)
        g = seeded_generator(seed)
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        losses: list[float] = []
        with self._lock:
            self.net.train()
            try:
                for _ in range(cfg.epochs):
                    perm = torch.randperm(q.shape[0], generator=g)
                    total = 0.0
                    for i in range(0, q.shape[0], cfg.batch_size):
                        b = perm[i:i + cfg.batch_size]
                        loss = nn.functional.cross_entropy(self.net(xt[b]), ct[b])
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                        opt.step()
                        total += float(loss.detach()) * b.numel()
                    losses.append(total / q.shape[0])
            finally:
                self.net.eval()
        self.meta = self.meta.evolve(classes=tuple(int(v) for v in np.unique(c)),
                                     session=session if session is not None else self.meta.session,
                                     step="supervised")
        return losses

    # -- files ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The network's weights, detached clones: changing them leaves the model as it is."""
        return {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def save(self, path: Any) -> None:
        """Write weights + metadata atomically (see :mod:`owdl_mesh.localizers.model_file`)."""
        save_model_file(path, self.meta, self.state_dict())

    @classmethod
    def load(cls, path: Any) -> MLPLocalizer:
        """Read a file written by :meth:`save`; never executes code from the file."""
        meta, state = load_model_file(path, expect_kind="mlp")
        m = cls(meta.n_inputs, meta.n_classes, meta.hidden, meta=meta, rank_depth=meta.rank_depth)
        try:
            m.net.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            from owdl_mesh.errors import ModelError

            raise ModelError(f"{path}: weights do not fit an MLP {meta.n_inputs}→{meta.hidden}→"
                             f"{meta.n_classes}: {exc}") from None
        return m

    def copy(self) -> MLPLocalizer:
        """An independent model of the same shape, metadata and weights (a deep copy)."""
        m = MLPLocalizer(self.n_inputs, self.n_classes, self.hidden, meta=self.meta,
                         rank_depth=self.rank_depth)
        m.net.load_state_dict(self.state_dict())
        return m
