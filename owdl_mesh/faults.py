"""Fault points: named steps of a transfer where this process can be made to die or stall.

The fault-injection suite (``tests/integration/test_faults.py``) and anyone rehearsing a
deployment's failure handling set ``OWDL_FAULTS`` for a peer process, e.g.::

    OWDL_FAULTS=teacher.after_served=kill owdl peer teacher …
    OWDL_FAULTS="student.before_receipt=pause:/tmp/go" owdl transfer …

and the process SIGKILLs itself (``kill``), stops itself with SIGSTOP (``stop``; resume it
with SIGCONT), or waits until a file exists (``pause:PATH``) when it reaches that step.
Several points are comma-separated. Without the variable every point is one dictionary
lookup and does nothing.

========================  ==================================================================
point                     where
========================  ==================================================================
teacher.before_ledger     the questioner has run; the reply is built, nothing is recorded yet
teacher.after_served      the ``served`` row is committed; no reply frame has left
teacher.mid_reply         the first data frame of a multi-frame reply has left (Zenoh peer)
teacher.on_receipt        a matching receipt arrived; ``delivered`` not yet recorded
student.before_ledger     the reply arrived and passed its checks; nothing recorded yet
student.after_inbox       the delivery is in the student's inbox; its ledger row is not
student.before_receipt    the student's ``delivered`` row is committed; no receipt sent yet
student.after_receipt     the teacher acknowledged the receipt
========================  ==================================================================
"""

from __future__ import annotations

import os
import signal
import time

__all__ = ["ENV", "POINTS", "point"]

ENV = "OWDL_FAULTS"
POINTS = ("teacher.before_ledger", "teacher.after_served", "teacher.mid_reply",
          "teacher.on_receipt", "student.before_ledger", "student.after_inbox",
          "student.before_receipt",
          "student.after_receipt")


def _parse(spec: str) -> dict[str, str]:
    out = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, sep, action = part.partition("=")
        if not sep or name not in POINTS or not (action in ("kill", "stop")
                                                 or action.startswith("pause:")):
            raise ValueError(f"{ENV}: {part!r} is not POINT=kill|stop|pause:PATH "
                             f"(points: {', '.join(POINTS)})")
        out[name] = action
    return out


_ARMED = _parse(os.environ.get(ENV, ""))


def point(name: str) -> None:
    """Reach fault point ``name``: act if ``OWDL_FAULTS`` arms it, else return at once."""
    action = _ARMED.get(name)
    if action is None:
        return
    if action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    elif action == "stop":
        os.kill(os.getpid(), signal.SIGSTOP)
    else:
        path = action[len("pause:"):]
        while not os.path.exists(path):
            time.sleep(0.02)
