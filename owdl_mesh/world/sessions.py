"""The 27 sessions (NCLT's dates) and what each date does to the synthetic campus.

docs/design.md §5: test session ``2012-08-04``, embedding (GCN) session ``2012-04-29`` and the 25
training sessions in the paper's order. The appearance factors below are properties of the
*synthetic* world (loosely after Ann Arbor's seasons), not measurements of NCLT.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

__all__ = ["TEST_SESSION", "EMBEDDING_SESSION", "TRAINING_SESSIONS", "ALL_SESSIONS",
           "Appearance", "appearance_of"]

TEST_SESSION = "2012-08-04"
EMBEDDING_SESSION = "2012-04-29"
TRAINING_SESSIONS: tuple[str, ...] = (
    "2012-03-25", "2012-03-31", "2013-04-05", "2012-05-11", "2012-05-26",
    "2012-06-15", "2012-08-20", "2012-09-28", "2012-10-28", "2012-11-04", "2012-11-16",
    "2012-11-17", "2012-12-01", "2012-01-08", "2013-01-10", "2012-01-15", "2012-01-22",
    "2012-02-02", "2012-02-04", "2012-02-05", "2012-02-12", "2012-02-18", "2012-02-19",
    "2013-02-23", "2012-03-17",
)
#: All 27 sessions in date order.
ALL_SESSIONS: tuple[str, ...] = tuple(sorted((*TRAINING_SESSIONS, EMBEDDING_SESSION, TEST_SESSION)))

# Leaf cover by month (0 = bare, 1 = full summer foliage).
_FOLIAGE = {1: 0.0, 2: 0.0, 3: 0.05, 4: 0.35, 5: 0.8, 6: 1.0, 7: 1.0, 8: 1.0, 9: 0.9,
            10: 0.6, 11: 0.2, 12: 0.0}
# Snow on the ground (0..1), by date; absent = none.
_SNOW = {
    "2012-01-08": 0.3, "2012-01-15": 0.6, "2012-01-22": 0.8, "2012-02-02": 0.4,
    "2012-02-04": 0.5, "2012-02-05": 0.5, "2012-02-12": 0.7, "2012-02-18": 0.6,
    "2012-02-19": 0.6, "2012-03-17": 0.05, "2012-12-01": 0.2, "2013-01-10": 0.7,
    "2013-02-23": 0.8, "2013-04-05": 0.1,
}
# Poor light (dusk, overcast winter afternoons): more segmentation errors.
_DARK = {"2012-11-04": 0.5, "2012-12-01": 0.6, "2013-01-10": 0.4, "2012-02-12": 0.3,
         "2012-11-16": 0.3, "2013-02-23": 0.3}
_CONSTRUCTION_START = _dt.date(2012, 6, 1)
_CONSTRUCTION_FULL = _dt.date(2013, 1, 1)


@dataclass(frozen=True)
class Appearance:
    """Date-dependent appearance of the campus, each in 0..1 (before difficulty scaling)."""

    foliage: float
    snow: float
    darkness: float
    cars: float
    construction: float


def appearance_of(session: str) -> Appearance:
    """The appearance factors of a session name ``YYYY-MM-DD``."""
    d = _dt.date.fromisoformat(session)
    cons = (d - _CONSTRUCTION_START).days / (_CONSTRUCTION_FULL - _CONSTRUCTION_START).days
    # Weekdays have more parked cars than weekends.
    cars = 0.8 if d.weekday() < 5 else 0.35
    return Appearance(foliage=_FOLIAGE[d.month], snow=_SNOW.get(session, 0.0),
                      darkness=_DARK.get(session, 0.1), cars=cars,
                      construction=min(1.0, max(0.0, cons)))
