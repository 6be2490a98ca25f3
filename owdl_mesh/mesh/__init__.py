"""The Zenoh mesh (docs/design.md §6): teacher peers, student clients, discovery.

Only this subpackage (and the CLI) imports zenoh. A teacher here is Zenoh plumbing around a
transport-neutral :class:`~owdl_mesh.service.TeacherService` (envelopes, policy, handlers
and ledger live in :mod:`owdl_mesh.service`); the learning manager sees a remote teacher
through :class:`~owdl_mesh.transfer.link.TeacherLink`, which :class:`ZenohTeacher`
implements. The wire format is specified in ``docs/protocol.md``.

Modules: :mod:`.keys` (key expressions), :mod:`.teacher` (:class:`TeacherPeer`,
:class:`FairQueue`), :mod:`.student` (:class:`Discovery`, :class:`MeshClient`,
:class:`ZenohTeacher`), :mod:`.config` (Zenoh session flags).
"""

from owdl_mesh.mesh.config import ZenohOptions, add_zenoh_arguments, open_session
from owdl_mesh.mesh.student import Discovery, MeshClient, ZenohTeacher, alive_robots
from owdl_mesh.mesh.teacher import FairQueue, TeacherPeer

# The policy lives in owdl_mesh.service; the mesh re-exports what a peer's user configures.
from owdl_mesh.service.policy import BudgetPolicy, Context, PolicyConfig, Reply, RequesterLimits, load_policy
from owdl_mesh.spec import PROTOCOL_VERSION

__all__ = [
    "PROTOCOL_VERSION", "ZenohOptions", "add_zenoh_arguments", "open_session", "BudgetPolicy",
    "Context", "PolicyConfig", "Reply", "RequesterLimits", "load_policy", "Discovery",
    "MeshClient", "ZenohTeacher", "alive_robots", "FairQueue", "TeacherPeer",
]
