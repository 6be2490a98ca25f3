"""Trust checks: whether a student should learn what a teacher sold it.

The sandbox protects a teacher from a stranger's questioner; these checks protect a
student from a teacher. They use only what the student already holds — the bought
samples, the teacher's card, its own labelled views, and its previous model (which knows
its own places and every earlier teacher's) — and cost the teacher nothing: no question
is asked of it beyond the transfer itself.

Each check compares a share measured on the bought samples with the same share measured
on a **reference** the student makes itself, so the thresholds mean the same whatever the
world, the questioner or T:

``claims``
    The share of bought samples labelled with a place the card claims (``card.classes``),
    against the share of the *reference samples* labelled with a place the previous
    student knows. The reference samples are what an honest localizer sells the same
    questioner: the student runs the program, free and in-process, on its previous model
    (at most ``reference_questions`` questions). A well-trained honest localizer answers
    the places it knows (100 % on the default world); one that renames its classes,
    answers at random, or relabels its answers as other robots' places does not. Samples
    outside the claim are never learned.
``consistency``
    How often a sample's label is one of the ``k`` places its own question ranks: every
    question is a reciprocal-rank vector of the shared embedding, so a question shaped like
    a view of place ``c`` ranks ``c``, and an honest teacher that answers ``c`` agrees.
    Against the same share on the reference samples (or, for programs that need replay, on
    the student's own views). Questions of uniformly random rankings rarely rank the place
    anyone answers, so the check only judges where the reference share is at least
    ``min_reference``.
``known``
    On at least ``known_min_samples`` samples labelled with places the previous student
    knows (its own, earlier teachers'), how often it agrees with the label, against its
    accuracy on the student's own views (how far it can be trusted as a judge; at least
    ``min_reference``).

The ratio of a share to its reference is the teacher's **reliability** on that check. A
teacher is judged worse than the reference only when even the one-sided 95 % upper bound of
its share (:func:`upper_bound`) is below the threshold times the reference, so a handful of
samples (T = 1 buys one per place) cannot condemn an honest teacher by chance: below
``refuse_below``, *refuse* (paid for, not learned); below ``full_above``, *down-weight*
(learned with loss weight = reliability); else *accept*. Where several checks find the
teacher short, its reliability is their product (an answer must survive each), refused below
``refuse_below``. The verdict is the strictest of the checks'. Each check's figures go into
:attr:`Verdict.evidence`, which the student's ledger keeps (hash-chained) and ``owdl audit``
lists; docs/security.md, "A lying teacher", says what this detects and what it does not.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from owdl_mesh.config import known_fields
from owdl_mesh.errors import ConfigError
from owdl_mesh.spec import RRF_K
from owdl_mesh.transfer.samples import SampleSet

__all__ = ["TrustConfig", "Verdict", "judge", "label_in_question", "ACCEPT", "DOWN_WEIGHT",
           "REFUSE"]

ACCEPT, DOWN_WEIGHT, REFUSE = "accept", "down-weight", "refuse"
_ORDER = {ACCEPT: 0, DOWN_WEIGHT: 1, REFUSE: 2}


@dataclass(frozen=True, kw_only=True)
class TrustConfig:
    """Thresholds of the trust checks (module docstring). ``enabled=False``: accept all.

    The defaults were set on the validation session and on world seed 1, never on the
    test session (docs/results.md, "A lying teacher").
    """

    enabled: bool = True
    refuse_below: float = 0.5
    full_above: float = 0.9
    known_min_samples: int = 5
    known_refuse_below: float = 0.4
    min_reference: float = 0.5
    reference_questions: int = 2000

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"trust enabled must be true or false (got {self.enabled!r})")
        for name in ("refuse_below", "full_above", "known_refuse_below", "min_reference"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"trust {name} must be a number in [0, 1] (got {v!r})")
            object.__setattr__(self, name, float(v))
        if self.refuse_below > self.full_above:
            raise ConfigError(f"trust refuse_below ({self.refuse_below}) must be <= full_above "
                              f"({self.full_above})")
        for name in ("known_min_samples", "reference_questions"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"trust {name} must be an integer >= 1 (got {v!r})")

    def replace(self, **changes: Any) -> TrustConfig:
        """A copy with ``changes`` applied, validated again as a new TrustConfig.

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
    def from_dict(cls, d: Any) -> TrustConfig:
        """Build from a map; unknown keys are rejected by name."""
        return cls(**known_fields(cls, d, "trust setting"))


