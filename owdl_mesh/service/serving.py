"""The transfer rules every teacher applies, whatever carries the request.

:class:`~owdl_mesh.service.TeacherService` serves every transfer with :func:`serve_transfer`,
so the refusal rules and the budget clamping live in one place:

1. the requested answer kind must be offered by the card and accepted by the program,
   else ``questioner.kind``;
2. a program that uses replay needs a teacher with replay, else ``questioner.kind``;
3. the codec must be one the card advertises, else ``budget.refused``;
4. the request is clamped field by field to the teacher's caps
   (:meth:`~owdl_mesh.transfer.budget.Budget.clamp`, refusals ``budget.refused``);
5. the runner runs the program under the granted budget and never raises for the
   questioner's failures.

Refusals come back as a :class:`~owdl_mesh.transfer.runner.TransferResult` with
``ok=False`` and the stable code, never as an exception.
"""

from __future__ import annotations

import threading
from typing import Any

from owdl_mesh.errors import BudgetRefused, KindUnavailable, OwdlError
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card, refusal
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import Runner, TransferResult
from owdl_mesh.transfer.samples import CODECS

__all__ = ["serve_transfer"]


def serve_transfer(model: TeacherModel, caps: Budget, card: Card, runner: Runner,
                   program: QuestionerProgram, requested: Budget, *, seed: int = 0,
                   params: dict[str, Any] | None = None, codec: str = "plain",
                   cancel: threading.Event | None = None) -> TransferResult:
    """Serve one transfer request on the teacher's side (see the module docstring).

    Never raises for a refusal or a failing questioner; returns the result with the
    *granted* budget (``requested`` clamped to ``caps``) in ``result.budget``. ``cancel``
    (set when the requester is gone) is handed to the runner when given.
    """
    try:
        if requested.kind not in card.kinds:
            raise KindUnavailable(f"teacher {card.robot_id!r} does not answer kind "
                                  f"{requested.kind!r} (offers {', '.join(card.kinds)})")
        if requested.kind not in program.accepts:
            raise KindUnavailable(f"questioner {program.name!r} does not accept kind {requested.kind!r} "
                                  f"(accepts {', '.join(program.accepts)})")
        if program.uses_replay and not card.replay:
            raise KindUnavailable(f"questioner {program.name!r} needs replay samples, but teacher "
                                  f"{card.robot_id!r} offers no replay")
        if codec not in card.codecs or codec not in CODECS:
            raise BudgetRefused(f"codec {codec!r} is not offered by teacher {card.robot_id!r} "
                                f"(offers {', '.join(c for c in card.codecs if c in CODECS)})")
        granted = requested.clamp(caps, offered_kinds=set(card.kinds))
        if program.uses_replay and granted.max_replay_per_class == 0:
            raise KindUnavailable(f"questioner {program.name!r} needs replay samples but the request "
                                  "grants max_replay_per_class=0 (ask for at least 1)")
    except OwdlError as exc:
        return refusal(program, requested, exc)
    more: dict[str, Any] = {"cancel": cancel} if cancel is not None else {}
    return runner.run(program, model, granted, seed=seed, params=params, k=card.k, codec=codec,
                      **more)
