"""How the long-running commands log: ``--log-format text`` (the default) or ``json``.

Every line goes to stderr (stdout keeps the one ``ready`` line and the final report), so
either format reads well under ``journald`` and ``docker logs``, which keep a process's
stderr lines as they are.

* ``text``: what a person reads — the CLI's own lines as they are, library lines as
  ``owdl[<robot>] LEVEL message``; any text a peer sent is escaped first
  (:func:`~owdl_mesh.cli.safe_text.printable`).
* ``json``: one JSON object per event, one per line::

      {"ts": "2026-12-19T21:30:00.123Z", "level": "info", "robot": "t1", "fleet": "lab",
       "event": "transfer_finished", "message": "...", "transfer_id": "...", "code": "..."}

  ``ts`` is UTC (ISO 8601, milliseconds), ``level`` lower case, ``event`` a stable name
  (``serving``, ``transfer_started``, ``stage_end``, …; ``log`` for lines without one);
  ``transfer_id``, ``code``, ``requester``, ``teacher`` and ``stage`` appear where they
  apply. ``json.dumps`` escapes control characters, so no peer text can act on a terminal.

A caller names the event and its fields with ``extra``::

    log.info("transfer %s finished", tid, extra={"event": "transfer_finished",
                                                 "transfer_id": tid, "code": code})
"""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any

from owdl_mesh.cli.safe_text import printable

__all__ = ["FIELDS", "JsonFormatter", "TextFormatter", "configure", "cli_log"]

#: Record attributes copied into a JSON line when a caller set them (``extra=``).
FIELDS = ("transfer_id", "code", "requester", "teacher", "stage", "op")
#: The logger of the CLI's own lines (the library logs under ``owdl_mesh.*``).
CLI_LOGGER = "owdl.cli"


class JsonFormatter(logging.Formatter):
    """One JSON object per record (the module docstring's fields)."""

    def __init__(self, robot: str, fleet: str) -> None:
        super().__init__()
        self.robot, self.fleet = robot, fleet

    def format(self, record: logging.LogRecord) -> str:
        """One JSON object per record: ``ts`` (UTC, ms), ``level``, ``robot``, ``fleet``,
        ``event`` and ``message``, plus every field of :data:`FIELDS` the record carries.
        """
        ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        out: dict[str, Any] = {"ts": f"{ts}.{int(record.msecs):03d}Z",
                               "level": record.levelname.lower(), "robot": self.robot,
                               "fleet": self.fleet, "event": getattr(record, "event", "log"),
                               "message": record.getMessage()}
        for name in FIELDS:
            value = getattr(record, name, None)
            if value is not None:
                out[name] = value
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False, default=str)


class TextFormatter(logging.Formatter):
    """The CLI's own lines as they are; the library's as ``owdl[<robot>] LEVEL message``."""

    def __init__(self, robot: str) -> None:
        super().__init__(f"owdl[{robot}] %(levelname)s %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        """The CLI logger's messages as they are, others in the usual format; either with every
        control character escaped (:func:`~owdl_mesh.cli.safe_text.printable`).
        """
        text = record.getMessage() if record.name == CLI_LOGGER else super().format(record)
        return printable(text)


class _Stderr(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is at the time of each record (a test, or a caller
    that redirected it after :func:`configure`, still gets the lines)."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def configure(log_format: str, *, robot: str, fleet: str) -> None:
    """Send every log record of this process to stderr in ``log_format`` (``text``/``json``)."""
    handler = _Stderr(sys.stderr)
    handler.setFormatter(JsonFormatter(robot, fleet) if log_format == "json" else TextFormatter(robot))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    logging.getLogger(CLI_LOGGER).propagate = True
    _configured[0] = handler


_configured: list[logging.Handler | None] = [None]


def cli_log(message: str, *, event: str = "log", level: int = logging.INFO, **fields: Any) -> None:
    """One line of the CLI: through the configured format, or (a short command that set none)
    printed to stderr, escaped."""
    if _configured[0] is None or _configured[0] not in logging.getLogger().handlers:
        print(printable(message), file=sys.stderr, flush=True)
        return
    logging.getLogger(CLI_LOGGER).log(level, "%s", message, extra={"event": event, **fields})
