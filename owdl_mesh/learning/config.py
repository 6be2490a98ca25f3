"""Settings of the continual-learning student (docs/design.md §4), loadable from TOML."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from owdl_mesh.config import known_fields, read_toml
from owdl_mesh.errors import ConfigError

__all__ = ["LearningConfig", "RETIRED_SETTINGS"]

#: Ablation levers the learner does not have (measured and kept off, docs/results.md): a
#: config that sets one is refused with this note, not with a bare "unknown setting".
RETIRED_SETTINGS: dict[str, str] = dict.fromkeys(
    ("self_replay_own_views", "amalgamate", "avoid_own_classes", "own_view_anchor",
     "own_view_anchor_weight", "own_class_weight"),
    "an ablation lever, measured and kept off, that is no longer part of the learner "
    "(its measurements, and the commit that still runs it, are in docs/results.md, "
    "\"Ablation: what each lever is worth\")")
RETIRED_SETTINGS["bought_memory"] = (
    "a life-long lever (replaying every earlier purchase at every later stage), measured on "
    "the nine-stage run and kept off; its figures, and the commit that still runs it, are in "
    "docs/results.md, \"A long life: nine teachers\"")


@dataclass(frozen=True, kw_only=True)
class LearningConfig:
    """How a student distils each stage's pseudo-dataset.

    Parameters
    ----------
    tau:
        KD temperature τ (paper: not given; default 2). Soft targets and the student's
        soft predictions are both taken at τ.
    alpha:
        Weight α of the soft term: ``loss = α·τ²·KL(p_τ ‖ q_τ) + (1−α)·CE(q, pseudo label)``
        (default 0.5). Rows without soft targets (label-only answers) use ``CE`` alone.
    epochs:
        Passes over the balanced pseudo-dataset per distillation.
    batch_size:
        Minibatch size of the KD optimisation (Adam).
    lr:
        Adam step size.
    weight_decay:
        Adam L2 coefficient.
    hidden:
        Hidden width of each new student MLP (paper: 4096).
    self_replay_per_class:
        T′ of the cost-free self-replay: samples per class the previous student knew and
        the teacher does not cover (paper: 100).
    self_replay_budget:
        Cap on the self-replay rows of one stage, all classes together (0 = none; default
        2,000): with more classes to remember than ``budget / self_replay_per_class``, each
        gets ``budget // classes`` (at least 1). It keeps a stage's cost flat however many
        places the student knows: over nine teachers stage 9 takes 1.7–1.9× stage 1 with it
        and 4.3× without, at equal or better top-1 (docs/results.md, "A long life: nine
        teachers"). The default three-stage run remembers up to 27 classes at stage 3, cut
        to 74 rows each; its stage-3 top-1 did not move (32.2 % either way, validation).
    self_replay_question_factor:
        Questions asked of the previous student per sample wanted (the RR questioner keeps
        the first ``self_replay_per_class`` answers per predicted class out of
        ``factor × per_class × |classes|`` random RR questions).
    self_replay_questioner:
        Questioner reference used for self-replay: ``lookalike`` (default) replays the
        previous student through questions shaped like real views, with the student's view
        prior; ``rr`` is the paper's uniformly random rankings (:meth:`paper`).
    balance:
        Oversample rarer classes to the count of the most frequent one (docs/design.md §4, step 3).
    max_steps:
        Cap on optimisation steps per distillation (0 = none); keeps the experiment's
        wall time bounded whatever T is.
    seed:
        Base seed; every stage derives its own seeds from it.
    rank_power:
        Shape of a ``ranks`` answer's soft target: ``p_c ∝ rank(c)^(−rank_power)`` before
        τ-softening (:func:`~owdl_mesh.learning.kd.soft_targets`). Default 16: nearly all
        the mass on the teacher's rank 1 (rank 2 keeps 2^−8 of it at τ = 2). 1 is the
        normalised reciprocal ranks of issue 9, whose rank 1 kept about a fifth of the mass;
        measured on the validation session at T = 1 (docs/results.md, "Every teacher kind at
        T = 1"): sharper is better all the way to 16.
    augment_per_class:
        Every bought class with fewer rows gets tail-redrawn copies of its questions up to
        this many (:func:`~owdl_mesh.learning.augment.perturbed_copies`; 0: off). Default
        100, the self-replay's rows per class, so at T = 1 a teacher's place is 100
        distinct questions like an old place, not one question repeated 100 times by
        ``balance``: +7.0 points at T = 1 for the probs teacher, +10.5 label-only, +16.5
        ranks-only (validation, docs/results.md).
    augment_redraw:
        Probability that each place ranked below the answered one is redrawn in a copy
        (default 0.5).
    """

    tau: float = 2.0
    alpha: float = 0.5
    epochs: int = 10
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.0
    hidden: int = 4096
    self_replay_per_class: int = 100
    self_replay_budget: int = 2_000
    self_replay_question_factor: int = 10
    self_replay_questioner: str = "lookalike"
    balance: bool = True
    max_steps: int = 0
    seed: int = 0
    rank_power: float = 16.0
    augment_per_class: int = 100
    augment_redraw: float = 0.5

    def __post_init__(self) -> None:
        def num(name: str, lo: float, hi: float | None = None, *, lo_open: bool = False) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or (isinstance(v, float) and math.isnan(v)):
                raise ConfigError(f"{name} must be a number (got {v!r})")
            if (v <= lo if lo_open else v < lo) or (hi is not None and v > hi):
                rng = f"{'>' if lo_open else '>='} {lo}" + (f" and <= {hi}" if hi is not None else "")
                raise ConfigError(f"{name} must be {rng} (got {v!r})")
            object.__setattr__(self, name, float(v))

        def integer(name: str, lo: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo} (got {v!r})")

        num("tau", 0.0, lo_open=True)
        num("alpha", 0.0, 1.0)
        num("lr", 0.0, lo_open=True)
        num("weight_decay", 0.0)
        num("rank_power", 0.0, lo_open=True)
        num("augment_redraw", 0.0, 1.0)
        for name, lo in (("epochs", 1), ("batch_size", 1), ("hidden", 1), ("self_replay_per_class", 0),
                         ("self_replay_budget", 0), ("self_replay_question_factor", 1), ("max_steps", 0),
                         ("seed", 0), ("augment_per_class", 0)):
            integer(name, lo)
        if not isinstance(self.balance, bool):
            raise ConfigError(f"balance must be true or false (got {self.balance!r})")
        if not isinstance(self.self_replay_questioner, str) or not self.self_replay_questioner:
            raise ConfigError("self_replay_questioner must be a questioner reference")

    @classmethod
    def paper(cls, **changes: Any) -> LearningConfig:
        """The paper's protocol as run for docs/results.md's "The run (paper's protocol)":
        self-replay through uniformly random RR questions (``rr``), Adam at lr 3e-3, batch
        256, every class remembered with all its self-replay rows (no
        ``self_replay_budget``), and no copies of the bought questions with reciprocal-rank
        targets (the project's pipeline before issues 9 and 22) — it reproduces those tables."""
        return cls(**{"self_replay_questioner": "rr", "lr": 3e-3, "batch_size": 256,
                      "self_replay_budget": 0, "augment_per_class": 0, "rank_power": 1.0,
                      **changes})

    def replace(self, **changes: Any) -> LearningConfig:
        """A copy with ``changes`` applied, validated again as a new LearningConfig.

        Raises
        ------
        ConfigError
            A changed value is out of range or of the wrong type.
        TypeError
            ``changes`` names a field the config does not have.
        """
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Every field by name, JSON/TOML-ready; ``from_dict`` of it gives an equal config."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> LearningConfig:
        """Build from a map; unknown keys are rejected by name, a retired one with why
        (:data:`RETIRED_SETTINGS`)."""
        retired = sorted(set(map(str, d)) & set(RETIRED_SETTINGS)) if isinstance(d, dict) else []
        if retired:
            raise ConfigError(f"learning setting(s) {', '.join(retired)}: "
                              f"{RETIRED_SETTINGS[retired[0]]}")
        return cls(**known_fields(cls, d, "learning setting"))

    @classmethod
    def from_toml(cls, path: str | Path, table: str | None = "learning") -> LearningConfig:
        """Read ``[learning]`` (or the whole file when ``table`` is None) from a TOML file."""
        data = read_toml(path, "learning config")
        if table is not None:
            if table not in data:
                raise ConfigError(f"{path}: no [{table}] table")
            data = data[table]
        return cls.from_dict(data)
