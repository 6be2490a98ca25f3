"""The in-memory teacher: a :class:`TeacherService` behind the :class:`TeacherLink` interface.

It is the mesh's twin, not a look-alike: the request goes through the same service (mods,
handlers, ledger), the reply through the same typed documents, and the student's side is the
same :class:`~owdl_mesh.service.client.StudentClient` (card, inbox, retries, deadline,
token, receipts) as over Zenoh. With
``round_trip=True`` the request and the reply frames are also encoded to bytes and decoded
back exactly as the Zenoh transport does, so a test can compare wire bytes without sockets.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from owdl_mesh import wire
from owdl_mesh.ledger import Ledger
from owdl_mesh.service import envelope as env
from owdl_mesh.service.client import StudentClient, new_transfer_id
from owdl_mesh.service.policy import Context, Mod, Reply
from owdl_mesh.service.teacher import TeacherService
from owdl_mesh.spec import RRF_K
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner, Runner

__all__ = ["LocalTeacher"]


class LocalTeacher(StudentClient):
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
    student_ledger, retry, inbox, timeout, sleep, rng:
        The student's side, as for :class:`~owdl_mesh.service.client.StudentClient` (the
        ledger every transfer attempt is appended to; retries default to none).
    round_trip:
        Encode and decode the request envelope and the reply frames (wire bytes, no sockets).

    Use :meth:`serving` to put a link in front of an existing service.
    """

    def __init__(self, robot_id: str, model: TeacherModel, caps: Budget,
                 runner: Runner | None = None, k: int = RRF_K, classes: Sequence[int] | None = None,
                 codecs: Sequence[str] | None = None, *, mods: Sequence[Mod] = (),
                 ledger: Ledger | None = None, requester: str = "student",
                 student_ledger: Ledger | None = None, round_trip: bool = False,
                 **student: Any) -> None:
        service = TeacherService(robot_id, model, caps, runner if runner is not None else InProcessRunner(),
                                 k=k, classes=classes, codecs=codecs, mods=mods, ledger=ledger)
        self._init(service, requester, student_ledger, round_trip, student)

    @classmethod
    def serving(cls, service: TeacherService, *, requester: str = "student",
                student_ledger: Ledger | None = None, round_trip: bool = False,
                **student: Any) -> LocalTeacher:
        """A link to ``service`` (shared with other links or a Zenoh peer); ``student`` as
        for :class:`~owdl_mesh.service.client.StudentClient` (``retry``, ``inbox``, …)."""
        link = cls.__new__(cls)
        link._init(service, requester, student_ledger, round_trip, student)
        return link

    def _init(self, service: TeacherService, requester: str, student_ledger: Ledger | None,
              round_trip: bool, student: dict[str, Any]) -> None:
        self.service = service
        self.round_trip = round_trip
        super().__init__(_ServiceTransport(service, requester, round_trip),
                         ledger=student_ledger, **student)

    # -- what the service holds ----------------------------------------------------------
    @property
    def student_ledger(self) -> Ledger | None:
        """The student's ledger (the client's :attr:`ledger`)."""
        return self.ledger

    @student_ledger.setter
    def student_ledger(self, ledger: Ledger | None) -> None:
        self.ledger = ledger

    @property
    def model(self) -> TeacherModel:
        return self.service.model

    @property
    def caps(self) -> Budget:
        return self.service.caps

    @property
    def runner(self) -> Runner:
        return self.service.runner


class _ServiceTransport:
    """Requests handed to a :class:`TeacherService` in this process (a
    :class:`~owdl_mesh.service.client.Transport`): the envelope and the reply frames as the
    mesh builds them, bytes included with ``round_trip``."""

    def __init__(self, service: TeacherService, requester: str, round_trip: bool) -> None:
        self.service = service
        self.requester = requester
        self.round_trip = round_trip
        # one session, one token: what a Zenoh student's session holds for its transfers
        self._token = new_transfer_id()

    @property
    def teacher(self) -> str:
        return self.service.robot_id

    def student_token(self) -> str | None:
        return self._token

    def request(self, op: str, body: dict[str, Any], *, timeout: float,
                max_bytes: int = env.MAX_SMALL_RESULT) -> Any:
        """The result document of ``op``, or the teacher's refusal raised as on the mesh
        (``timeout`` is the mesh's: a call in this process has no trip to wait for)."""
        rid = new_transfer_id()
        if self.round_trip:
            request = env.decode_request(env.encode_request(op, request_id=rid,
                                                            requester=self.requester, body=body))
        else:
            request = env.make_request(op, request_id=rid, requester=self.requester, body=body)
        teacher = self.service.robot_id
        reply = self.service.handle(request, Context(teacher_id=teacher,
                                                     requester=self.requester, bound=True))
        if not self.round_trip:
            if reply.error is not None:
                raise env.remote_error(reply.error.code, str(reply.error), reply.detail, teacher)
            return wire.unpackb(wire.packb(reply.document()), max_bytes=max_bytes,
                                what="result document")
        return _reassemble(rid, reply, max_bytes, teacher)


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
