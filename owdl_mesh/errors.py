"""The error hierarchy of owdl_mesh.

Every error the package raises on purpose derives from :class:`OwdlError` and carries a
stable, dotted ``code``. Codes travel on the wire (error replies), are written to the audit
ledger and printed by the CLI, so they never change meaning; messages may be reworded.
Messages say what was wrong, what was expected and what was got, e.g.
``"max_questions must be > 0 (got -1)"``.

Tree (code in brackets)::

    OwdlError                         [error]
    ├── ConfigError                   [config]            bad setting, unknown key, bad TOML
    ├── DataError                     [data]              input data is not what it must be
    │   ├── LabelMapError             [data.label_map]    wrong dtype/shape/unknown label ids
    │   ├── WorldError                [data.world]        world build/cache problems
    │   ├── NCLTError                 [data.nclt]         NCLT-format reader problems
    │   └── ImageError                [data.image]        an image is unreadable or not RGB uint8
    ├── SegmenterError                [segmenter]         cannot load a segmenter, or it broke its contract
    ├── ModelError                    [model]             model file/shape/metadata problems
    ├── WireError                     [wire]              a payload cannot be decoded
    │   ├── DecodeError               [wire.decode]       malformed msgpack/envelope/array
    │   ├── OversizeError             [wire.oversize]     payload larger than the cap
    │   └── VersionError              [wire.version]      unsupported protocol version
    ├── BudgetError                   [budget]
    │   ├── BudgetRefused             [budget.refused]    request cannot be granted at all
    │   └── BudgetExceeded            [budget.exceeded]   a questioner went past a cap
    ├── QuestionerError               [questioner]
    │   ├── QuestionerLoadError       [questioner.load]   cannot find/read/compile the program
    │   ├── QuestionerCheckError      [questioner.check]  static check failed (imports, entry)
    │   ├── KindUnavailable           [questioner.kind]   teacher does not offer the needed kind
    │   ├── SelectionError            [questioner.selection]  invalid selection returned
    │   └── QuestionerCrashed         [questioner.crashed]    the program raised
    ├── SandboxError                  [sandbox]
    │   ├── SandboxUnavailable        [sandbox.unavailable]   a required layer cannot be installed
    │   ├── SandboxViolation          [sandbox.violation]     killed by seccomp/rlimit
    │   ├── SandboxTimeout            [sandbox.timeout]       thinking/wall time exceeded
    │   ├── SandboxMemory             [sandbox.memory]        memory cap hit
    │   └── SandboxProtocolError      [sandbox.protocol]      garbage/oversize frames from the child
    ├── MeshError                     [mesh]
    │   ├── PeerUnavailable           [mesh.unavailable]  no reply / dead peer / empty reply list
    │   ├── MeshTimeout               [mesh.timeout]      no end marker before the deadline
    │   ├── Busy                      [mesh.busy]         the teacher's work pool is full
    │   ├── DuplicateRobot            [mesh.duplicate]    two peers answered as one robot id
    │   ├── Cancelled                 [mesh.cancelled]    the requester left; its transfer was stopped
    │   ├── AccessDenied              [mesh.denied]       requester not allowed
    │   └── RemoteError               [remote]            an error reply; ``code`` is the remote code
    ├── ReceiptError                  [receipt]           a delivery receipt the teacher cannot record
    │   ├── ReceiptUnknown            [receipt.unknown]   no served transfer of that id waits for one
    │   └── ReceiptMismatch           [receipt.mismatch]  its sha256 is not the reply's
    ├── LedgerError                   [ledger]
    │   ├── LedgerTampered            [ledger.tampered]   hash chain does not verify
    │   └── LedgerCorrupt             [ledger.corrupt]    SQLite's integrity check fails (an index)
    ├── InboxError                    [inbox]             a student's inbox entry cannot be kept
    ├── LearningError                 [learning]          distillation could not run
    └── TrustError                    [trust]             the student will not learn from a teacher
        ├── FeatureSpaceMismatch      [trust.feature_space]  the card's feature space is not the student's
        └── TeacherRefused            [trust.refused]     the trust checks refused the samples
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "OwdlError", "ConfigError", "DataError", "LabelMapError", "WorldError", "NCLTError",
    "ImageError", "SegmenterError",
    "ModelError", "WireError", "DecodeError", "OversizeError", "VersionError",
    "BudgetError", "BudgetRefused", "BudgetExceeded",
    "QuestionerError", "QuestionerLoadError", "QuestionerCheckError", "KindUnavailable",
    "SelectionError", "QuestionerCrashed",
    "SandboxError", "SandboxUnavailable", "SandboxViolation", "SandboxTimeout",
    "SandboxMemory", "SandboxProtocolError",
    "MeshError", "PeerUnavailable", "MeshTimeout", "Busy", "DuplicateRobot", "Cancelled",
    "AccessDenied", "RemoteError", "ReceiptError", "ReceiptUnknown", "ReceiptMismatch",
    "LedgerError", "LedgerTampered", "LedgerCorrupt", "InboxError", "LearningError",
    "TrustError", "FeatureSpaceMismatch", "TeacherRefused",
    "error_for_code",
]


class OwdlError(Exception):
    """Base of every deliberate owdl_mesh error.

    Parameters
    ----------
    message:
        Human-readable, one line: what was wrong, what was expected, what was got.
    code:
        Overrides the class's stable code (used by :class:`RemoteError`).
    detail:
        Machine-readable context of a refusal (travels in the error frame's ``detail``).
    """

    code: str = "error"

    def __init__(self, message: str, *, code: str | None = None,
                 detail: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.detail: dict[str, Any] = dict(detail or {})

    @property
    def message(self) -> str:
        return str(self.args[0]) if self.args else ""

    def __str__(self) -> str:  # keep the message alone; the CLI adds the code
        return self.message


class ConfigError(OwdlError):
    code = "config"


class DataError(OwdlError):
    code = "data"


class LabelMapError(DataError):
    code = "data.label_map"


class WorldError(DataError):
    code = "data.world"


class NCLTError(DataError):
    code = "data.nclt"


class ImageError(DataError):
    code = "data.image"


class SegmenterError(OwdlError):
    code = "segmenter"


class ModelError(OwdlError):
    code = "model"


class WireError(OwdlError):
    code = "wire"


class DecodeError(WireError):
    code = "wire.decode"


class OversizeError(WireError):
    code = "wire.oversize"


class VersionError(WireError):
    code = "wire.version"


class BudgetError(OwdlError):
    code = "budget"


class BudgetRefused(BudgetError):
    code = "budget.refused"


class BudgetExceeded(BudgetError):
    code = "budget.exceeded"


class QuestionerError(OwdlError):
    code = "questioner"


class QuestionerLoadError(QuestionerError):
    code = "questioner.load"


class QuestionerCheckError(QuestionerError):
    code = "questioner.check"


class KindUnavailable(QuestionerError):
    code = "questioner.kind"


class SelectionError(QuestionerError):
    code = "questioner.selection"


class QuestionerCrashed(QuestionerError):
    code = "questioner.crashed"


class SandboxError(OwdlError):
    code = "sandbox"


class SandboxUnavailable(SandboxError):
    code = "sandbox.unavailable"


class SandboxViolation(SandboxError):
    code = "sandbox.violation"


class SandboxTimeout(SandboxError):
    code = "sandbox.timeout"


class SandboxMemory(SandboxError):
    code = "sandbox.memory"


class SandboxProtocolError(SandboxError):
    code = "sandbox.protocol"


class MeshError(OwdlError):
    code = "mesh"


class PeerUnavailable(MeshError):
    code = "mesh.unavailable"


class MeshTimeout(MeshError):
    code = "mesh.timeout"


class Busy(MeshError):
    code = "mesh.busy"


class DuplicateRobot(MeshError):
    """Two processes answered one request as the same robot id."""

    code = "mesh.duplicate"


class Cancelled(MeshError):
    """The teacher stopped a transfer whose requester left (its session closed)."""

    code = "mesh.cancelled"


class AccessDenied(MeshError):
    code = "mesh.denied"


class RemoteError(MeshError):
    """An error reply from a remote peer; ``code`` is the code the peer sent."""

    code = "remote"


class ReceiptError(OwdlError):
    """A delivery receipt the teacher cannot record (docs/protocol.md §4.6)."""

    code = "receipt"


class ReceiptUnknown(ReceiptError):
    """No transfer served to this requester under that id is waiting for a receipt."""

    code = "receipt.unknown"


class ReceiptMismatch(ReceiptError):
    """The receipt's sha256 is not that of the reply the teacher sent."""

    code = "receipt.mismatch"


class LedgerError(OwdlError):
    code = "ledger"


class LedgerTampered(LedgerError):
    code = "ledger.tampered"


class LedgerCorrupt(LedgerError):
    """The rows' chain verifies but the file does not pass SQLite's integrity check."""

    code = "ledger.corrupt"


class InboxError(OwdlError):
    """A delivery cannot be kept in (or read back from) a student's inbox."""

    code = "inbox"


class LearningError(OwdlError):
    code = "learning"


class TrustError(OwdlError):
    """A student will not learn from a teacher (docs/security.md, "A lying teacher")."""

    code = "trust"


class FeatureSpaceMismatch(TrustError):
    """The teacher's card declares another feature space than the student's model reads
    (or none): refused before a single question is asked."""

    code = "trust.feature_space"


class TeacherRefused(TrustError):
    """The student's trust checks refused what a teacher sold (paid for, not learned)."""

    code = "trust.refused"


def _all_classes() -> list[type[OwdlError]]:
    out: list[type[OwdlError]] = []
    stack: list[type[OwdlError]] = [OwdlError]
    while stack:
        cls = stack.pop()
        out.append(cls)
        stack.extend(cls.__subclasses__())
    return out


def error_for_code(code: str, message: str) -> OwdlError:
    """Rebuild the local exception for an error ``code`` received from elsewhere.

    Known codes map to their class (so ``except BudgetExceeded`` works across the wire);
    unknown codes become :class:`RemoteError` carrying the code unchanged.
    """
    for cls in _all_classes():
        if cls.__dict__.get("code") == code and cls is not RemoteError:
            return cls(message)
    return RemoteError(message, code=code)
