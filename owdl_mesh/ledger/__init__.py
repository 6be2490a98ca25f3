"""The audit ledger: every transfer, on both sides, in a hash-chained SQLite store.

See :mod:`owdl_mesh.ledger.store` for the schema and the chain rule, and
:func:`reconcile` for matching a teacher's ledger against a student's.
"""

from owdl_mesh.ledger.store import (
    LEDGER_SCHEMA_VERSION,
    VERDICTS,
    Ledger,
    LedgerEntry,
    Reconciliation,
    reconcile,
)

__all__ = ["LEDGER_SCHEMA_VERSION", "VERDICTS", "Ledger", "LedgerEntry", "Reconciliation",
           "reconcile"]