@dataclass(frozen=True)
class Verdict:
    """What the student decided about one transfer.

    ``verdict`` is ``accept``, ``down-weight`` or ``refuse``; ``weight`` the loss weight of
    its samples (1 accepted, 0 refused); ``evidence`` each check's figures (JSON-able);
    ``reason`` one line naming the deciding check, for people; ``keep`` which samples may
    be learned (bool ``(n,)``; ``None``: all of them), the rest dropped by a check.
    """

    verdict: str
    weight: float
    evidence: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    keep: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def refused(self) -> bool:
        """Whether the verdict is ``refuse``: the samples were paid for and none is learned."""
        return self.verdict == REFUSE

    def to_dict(self) -> dict[str, Any]:
        """``verdict``, ``weight`` (4 decimals), ``reason`` and ``evidence``, JSON-able, as
        written to the ledger and the stage report; ``keep`` is left out (it is per sample)."""
        return {"verdict": self.verdict, "weight": round(self.weight, 4), "reason": self.reason,
                "evidence": self.evidence}


def label_in_question(x: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """Whether each row's label is among the ``k`` places its question ranks highest.

    For a k-hot RRF question that is ``x[i, c] > 0``; for any other input the label's
    entry must be positive and have fewer than ``k`` entries above it.
    """
    xi = np.asarray(x, np.float32)
    c = np.asarray(labels, np.int64)
    if xi.shape[0] == 0:
        return np.zeros(0, bool)
    v = xi[np.arange(xi.shape[0]), c]
    above = (xi > v[:, None]).sum(axis=1)
    return np.asarray((v > 0) & (above < k))


def _r(v: float) -> float:
    return round(float(v), 4)


def upper_bound(share: float, n: int, z: float = 1.645) -> float:
    """The one-sided 95 % Wilson upper bound of a share measured on ``n`` samples.

    A check judges a teacher worse than the reference only when even this bound is below
    the threshold, so a handful of samples (T = 1 buys one per place) cannot make an honest
    teacher look bad by chance.
    """
    if n <= 0:
        return 1.0
    d = 1.0 + z * z / n
    c = share + z * z / (2 * n)
    return float(min(1.0, (c + z * np.sqrt(share * (1 - share) / n + z * z / (4 * n * n))) / d))


def judge(samples: SampleSet, *, card_classes: Sequence[int] | None,
          own_views: tuple[np.ndarray, np.ndarray] | None, previous: Any | None,
          known: Sequence[int], k: int = RRF_K, reference: SampleSet | None = None,
          config: TrustConfig | None = None) -> Verdict:
    """The verdict on ``samples`` bought from a teacher whose card claims ``card_classes``.

    Parameters
    ----------
    samples:
        What the teacher sold (``x`` are its questions, ``cls`` its labels).
    card_classes:
        The places the teacher's card claims (``None``: not disclosed; ``claims`` skipped).
    own_views:
        The student's own labelled views ``(x, cls)``: the reference of ``known``, and of
        ``consistency`` when ``reference`` is not given (``None``: both are skipped).
    previous:
        The previous student (anything with ``answer(x, "label")``), for ``known``.
    known:
        The places the previous student knows.
    k:
        ``k`` of the k-hot RRF (the card's): how many ranked places a question names.
    reference:
        What an honest localizer sells the same questioner: the student runs it, free and
        in-process, on its previous model (:meth:`ContinualLearner.reference`). Questions
        of uniformly random rankings rarely rank the place a model answers, questions
        shaped like views nearly always do, so the share expected of an honest teacher
        depends on the questioner, and is measured with it.
    """
    cfg = config or TrustConfig()
    n = len(samples)
    evidence: dict[str, Any] = {"samples": n}
    if not cfg.enabled or n == 0:
        return Verdict(ACCEPT, 1.0, evidence, "checks off" if not cfg.enabled else "no samples")
    outcomes: list[_Outcome] = []
    labels = np.asarray(samples.cls, np.int64)
    keep = None
    if card_classes is not None:
        keep = _check_claims(samples, labels, card_classes, known, reference, cfg=cfg, evidence=evidence,
                             outcomes=outcomes)
    if keep is not None:  # the other checks judge what would be learned
        samples = samples.select(np.flatnonzero(keep))
        labels = labels[keep]
    _check_consistency(samples, labels, own_views, k, reference, cfg=cfg, evidence=evidence,
                       outcomes=outcomes)
    if own_views is not None and len(own_views[1]):
        _check_known(samples, labels, own_views, previous, known, cfg=cfg, evidence=evidence,
                     outcomes=outcomes)
    _combine(cfg, evidence, outcomes)
    if not outcomes:
        dropped = evidence.get("claims", {}).get("dropped", 0)
        return Verdict(ACCEPT, 1.0, evidence, "every check passed" + (
            f"; {dropped} samples of places its card does not claim dropped" if dropped else ""),
            keep)
    worst = max(outcomes, key=lambda o: (_ORDER[o[0]], -o[1]))  # the strictest, the lowest weight
    return Verdict(worst[0], worst[1], evidence, worst[2], None if worst[0] == REFUSE else keep)


#: One check's finding: (verdict, weight, reason).
_Outcome = tuple[str, float, str]


def _check_claims(samples: SampleSet, labels: np.ndarray, card_classes: Sequence[int],
                  known: Sequence[int], reference: SampleSet | None, *, cfg: TrustConfig,
                  evidence: dict[str, Any], outcomes: list[_Outcome]) -> np.ndarray | None:
    """``claims``: how many answers name places the card does not claim, against an honest
    localizer asked the same way. Returns the rows to keep (None: all of them)."""
    keep = None
    claimed = np.zeros(samples.n_classes, bool)
    claimed[[int(c) for c in card_classes if 0 <= int(c) < samples.n_classes]] = True
    inside = claimed[labels]
    share_in = float(inside.mean())
    # an honest localizer asked the same way: how often it answers a place it knows
    ref_in = 1.0
    if reference is not None and len(reference):
        mine = np.zeros(samples.n_classes, bool)
        mine[[int(c) for c in known if 0 <= int(c) < samples.n_classes]] = True
        ref_in = float(mine[np.asarray(reference.cls, np.int64)].mean())
    rel_c = min(1.0, share_in / ref_in) if ref_in > 0 else 1.0
    hi = upper_bound(share_in, len(labels))
    refused = hi < cfg.refuse_below * ref_in
    evidence["claims"] = {"outside": _r(1.0 - share_in), "reference_outside": _r(1.0 - ref_in),
                          "reliability": _r(rel_c), "upper_bound": _r(hi),
                          "dropped": 0 if refused else int((~inside).sum())}
    if refused:
        outcomes.append((REFUSE, 0.0, f"{1 - share_in:.0%} of its answers name places its "
                                      f"card does not claim (an honest localizer asked the "
                                      f"same way: {1 - ref_in:.0%}): reliability {rel_c:.2f}"))
    else:
        if share_in < 1.0:
            keep = inside
        if hi < cfg.full_above * ref_in:
            outcomes.append((DOWN_WEIGHT, rel_c, f"{1 - share_in:.0%} of its answers name "
                                                 f"places its card does not claim (dropped): "
                                                 f"reliability {rel_c:.2f}"))
    return keep


def _check_consistency(samples: SampleSet, labels: np.ndarray,
                       own_views: tuple[np.ndarray, np.ndarray] | None, k: int,
                       reference: SampleSet | None, *, cfg: TrustConfig, evidence: dict[str, Any],
                       outcomes: list[_Outcome]) -> None:
    """``consistency``: how often a label is among the places its question ranks, against
    the reference (an honest localizer asked the same way, else the student's own views)."""
    if reference is not None and len(reference):
        ref: float | None = float(label_in_question(reference.x, reference.cls, k).mean())
        ref_of = "an honest localizer asked the same way"
    elif own_views is not None and len(own_views[1]):
        ref, ref_of = float(label_in_question(own_views[0], own_views[1], k).mean()), "own views"
    else:
        ref, ref_of = None, ""
    if ref is None or not len(samples):
        return
    share = float(label_in_question(samples.x, labels, k).mean())
    rel = min(1.0, share / ref) if ref > 0 else 1.0
    hi = upper_bound(share, len(labels))
    # questions of random rankings rarely rank the answered place for anyone: the share
    # says something about a teacher only where the reference shows it does
    informative = ref >= cfg.min_reference
    evidence["consistency"] = {"share": _r(share), "reference": _r(ref), "of": ref_of,
                               "reliability": _r(rel), "upper_bound": _r(hi),
                               "informative": informative,
                               "refuse_below": cfg.refuse_below, "full_above": cfg.full_above}
    if not informative:
        return
    if hi < cfg.refuse_below * ref:
        outcomes.append((REFUSE, 0.0, f"its labels are among the places its questions rank "
                                      f"{share:.0%} of the time ({ref_of}: {ref:.0%}): "
                                      f"reliability {rel:.2f}"))
    elif hi < cfg.full_above * ref:
        outcomes.append((DOWN_WEIGHT, rel, f"reliability {rel:.2f} (labels among the "
                                            f"questions' places {share:.0%}, {ref_of} "
                                            f"{ref:.0%})"))


def _check_known(samples: SampleSet, labels: np.ndarray, own_views: tuple[np.ndarray, np.ndarray],
                 previous: Any | None, known: Sequence[int], *, cfg: TrustConfig,
                 evidence: dict[str, Any], outcomes: list[_Outcome]) -> None:
    """``known``: on places the student already knows, how often the previous student agrees
    with the teacher, against how often it is right on its own views."""
    ox, oc = own_views
    known_set = np.zeros(samples.n_classes, bool)
    known_set[[int(c) for c in known if 0 <= int(c) < samples.n_classes]] = True
    on_known = known_set[labels]
    if previous is None or int(on_known.sum()) < cfg.known_min_samples:
        return
    pred = np.asarray(previous.answer(np.asarray(samples.x[on_known], np.float32), "label"), np.int64)
    agree = float((pred == labels[on_known]).mean())
    self_ref = float((np.asarray(previous.answer(np.asarray(ox, np.float32), "label"),
                                 np.int64) == oc).mean())
    judged = self_ref >= cfg.min_reference
    rel_k = min(1.0, agree / self_ref) if judged else 1.0
    hi_k = upper_bound(agree, int(on_known.sum()))
    evidence["known"] = {"samples": int(on_known.sum()), "agreement": _r(agree),
                         "reference": _r(self_ref), "reliability": _r(rel_k),
                         "upper_bound": _r(hi_k), "refuse_below": cfg.known_refuse_below,
                         "informative": judged}
    if judged and hi_k < cfg.known_refuse_below * self_ref:
        outcomes.append((REFUSE, 0.0, f"on {int(on_known.sum())} samples of places the "
                                      f"student knows, it agrees {agree:.0%} (its own "
                                      f"views: {self_ref:.0%})"))
    elif judged and hi_k < cfg.full_above * self_ref:
        outcomes.append((DOWN_WEIGHT, rel_k, f"on {int(on_known.sum())} samples of places "
                                             f"the student knows, it agrees {agree:.0%} "
                                             f"(its own views: {self_ref:.0%})"))


def _combine(cfg: TrustConfig, evidence: dict[str, Any], outcomes: list[_Outcome]) -> None:
    """Checks that each find the teacher short compound: an answer has to survive every one
    of them, so the teacher's reliability is their product (a liar that keeps each figure
    just above a threshold does not keep the product there)."""
    shorts = [o for o in outcomes if o[0] == DOWN_WEIGHT]
    if len(shorts) > 1 and not any(o[0] == REFUSE for o in outcomes):
        combined = float(np.prod([o[1] for o in shorts]))
        evidence["combined"] = {"reliability": _r(combined), "checks": len(shorts)}
        reason = "; ".join(o[2] for o in shorts)
        if combined < cfg.refuse_below:
            outcomes.append((REFUSE, 0.0, f"combined reliability {combined:.2f}: {reason}"))
        else:
            outcomes.append((DOWN_WEIGHT, combined, f"combined reliability {combined:.2f}: {reason}"))
