"""The audit ledger: every transfer, on both sides, in a hash-chained SQLite store.

Modules: :mod:`.entry` (a row, :class:`LedgerEntry`, and the chain rule), :mod:`.schema`
(the SQLite schema and its migrations), :mod:`.store` (:class:`Ledger`: one file, appended
to and read back), :mod:`.reading` (verification, export, states and totals),
:mod:`.reconcile` (matching a teacher's ledger against a student's), :mod:`.query`
(``owdl audit``'s per-transfer listing).
"""

from owdl_mesh.ledger.entry import VERDICTS, LedgerEntry
from owdl_mesh.ledger.reconcile import Reconciliation, reconcile
from owdl_mesh.ledger.schema import LEDGER_SCHEMA_VERSION
from owdl_mesh.ledger.store import Ledger

__all__ = ["LEDGER_SCHEMA_VERSION", "VERDICTS", "Ledger", "LedgerEntry", "Reconciliation",
           "reconcile"]
