"""The teacher as a transport-neutral service, and the protocol it speaks.

Nothing here imports zenoh: :class:`TeacherService` answers decoded requests (card,
localize, transfer) through its policy mods and writes its ledger;
:class:`LocalTeacher` puts it behind the student's
:class:`~owdl_mesh.transfer.link.TeacherLink` in memory, and
:class:`~owdl_mesh.mesh.TeacherPeer` serves the same service on a Zenoh session.

Modules: :mod:`.envelope` (the versioned msgpack envelopes and reply frames),
:mod:`.policy` (context, reply, mods, :class:`BudgetPolicy`), :mod:`.replies` (typed
result documents), :mod:`.serving` (the transfer rules: :func:`serve_transfer`),
:mod:`.teacher` (:class:`TeacherService`), :mod:`.client` (the student side of one transfer,
shared by every link), :mod:`.local` (:class:`LocalTeacher`).
"""

from owdl_mesh.service.client import new_transfer_id, run_transfer, transfer_body
from owdl_mesh.service.envelope import (
    CHUNK_BYTES,
    MAX_REQUEST_BYTES,
    Assembler,
    Request,
    decode_frame,
    decode_request,
    encode_request,
    encode_result,
    error_frame,
)
from owdl_mesh.service.inbox import Inbox
from owdl_mesh.service.local import LocalTeacher
from owdl_mesh.service.policy import (
    AllowList,
    BudgetPolicy,
    CallNext,
    Context,
    Handler,
    LocalizeRows,
    Mod,
    PerTransfer,
    PolicyConfig,
    Reply,
    RequesterLimits,
    RequireBound,
    TransferCaps,
    Usage,
    Window,
    compose,
    load_policy,
)
from owdl_mesh.service.replies import LocalizeReply, TransferReply
from owdl_mesh.service.serving import serve_transfer
from owdl_mesh.service.teacher import TeacherService

__all__ = [
    "TeacherService", "LocalTeacher", "TransferReply", "LocalizeReply",
    "Context", "Reply", "Usage", "Handler", "CallNext", "Mod", "compose",
    "BudgetPolicy", "PolicyConfig", "RequesterLimits", "TransferCaps", "load_policy",
    "AllowList", "RequireBound", "LocalizeRows", "PerTransfer", "Window",
    "Request", "Assembler", "decode_request", "encode_request", "encode_result", "error_frame",
    "decode_frame", "MAX_REQUEST_BYTES", "CHUNK_BYTES",
    "new_transfer_id", "transfer_body", "run_transfer", "Inbox", "serve_transfer",
]
