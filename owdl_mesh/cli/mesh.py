"""``owdl peer teacher|student``: a robot as a mesh peer.

All mesh verbs take Zenoh's own session flags (``-m -e -l -c --cfg --no-multicast-scouting``,
see :mod:`owdl_mesh.mesh.config`). The roles live in :mod:`owdl_mesh.cli.peer_teacher` and
:mod:`owdl_mesh.cli.peer_student`; ``owdl router``, ``owdl peers`` and ``owdl transfer`` in
:mod:`owdl_mesh.cli.fleet`; what they share in :mod:`owdl_mesh.cli.peering`.
"""

from __future__ import annotations

import argparse

from owdl_mesh.cli import peer_student, peer_teacher

__all__ = ["register"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``peer`` (with its roles ``teacher`` and ``student``) to ``sub``."""
    peer = sub.add_parser("peer", help="run a robot as a mesh peer (teacher or student)")
    roles = peer.add_subparsers(dest="role", metavar="ROLE")
    peer_teacher.add_parser(roles)
    peer_student.add_parser(roles)
