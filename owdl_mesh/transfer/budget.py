"""The transfer budget, docs/design.md §3.2.

A teacher publishes caps (a :class:`Budget` in its card); a student asks for a budget within
them; the teacher grants ``requested.clamp(caps)`` or refuses. The teacher's side enforces
every field of the granted budget — a questioner cannot exceed one by any trick:

=====================  =======================================================  ============
field                  meaning                                                  enforced by
=====================  =======================================================  ============
``max_questions``      T′: rows a questioner may ``ask`` in total               host record
``max_per_class``      T: samples per class in the reply (history + replay)     host record
``max_total``          samples in the reply, all classes                        host record
``max_replay_per_class`` R: real replay samples per class it may read           host record
``max_reply_bytes``    size of the encoded reply (``SampleSet.count_bytes``)    host record
``kind``               answer kind the questioner sees: probs | ranks | label   host record
``wall_time_s``        wall-clock time of the whole transfer                    runner
``think_time_s``       the questioner's own CPU time (model time excluded)      runner
``memory_mb``          a sandboxed questioner's own memory (MiB, on top of the  sandbox
                       child runtime's ~190 MiB; see docs/security.md)
=====================  =======================================================  ============

KT cost is the number of samples that cross the channel (paper: T per class); bytes are
counted too.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from owdl_mesh.config import known_fields
from owdl_mesh.errors import BudgetRefused, ConfigError
from owdl_mesh.spec import KIND_RICHNESS, KINDS

__all__ = ["KINDS", "KIND_RICHNESS", "Budget", "DEFAULT_QUESTIONS"]

#: T′, the questions a student's questioner asks per transfer unless told otherwise
#: (``owdl experiment``, ``owdl peer student``, ``owdl demo``): the smallest of 500, 1,000,
#: 2,000, 5,000 and 10,000 that keeps top-1 within a point of 10,000's on the validation
#: sessions of two worlds (1,000 lost 2.0 points at T = 1 on world 1; docs/results.md, "A
#: tenth of the questions"). A teacher's cap, ``Budget.max_questions``, is a different
#: number: what it grants at most.
DEFAULT_QUESTIONS = 2_000


_INT_FIELDS = ("max_questions", "max_per_class", "max_total", "max_replay_per_class",
               "max_reply_bytes", "memory_mb")
_FLOAT_FIELDS = ("wall_time_s", "think_time_s")


@dataclass(frozen=True, kw_only=True)
class Budget:
    """Caps of one transfer. Validated on construction; see the module docstring."""

    max_questions: int = 10_000
    max_per_class: int = 10
    max_total: int = 1_000
    max_replay_per_class: int = 0
    max_reply_bytes: int = 8 * 1024 * 1024
    kind: str = "probs"
    wall_time_s: float = 60.0
    think_time_s: float = 30.0
    memory_mb: int = 1024

    def __post_init__(self) -> None:
        for name in _INT_FIELDS:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f"{name} must be an integer (got {v!r})")
        for name in ("max_questions", "max_per_class", "max_total", "max_reply_bytes",
                     "memory_mb"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0 (got {getattr(self, name)})")
        if self.max_replay_per_class < 0:
            raise ConfigError(f"max_replay_per_class must be >= 0 (got {self.max_replay_per_class})")
        for name in _FLOAT_FIELDS:
            v = getattr(self, name)
            # finite: an unbounded time would hold a worker forever, and no ledger can
            # record it (the chain's canonical JSON has no inf)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 < v < math.inf:
                raise ConfigError(f"{name} must be a finite number > 0 (got {v!r})")
            object.__setattr__(self, name, float(v))
        if self.kind not in KINDS:
            raise ConfigError(f"kind must be one of {', '.join(KINDS)} (got {self.kind!r})")

    # -- negotiation -----------------------------------------------------------------
    def clamp(self, caps: Budget, offered_kinds: frozenset[str] | set[str] | None = None) -> Budget:
        """The budget a teacher grants for this request under its ``caps``.

        Every numeric field becomes ``min(requested, cap)``. The answer kind is never
        upgraded: a request for a kind the teacher does not offer (``offered_kinds``,
        default ``{caps.kind}`` and every poorer kind) is refused with
        :class:`BudgetRefused`.
        """
        offered = (set(offered_kinds) if offered_kinds is not None
                   else {k for k in KINDS if KIND_RICHNESS[k] <= KIND_RICHNESS[caps.kind]})
        if self.kind not in offered:
            raise BudgetRefused(f"answer kind {self.kind!r} is not offered by this teacher "
                                f"(offered: {', '.join(k for k in KINDS if k in offered)})")
        fields: dict[str, Any] = {"kind": self.kind}
        for name in _INT_FIELDS + _FLOAT_FIELDS:
            fields[name] = min(getattr(self, name), getattr(caps, name))
        if self.max_replay_per_class > 0 and caps.max_replay_per_class == 0:
            raise BudgetRefused("replay samples were requested but this teacher offers no replay "
                                f"(requested max_replay_per_class={self.max_replay_per_class})")
        return Budget(**fields)

    def replace(self, **changes: Any) -> Budget:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # -- wire ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The budget as a plain map, one key per field (what travels in a request)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> Budget:
        """Build from a decoded map; unknown keys are rejected with a message naming them."""
        return cls(**known_fields(cls, d, "budget field"))
