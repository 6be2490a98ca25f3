"""The ledger's SQLite schema and how older files are upgraded to it.

Schema 1 had no delivery receipts, schema 2 added them (``served``/``abandoned`` outcomes,
``reply_sha256``), schema 3 the feature space, the request's bytes and the student's
verdict with its evidence. Every upgrade keeps every row and its hash
(:data:`~owdl_mesh.ledger.entry.OPTIONAL_COLUMNS` are outside the canonical JSON when NULL).
"""

from __future__ import annotations

from owdl_mesh.ledger.entry import COLUMNS, OPTIONAL_COLUMNS, OUTCOMES

__all__ = ["LEDGER_SCHEMA_VERSION", "RECOVERY", "ADDED_3", "SCHEMA", "MIGRATE_1_2", "MIGRATE_2_3"]

#: The schema this version writes.
LEDGER_SCHEMA_VERSION = 3

#: What a ledger error tells the operator to do.
RECOVERY = ("Recovery (docs/deployment.md §5): keep the file as evidence (`owdl audit` it, "
            "reconcile it against the other side's ledger), move it aside and start the peer "
            "on a new --ledger file.")

#: Columns added by schema 3 (``ALTER TABLE ADD COLUMN``; SQL type of each).
ADDED_3 = {"feature_space": "TEXT", "request_bytes": "INTEGER", "verdict": "TEXT",
            "evidence": "TEXT"}

SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS transfers (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    transfer_id TEXT NOT NULL,
    time REAL NOT NULL,
    role TEXT NOT NULL CHECK (role IN ('teacher', 'student')),
    robot_id TEXT NOT NULL,
    teacher_id TEXT NOT NULL,
    student_id TEXT NOT NULL,
    questioner TEXT NOT NULL,
    questioner_sha256 TEXT NOT NULL,
    requested TEXT NOT NULL,
    granted TEXT NOT NULL,
    questions_used INTEGER NOT NULL,
    samples INTEGER NOT NULL,
    per_class TEXT NOT NULL,
    bytes INTEGER NOT NULL,
    layers TEXT NOT NULL,
    outcome TEXT NOT NULL CHECK (outcome IN ({", ".join(f"'{o}'" for o in OUTCOMES)})),
    error_code TEXT,
    error_message TEXT,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL UNIQUE,
    reply_sha256 TEXT,
    feature_space TEXT,
    request_bytes INTEGER,
    verdict TEXT,
    evidence TEXT
);
CREATE INDEX IF NOT EXISTS transfers_tid ON transfers (transfer_id);
INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', '{LEDGER_SCHEMA_VERSION}');
"""
# Schema 1 → 2: the outcome CHECK gains the receipt states and the table gains reply_sha256.
# SQLite cannot alter a CHECK, so the table is rebuilt in one transaction; every row keeps
# its seq, columns and hash (reply_sha256 NULL is outside the canonical JSON).
MIGRATE_1_2 = SCHEMA.split("CREATE INDEX")[0].replace(
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);", "").replace(
    "CREATE TABLE IF NOT EXISTS transfers", "CREATE TABLE transfers_v2") + f"""
INSERT INTO transfers_v2 (seq, {", ".join(c for c in COLUMNS if c not in OPTIONAL_COLUMNS)}, hash)
    SELECT seq, {", ".join(c for c in COLUMNS if c not in OPTIONAL_COLUMNS)}, hash FROM transfers;
DROP TABLE transfers;
ALTER TABLE transfers_v2 RENAME TO transfers;
CREATE INDEX IF NOT EXISTS transfers_tid ON transfers (transfer_id);
UPDATE meta SET value = '3' WHERE key = 'schema_version';
"""
# Schema 2 → 3: four NULL-able columns (feature space, request bytes, the student's verdict
# and its evidence); no CHECK changes, so ALTER TABLE suffices and every row keeps its hash.
MIGRATE_2_3 = "".join(f"ALTER TABLE transfers ADD COLUMN {c} {t};\n" for c, t in ADDED_3.items()
                       ) + "UPDATE meta SET value = '3' WHERE key = 'schema_version';\n"
