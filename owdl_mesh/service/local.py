"""The in-memory teacher: a :class:`TeacherService` behind the :class:`TeacherLink` interface.

It is the mesh's twin, not a look-alike: the request goes through the same service (mods,
handlers, ledger), the reply through the same typed documents and the same student-side
checks (:func:`~owdl_mesh.service.client.run_transfer`) as over Zenoh. With
``round_trip=True`` the request and the reply frames are also encoded to bytes and decoded
back exactly as the Zenoh transport does, so a test can compare wire bytes without sockets.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from owdl_mesh import wire
from owdl_mesh.ledger import Ledger
from owdl_mesh.service import envelope as env
from owdl_mesh.service.client import new_transfer_id, run_localize, run_transfer, send_receipt
from owdl_mesh.service.policy import Context, Mod, Reply
from owdl_mesh.service.teacher import TeacherService
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner, Runner, TransferResult

__all__ = ["LocalTeacher"]


class LocalTeacher:
    """An in-memory teacher link (experiments, the student's own previous model, tests).

    Parameters
    ----------
    robot_id, model, caps, runner, k, classes, codecs:
        The teacher, as for :class:`TeacherService` (``runner`` default
        :class:`~owdl_mesh.transfer.runner.InProcessRunner`, i.e. trusted code).
    mods:
        Policy around the handlers (e.g. a :class:`~owdl_mesh.service.policy.BudgetPolicy`).
    ledger:
        The teacher's ledger (``None``: not recorded).
    requester:
        The student's id, as a mesh request would carry it.
    student_ledger:
        The student's ledger; every transfer attempt is appended, as
        :class:`~owdl_mesh.mesh.ZenohTeacher` does.
    round_trip:
        Encode and decode the request envelope and the reply frames (wire bytes, no sockets).

    Use :meth:`serving` to put a link in front of an existing service.
    """

    def __init__(self, robot_id: str, model: TeacherModel, caps: Budget,
                 runner: Runner | None = None, k: int = 10, classes: Sequence[int] | None = None,
                 codecs: Sequence[str] | None = None, *, mods: Sequence[Mod] = (),
                 ledger: Ledger | None = None, requester: str = "student",
                 student_ledger: Ledger | None = None, round_trip: bool = False) -> None:
        service = TeacherService(robot_id, model, caps, runner if runner is not None else InProcessRunner(),
                                 k=k, classes=classes, codecs=codecs, mods=mods, ledger=ledger)
        self._init(service, requester, student_ledger, round_trip)

    @classmethod
    def serving(cls, service: TeacherService, *, requester: str = "student",
                student_ledger: Ledger | None = None, round_trip: bool = False) -> LocalTeacher:
        """A link to ``service`` (shared with other links or a Zenoh peer)."""
        link = cls.__new__(cls)
        link._init(service, requester, student_ledger, round_trip)
        return link

    def _init(self, service: TeacherService, requester: str, student_ledger: Ledger | None,
              round_trip: bool) -> None:
        self.service = service
        self.requester = requester
        self.student_ledger = student_ledger
        self.round_trip = round_trip

    # -- what the service holds ----------------------------------------------------------
    @property
    def robot_id(self) -> str:
        return self.service.robot_id

    @property
    def model(self) -> TeacherModel:
        return self.service.model

    @property
    def caps(self) -> Budget:
        return self.service.caps

    @property
    def runner(self) -> Runner:
        return self.service.runner

    # -- the link ------------------------------------------------------------------------
    def card(self) -> Card:
        return self.service.card

    def localize(self, x: np.ndarray, kind: str = "probs") -> np.ndarray:
        """The teacher's answers for ``x`` (float32 ``(n, N)``). Raises on any failure."""
        return run_localize(lambda body: self._call("localize", body), x, kind, card=self.card(),
                            teacher=self.robot_id)

    def transfer(self, program: QuestionerProgram, budget: Budget, *, seed: int = 0,
                 params: dict[str, Any] | None = None, codec: str = "plain") -> TransferResult:
        """Run ``program`` on the teacher under ``budget``; never raises for its failure."""
        def send(body: dict[str, Any]) -> Any:
            return self._call("transfer", body, max_bytes=budget.max_reply_bytes + env.REPLY_SLACK)

        def receipt(transfer_id: str, sha: str) -> None:
            send_receipt(lambda body: self._call("receipt", body), transfer_id, sha,
                         teacher=self.robot_id)

        return run_transfer(send, program, budget, seed=seed, params=params, codec=codec,
                            teacher=self.robot_id, n_inputs=lambda: self.card().n_inputs,
                            ledger=self.student_ledger, student=self.requester,
                            receipt=receipt if "receipt" in self.card().features else None,
                            feature_space=lambda: self.card().feature_space)

    def _call(self, op: str, body: dict[str, Any], *, max_bytes: int = env.MAX_SMALL_RESULT) -> Any:
        """The result document of ``op``, or the teacher's refusal raised as on the mesh."""
        rid = new_transfer_id()
        if self.round_trip:
            request = env.decode_request(env.encode_request(op, request_id=rid, requester=self.requester,
                                                            body=body))
        else:
            request = env.make_request(op, request_id=rid, requester=self.requester, body=body)
        reply = self.service.handle(request, Context(teacher_id=self.robot_id,
                                                     requester=self.requester, bound=True))
        if not self.round_trip:
            if reply.error is not None:
                raise env.remote_error(reply.error.code, str(reply.error), reply.detail, self.robot_id)
            return wire.unpackb(wire.packb(reply.document()), max_bytes=max_bytes,
                                what="result document")
        return _reassemble(rid, reply, max_bytes, self.robot_id)


def _reassemble(rid: str, reply: Reply, max_bytes: int, teacher: str) -> Any:
    """What a Zenoh student reads back from the frames of ``reply`` (the mesh's encoding)."""
    frames = ([env.error_frame(rid, reply.error, reply.detail)] if reply.error is not None
              else list(env.encode_result(rid, reply.document())))
    asm = env.Assembler(rid, max_bytes=max_bytes)
    for frame in frames:
        asm.add(env.decode_frame(frame, max_bytes=max_bytes + env.REPLY_SLACK))
    if asm.error is not None:
        raise asm.error.to_exception(teacher)
    return asm.document()
