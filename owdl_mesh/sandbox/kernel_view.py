"""What the kernel says about a child, read from ``/proc/<pid>/status``.

The child reports the layers it installed in its ``ready`` frame, while it still runs only
the project's code; the host does not take its word for the ones the kernel can confirm.
"""

from __future__ import annotations

__all__ = ["kernel_view", "parent_pid"]


def kernel_view(pid: int) -> dict[str, bool]:
    """The layers of ``pid`` the kernel shows: ``seccomp`` (a filter is installed),
    ``no_new_privs``, ``pidns`` (it is pid 1 of a nested PID namespace). A key is absent
    when the kernel says nothing about it; the map is empty when the process is gone."""
    out: dict[str, bool] = {}
    try:
        with open(f"/proc/{pid}/status", "rb") as f:
            text = f.read().decode("ascii", "replace")
    except OSError:
        return out
    for line in text.splitlines():
        key, _, val = line.partition(":")
        if key == "Seccomp":
            out["seccomp"] = val.strip() == "2"
        elif key == "NoNewPrivs":
            out["no_new_privs"] = val.strip() == "1"
        elif key == "NSpid":  # host pid … pid inside: pid 1 of a nested namespace
            ids = val.split()
            out["pidns"] = len(ids) > 1 and ids[-1] == "1"
    return out


def parent_pid(pid: int) -> int | None:
    """The parent of ``pid`` (``PPid``), or None when it cannot be read."""
    try:
        with open(f"/proc/{pid}/status", "rb") as f:
            for line in f:
                if line.startswith(b"PPid:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None
