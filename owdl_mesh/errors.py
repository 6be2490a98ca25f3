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
        """The human-readable message alone (``""`` when raised without one), no code."""
        return str(self.args[0]) if self.args else ""

    def __str__(self) -> str:  # keep the message alone; the CLI adds the code
        return self.message


class ConfigError(OwdlError):
    """Raised for a bad setting: an unknown key, a value out of range, or unreadable TOML."""

    code = "config"


class DataError(OwdlError):
    """Raised when input data is not what it must be (base of the data errors)."""

    code = "data"


class LabelMapError(DataError):
    """Raised when a label map has the wrong dtype or shape, or holds unknown label ids."""

    code = "data.label_map"


class WorldError(DataError):
    """Raised when a world cannot be built, or its cache is missing, stale or unreadable."""

    code = "data.world"


class NCLTError(DataError):
    """Raised when a directory or file is not in the NCLT layout the reader expects."""

    code = "data.nclt"


class ImageError(DataError):
    """Raised when an image is unreadable or not an RGB uint8 array."""

    code = "data.image"


class SegmenterError(OwdlError):
    """Raised when a segmenter cannot be loaded, or returns what breaks its contract."""

    code = "segmenter"


class ModelError(OwdlError):
    """Raised when a model file is unreadable, or its shape or metadata do not match."""

    code = "model"


class WireError(OwdlError):
    """Raised when a payload from the wire cannot be taken in (base of the wire errors)."""

    code = "wire"


class DecodeError(WireError):
    """Raised when msgpack, an envelope or an encoded array is malformed."""

    code = "wire.decode"


class OversizeError(WireError):
    """Raised when a payload is larger than its size cap (checked before decoding)."""

    code = "wire.oversize"


class VersionError(WireError):
    """Raised when a payload names a protocol version this peer does not speak."""

    code = "wire.version"


class BudgetError(OwdlError):
    """Raised when a budget is refused or overrun (base of the budget errors)."""

    code = "budget"


class BudgetRefused(BudgetError):
    """Raised when a requested budget cannot be granted at all, before anything runs."""

    code = "budget.refused"


class BudgetExceeded(BudgetError):
    """Raised when a running questioner goes past one of its granted caps."""

    code = "budget.exceeded"


class QuestionerError(OwdlError):
    """Raised when a questioner program cannot be used (base of the questioner errors)."""

    code = "questioner"


class QuestionerLoadError(QuestionerError):
    """Raised when a questioner's source cannot be found, read or compiled."""

    code = "questioner.load"


class QuestionerCheckError(QuestionerError):
    """Raised when a questioner fails the static check (a banned import, no entry point)."""

    code = "questioner.check"


class KindUnavailable(QuestionerError):
    """Raised when a questioner needs a kind of answer the teacher does not offer."""

    code = "questioner.kind"


class SelectionError(QuestionerError):
    """Raised when a questioner returns a selection that is not valid for its pool."""

    code = "questioner.selection"


class QuestionerCrashed(QuestionerError):
    """Raised when the questioner program itself raised while running."""

    code = "questioner.crashed"


class SandboxError(OwdlError):
    """Raised when the sandbox cannot run or stop a questioner (base of the sandbox errors)."""

    code = "sandbox"


class SandboxUnavailable(SandboxError):
    """Raised when a required isolation layer cannot be installed on this host."""

    code = "sandbox.unavailable"


class SandboxViolation(SandboxError):
    """Raised when the child was killed by its seccomp filter or an rlimit."""

    code = "sandbox.violation"


class SandboxTimeout(SandboxError):
    """Raised when the child overran its thinking time or wall-clock time."""

    code = "sandbox.timeout"


class SandboxMemory(SandboxError):
    """Raised when the child hit its memory cap."""

    code = "sandbox.memory"


class SandboxProtocolError(SandboxError):
    """Raised when the child sends garbage or oversize frames on its pipe."""

    code = "sandbox.protocol"


class MeshError(OwdlError):
    """Raised when talking to another peer fails (base of the mesh errors)."""

    code = "mesh"


class PeerUnavailable(MeshError):
    """Raised when a peer does not reply, is dead, or the reply list is empty."""

    code = "mesh.unavailable"


class MeshTimeout(MeshError):
    """Raised when no end marker arrives before the request's deadline."""

    code = "mesh.timeout"


class Busy(MeshError):
    """Raised when the teacher's work pool is full and it turns a request away."""

    code = "mesh.busy"


class DuplicateRobot(MeshError):
    """Two processes answered one request as the same robot id."""

    code = "mesh.duplicate"


class Cancelled(MeshError):
    """The teacher stopped a transfer whose requester left (its session closed)."""

    code = "mesh.cancelled"


class AccessDenied(MeshError):
    """Raised when the requester is not allowed to ask this peer."""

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
    """Raised when the audit ledger cannot be used (base of the ledger errors)."""

    code = "ledger"


class LedgerTampered(LedgerError):
    """Raised when the ledger's hash chain does not verify."""

    code = "ledger.tampered"


class LedgerCorrupt(LedgerError):
    """The rows' chain verifies but the file does not pass SQLite's integrity check."""

    code = "ledger.corrupt"


class InboxError(OwdlError):
    """A delivery cannot be kept in (or read back from) a student's inbox."""

    code = "inbox"


class LearningError(OwdlError):
    """Raised when distillation cannot run on the samples and model given."""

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
