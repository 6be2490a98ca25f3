"""What a student sees of a teacher: its card, the link, and how a questioner is matched to it.

A student sees a teacher only through :class:`TeacherLink`::

    card = link.card()                                   # what the teacher offers
    kind = pick_kind(card, program)                      # best kind both support
    result = link.transfer(program, budget.replace(kind=kind), seed=1, params=None, codec="plain")

:class:`~owdl_mesh.service.LocalTeacher` implements it in memory (experiments, the
student's own previous model, unit tests) and :class:`~owdl_mesh.mesh.ZenohTeacher` over
the network; both run the same student-side client (:mod:`owdl_mesh.service.client`) against
a :class:`~owdl_mesh.service.TeacherService`, whose transfer rules live in
:mod:`owdl_mesh.service.serving`.

A refusal the student decides itself (no questioner fits the card) is a
:class:`~owdl_mesh.transfer.runner.TransferResult` with ``ok=False`` and the stable code
(:func:`refusal`), never an exception.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from owdl_mesh.config import known_fields
from owdl_mesh.errors import ConfigError, KindUnavailable, OwdlError
from owdl_mesh.spec import KIND_RICHNESS, KINDS, PROTOCOL_VERSION
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import TransferResult
from owdl_mesh.transfer.samples import CODECS

#: A feature-space digest on a card (owdl_mesh.perception.feature_space: ``fs1-`` + 32 hex).
_FEATURE_SPACE = re.compile(r"fs[0-9]{1,3}-[0-9a-f]{16,64}")

__all__ = ["PROTOCOL_VERSION", "Card", "TeacherLink", "pick_kind", "choose_questioner", "refusal"]


@dataclass(frozen=True, kw_only=True)
class Card:
    """What a teacher offers, published before any transfer (docs/design.md §6 ``…/card``).

    ``kinds`` answer kinds offered (richest first); ``caps`` the most it grants per
    transfer; ``replay`` whether it keeps real samples to replay; ``n_inputs`` N,
    ``n_classes`` C, ``rank_depth`` r of ``ranks`` answers, ``k`` of the k-hot RRF inputs it
    was trained on; ``classes`` its advertised classes-in-charge (``None``: not disclosed);
    ``codecs`` sample-set codecs it can encode.
    """

    robot_id: str
    kinds: tuple[str, ...]
    caps: Budget
    replay: bool
    n_inputs: int
    n_classes: int
    rank_depth: int = 10
    k: int = 10
    classes: tuple[int, ...] | None = None
    codecs: tuple[str, ...] = ("plain",)
    protocol_version: int = PROTOCOL_VERSION
    #: How a teacher that was once a student came to know its places (its model's lineage,
    #: oldest step first); absent from the card of a teacher trained on its own data only.
    lineage: tuple[str, ...] | None = None
    #: What the teacher supports beyond the first form of protocol v1 (:data:`spec.FEATURES`:
    #: ``receipt``, ``deadline``); absent on the cards of older teachers.
    features: tuple[str, ...] = ()
    #: The most rows one ``localize`` request may carry (its size cap, or a policy's lower
    #: ``max_localize_rows``); ``None``: not published.
    max_localize_rows: int | None = None
    #: The digest of the feature space the teacher's model reads
    #: (:mod:`owdl_mesh.perception.feature_space`); ``None``: not declared.
    feature_space: str | None = None
    #: The largest questioner source and parameter map a transfer request may carry, in bytes
    #: (UTF-8; msgpack): what the teacher refuses unserved (``wire.oversize``); ``None``: not
    #: published (an older teacher; the protocol's own caps apply).
    max_source_bytes: int | None = None
    max_params_bytes: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.robot_id, str) or not self.robot_id:
            raise ConfigError(f"robot_id must be a non-empty string (got {self.robot_id!r})")
        kinds = tuple(self.kinds)
        if not kinds or any(k not in KINDS for k in kinds) or len(set(kinds)) != len(kinds):
            raise ConfigError(f"kinds must be distinct answer kinds from {KINDS} (got {self.kinds!r})")
        object.__setattr__(self, "kinds", tuple(sorted(kinds, key=lambda k: -KIND_RICHNESS[k])))
        if not isinstance(self.caps, Budget):
            raise ConfigError(f"caps must be a Budget (got {type(self.caps).__name__})")
        for name in ("n_inputs", "n_classes", "rank_depth", "k", "protocol_version"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ConfigError(f"{name} must be an integer > 0 (got {v!r})")
        if self.classes is not None:
            cl = tuple(int(c) for c in self.classes)
            if any(not 0 <= c < self.n_classes for c in cl):
                raise ConfigError(f"classes must be ids in 0..{self.n_classes - 1}")
            object.__setattr__(self, "classes", cl)
        codecs = tuple(self.codecs)
        if not codecs or not all(isinstance(c, str) and c for c in codecs):
            raise ConfigError(f"codecs must list codec names (got {self.codecs!r})")
        object.__setattr__(self, "codecs", codecs)
        if not isinstance(self.replay, bool):
            raise ConfigError(f"replay must be True or False (got {self.replay!r})")
        if self.lineage is not None:
            if not all(isinstance(step, str) for step in self.lineage):
                raise ConfigError("card lineage must be a list of strings")
            object.__setattr__(self, "lineage", tuple(self.lineage))
        if not all(isinstance(f, str) for f in self.features):
            raise ConfigError("card features must be a list of strings")
        object.__setattr__(self, "features", tuple(self.features))
        for name in ("max_localize_rows", "max_source_bytes", "max_params_bytes"):
            m = getattr(self, name)
            if m is not None and (not isinstance(m, int) or isinstance(m, bool) or m <= 0):
                raise ConfigError(f"{name} must be an integer > 0 or absent (got {m!r})")
        fs = self.feature_space
        if fs is not None and (not isinstance(fs, str) or not _FEATURE_SPACE.fullmatch(fs)):
            raise ConfigError(f"feature_space must be a digest like fs1-<32 hex digits> or absent "
                              f"(got {str(fs)[:40]!r})")

    @classmethod
    def for_model(cls, robot_id: str, model: TeacherModel, caps: Budget, *, k: int = 10,
                  classes: Sequence[int] | None = None,
                  codecs: Sequence[str] | None = None, features: Sequence[str] = (),
                  max_localize_rows: int | None = None, max_source_bytes: int | None = None,
                  max_params_bytes: int | None = None) -> Card:
        """The card of a local model: its kinds, replay, shape; ``caps`` as given."""
        loc = model.localizer
        meta = getattr(loc, "meta", None)  # a distilled student's model knows where it came from
        lineage = (tuple(meta.lineage) if meta is not None and getattr(meta, "extra", {}).get("stages")
                   else None)
        # a model file records its feature space; other localizers may carry one themselves
        fs = getattr(loc, "feature_space", None) or (
            getattr(meta, "feature_space", None) if meta is not None else None)
        return cls(robot_id=robot_id, kinds=tuple(k_ for k_ in KINDS if k_ in loc.kinds), caps=caps,
                   lineage=lineage, feature_space=fs if isinstance(fs, str) else None,
                   replay=model.replay is not None and len(model.replay) > 0 and caps.max_replay_per_class > 0,
                   n_inputs=int(loc.n_inputs), n_classes=int(loc.n_classes),
                   rank_depth=int(getattr(loc, "rank_depth", 10)), k=k,
                   classes=None if classes is None else tuple(int(c) for c in classes),
                   codecs=tuple(codecs) if codecs is not None else tuple(sorted(CODECS)),
                   features=tuple(features), max_localize_rows=max_localize_rows,
                   max_source_bytes=max_source_bytes, max_params_bytes=max_params_bytes)

    def to_dict(self) -> dict[str, Any]:
        """The card as a plain map (what travels): caps as a map, sequences as lists,
        ``lineage`` left out when the teacher was never a student.
        """
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["caps"] = self.caps.to_dict()
        d["kinds"], d["codecs"] = list(self.kinds), list(self.codecs)
        d["classes"] = None if self.classes is None else list(self.classes)
        if self.lineage is None:
            del d["lineage"]  # the card of a teacher that never was a student is unchanged
        else:
            d["lineage"] = list(self.lineage)
        # later fields appear only when set, so cards without them keep their digest
        if self.features:
            d["features"] = list(self.features)
        else:
            del d["features"]
        for name in ("max_localize_rows", "feature_space", "max_source_bytes", "max_params_bytes"):
            if d[name] is None:
                del d[name]
        return d

    def digest(self) -> str:
        """sha256 (hex) of the card's canonical JSON: a student notices a changed card by it."""
        import hashlib
        import json

        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True,
                                         separators=(",", ":")).encode()).hexdigest()

    def to_doc(self) -> dict[str, Any]:
        """The card as the result document of a ``card`` request (same as :meth:`to_dict`)."""
        return self.to_dict()

    @classmethod
    def from_dict(cls, d: Any) -> Card:
        """Build from a decoded map; missing required keys are rejected by name.

        Keys this version does not know are ignored (a later teacher may publish more; the
        card only describes it): protocol.md §4.1.
        """
        if not isinstance(d, dict):
            known_fields(cls, d, "card field")  # its message for a non-map
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        required = {"robot_id", "kinds", "caps", "replay", "n_inputs", "n_classes"}
        missing = sorted(required - set(d))
        if missing:
            raise ConfigError(f"card is missing field(s): {', '.join(missing)}")
        fields = dict(d)
        fields["caps"] = Budget.from_dict(d["caps"])
        for name in ("kinds", "codecs", "lineage", "features"):
            if name in fields:
                if not isinstance(fields[name], (list, tuple)):
                    raise ConfigError(f"card {name} must be a list (got {type(fields[name]).__name__})")
                fields[name] = tuple(fields[name])
        if fields.get("classes") is not None:
            if not isinstance(fields["classes"], (list, tuple)) or not all(
                    isinstance(c, int) and not isinstance(c, bool) for c in fields["classes"]):
                raise ConfigError("card classes must be a list of integer class ids or null")
            fields["classes"] = tuple(fields["classes"])
        return cls(**fields)


