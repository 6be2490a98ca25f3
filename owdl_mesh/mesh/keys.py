"""Zenoh key expressions of the mesh (docs/design.md §6; normative text in docs/protocol.md).

===========================================  ===============================================
key                                          what
===========================================  ===============================================
``owdl/<fleet>/<robot>/localize[/<req>]``    queryable: a batch of x → answers
``owdl/<fleet>/<robot>/transfer[/<req>]``    queryable: questioner + budget → sample set
``owdl/<fleet>/<robot>/card[/<req>]``        queryable: what the teacher offers
``owdl/<fleet>/<robot>/alive``               liveliness token of a serving teacher
``owdl/<fleet>/<robot>/student/<token>``     liveliness token of a robot asking as a student
===========================================  ===============================================

The optional last chunk ``<req>`` is the requester id. When present it must equal the
envelope's ``requester``; a Zenoh ACL keyed on the TLS certificate's common name can then
allow each student only keys ending in its own id, which binds the id the teacher's budget
policy sees to the authenticated transport identity. Without it the id is only claimed.
"""

from __future__ import annotations

from owdl_mesh.errors import ConfigError
from owdl_mesh.spec import ID_PATTERN, is_id

__all__ = ["ROOT", "check_id", "op_key", "queryable_key", "alive_key", "alive_pattern",
           "robot_of_alive", "requester_of_key", "student_key", "student_pattern",
           "robot_of_student"]

ROOT = "owdl"


def check_id(value: str, what: str) -> str:
    """``value`` if it is a valid id (one key chunk, no wildcards), else ConfigError."""
    if not is_id(value):
        raise ConfigError(f"{what} must match {ID_PATTERN} (got {value!r})")
    return value


def op_key(fleet: str, robot: str, op: str, requester: str | None = None) -> str:
    """The key of ``op`` on ``robot``: ``owdl/<fleet>/<robot>/<op>``, with ``/<requester>``
    when ``requester`` is given. Raises :class:`~owdl_mesh.errors.ConfigError` for an
    invalid id.
    """
    base = f"{ROOT}/{check_id(fleet, 'fleet')}/{check_id(robot, 'robot id')}/{op}"
    return base if requester is None else f"{base}/{check_id(requester, 'requester id')}"


def queryable_key(fleet: str, robot: str, op: str) -> str:
    """What a teacher declares: ``…/<op>`` and ``…/<op>/<anything>`` (``**`` matches zero chunks)."""
    return f"{op_key(fleet, robot, op)}/**"


def alive_key(fleet: str, robot: str) -> str:
    """The liveliness token a serving teacher holds: ``owdl/<fleet>/<robot>/alive``."""
    return f"{ROOT}/{check_id(fleet, 'fleet')}/{check_id(robot, 'robot id')}/alive"


def alive_pattern(fleet: str) -> str:
    """Every teacher's liveliness token in ``fleet``: ``owdl/<fleet>/*/alive``."""
    return f"{ROOT}/{check_id(fleet, 'fleet')}/*/alive"


def robot_of_alive(key: str) -> str | None:
    """The robot of a teacher's liveliness key, or None for any other key."""
    return _robot_of(key, "alive")


def _robot_of(key: str, token: str) -> str | None:
    """The robot of a liveliness key ``owdl/<fleet>/<robot>/<token>``, else None."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[3] == token and is_id(parts[2]):
        return parts[2]
    return None


def requester_of_key(key: str, fleet: str, robot: str, op: str) -> str | None:
    """The requester chunk of a query's key (``None`` for the bare ``…/<op>`` key).

    Raises ConfigError for keys with more than one extra chunk or an invalid id.
    """
    base = op_key(fleet, robot, op)
    k = str(key)
    if k == base:
        return None
    rest = k[len(base) + 1:] if k.startswith(base + "/") else None
    if rest is None or "/" in rest or not is_id(rest):
        raise ConfigError(f"query key {k!r} is not {base} or {base}/<requester id>")
    return rest


def student_key(fleet: str, robot: str, token: str | None = None) -> str:
    """The token a student session holds while it may have requests out (§3 of protocol.md).

    ``token`` is the session's own random chunk, named in its transfer requests
    (``student_token``): a teacher stops a transfer only when *that* token goes away, so a
    stranger that declares and withdraws a token with the student's id cancels nothing
    (docs/protocol.md §3). Without it, the bare key of older students."""
    base = f"{ROOT}/{check_id(fleet, 'fleet')}/{check_id(robot, 'robot id')}/student"
    return base if token is None else f"{base}/{check_id(token, 'student token')}"


def student_pattern(fleet: str) -> str:
    """Every student token of ``fleet``, bare or with its session's chunk."""
    return f"{ROOT}/{check_id(fleet, 'fleet')}/*/student/**"


def robot_of_student(key: str) -> str | None:
    """The robot of a student's liveliness key (bare ``…/student`` only), or None otherwise."""
    return _robot_of(key, "student")
