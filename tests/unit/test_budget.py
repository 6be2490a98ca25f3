"""Budget: validation, clamping, refusals, wire form."""

from __future__ import annotations

import pytest

from owdl_mesh.errors import BudgetRefused, ConfigError
from owdl_mesh.transfer.budget import Budget


@pytest.mark.parametrize("field,value,msg", [
    ("max_questions", -1, "max_questions must be > 0 (got -1)"),
    ("max_per_class", 1.5, "max_per_class must be an integer"),
    ("kind", "vibes", "kind must be one of probs, ranks, label"),
    ("wall_time_s", 0, "wall_time_s must be a finite number > 0 (got 0)"),
    ("think_time_s", float("inf"), "think_time_s must be a finite number > 0 (got inf)"),
    ("max_replay_per_class", -2, "max_replay_per_class must be >= 0"),
])
def test_invalid_fields_say_what_and_got(field, value, msg):
    with pytest.raises(ConfigError) as e:
        Budget(**{field: value})
    assert msg in str(e.value)


def test_clamp_takes_the_minimum_and_never_upgrades_the_kind():
    caps = Budget(max_questions=100, max_per_class=5, max_total=50, kind="ranks", max_replay_per_class=2)
    got = Budget(max_questions=1000, max_per_class=3, max_total=500, kind="label",
                 max_replay_per_class=9).clamp(caps)
    assert (got.max_questions, got.max_per_class, got.max_total, got.kind, got.max_replay_per_class) == \
        (100, 3, 50, "label", 2)
    with pytest.raises(BudgetRefused, match="'probs' is not offered"):
        Budget(kind="probs").clamp(caps)
    with pytest.raises(BudgetRefused, match="no replay"):
        Budget(kind="label", max_replay_per_class=1).clamp(caps.replace(max_replay_per_class=0))


def test_wire_round_trip_rejects_unknown_keys():
    b = Budget(max_questions=7, kind="label")
    assert Budget.from_dict(b.to_dict()) == b
    with pytest.raises(ConfigError, match="unknown budget field.*max_fun"):
        Budget.from_dict({**b.to_dict(), "max_fun": 1})
