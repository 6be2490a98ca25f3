"""The Zenoh mesh (DESIGN.md §6): teacher peers, student clients, discovery, policy.

Only this subpackage (and the CLI) imports zenoh; the learning manager sees a teacher
through :class:`~owdl_mesh.transfer.link.TeacherLink`, which :class:`ZenohTeacher`
implements. The wire format is specified in ``docs/protocol.md``.

Modules: :mod:`.keys` (key expressions), :mod:`.envelope` (messages), :mod:`.policy`
(per-requester budget middleware), :mod:`.teacher` (:class:`TeacherPeer`),
:mod:`.student` (:class:`Discovery`, :class:`MeshClient`, :class:`ZenohTeacher`),
:mod:`.config` (Zenoh session flags).
"""

from owdl_mesh.mesh.config import ZenohOptions, add_zenoh_arguments, open_session
from owdl_mesh.mesh.envelope import PROTOCOL_VERSION
from owdl_mesh.mesh.policy import BudgetPolicy, Context, PolicyConfig, Reply, RequesterLimits, load_policy
from owdl_mesh.mesh.student import Discovery, MeshClient, ZenohTeacher, alive_robots
from owdl_mesh.mesh.teacher import FairQueue, TeacherPeer

__all__ = [
    "PROTOCOL_VERSION", "ZenohOptions", "add_zenoh_arguments", "open_session", "BudgetPolicy",
    "Context", "PolicyConfig", "Reply", "RequesterLimits", "load_policy", "Discovery",
    "MeshClient", "ZenohTeacher", "alive_robots", "FairQueue", "TeacherPeer",
]