@runtime_checkable
class TeacherLink(Protocol):
    """A teacher as a student sees it: a card and a transfer call (network or memory)."""

    @property
    def robot_id(self) -> str:
        """The teacher's robot id."""

    def card(self) -> Card:
        """What the teacher offers (its caps, kinds, codecs, classes)."""

    def transfer(self, program: QuestionerProgram, budget: Budget, *, seed: int = 0,
                 params: dict[str, Any] | None = None, codec: str = "plain") -> TransferResult:
        """Run ``program`` on the teacher under ``budget`` (clamped to its caps) and return
        the result; a refusal or failure is ``ok=False`` with its code, not raised."""


def pick_kind(card: Card, program: QuestionerProgram) -> str:
    """The best answer kind that ``program`` accepts (its order) and ``card`` offers.

    Raises :class:`KindUnavailable` (``questioner.kind``) naming both sides when there is
    none, or when the program needs replay and the teacher offers none.
    """
    if program.uses_replay and not card.replay:
        raise KindUnavailable(f"questioner {program.name!r} needs replay samples, but teacher "
                              f"{card.robot_id!r} offers no replay")
    return program.pick_kind(set(card.kinds))


def choose_questioner(card: Card, candidates: Sequence[QuestionerProgram]) -> tuple[QuestionerProgram, str]:
    """The first of ``candidates`` (in preference order) that this teacher can serve, and its kind."""
    reasons = []
    for prog in candidates:
        try:
            return prog, pick_kind(card, prog)
        except KindUnavailable as exc:
            reasons.append(str(exc))
    raise KindUnavailable("no questioner fits this teacher: " + "; ".join(reasons or ["no candidates"]))


def refusal(program: QuestionerProgram, budget: Budget, exc: OwdlError) -> TransferResult:
    """A refused transfer as a result (nothing ran)."""
    return TransferResult.failed(program.name, program.sha256, budget, exc, layers=("refused",))
