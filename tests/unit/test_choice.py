"""Choosing teachers by their cards: new classes first, useless ones skipped, reasons given."""

from __future__ import annotations

from owdl_mesh.learning.choice import choose_teachers
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.link import Card
from owdl_mesh.transfer.questioner import load_questioner

QS = [load_questioner("entropy"), load_questioner("rr")]


def _card(robot, classes, kinds=("probs", "ranks", "label"), per_class=10):
    return Card(robot_id=robot, kinds=kinds, caps=Budget(max_per_class=per_class), replay=False,
                n_inputs=100, n_classes=100, classes=classes)


def test_greedy_order_by_classes_not_yet_known():
    cards = [_card("a", (1, 2, 3)), _card("b", (3, 4, 5, 6, 7)), _card("c", (4, 5)),
             _card("d", (8,)), _card("e", (1, 2)), _card("u", None)]
    got = choose_teachers(cards, known=(1, 2), questioners=QS)
    assert [(c.robot_id, c.chosen) for c in got] == [
        ("b", True), ("d", True), ("u", True), ("a", False), ("c", False), ("e", False)]
    assert got[0].new_classes == (3, 4, 5, 6, 7) and got[0].order == 1
    assert "5 new classes of 5" in got[0].reason and "entropy on probs" in got[0].reason
    skipped = {c.robot_id: c.reason for c in got if not c.chosen}
    assert "all known to this student" in skipped["a"]  # 3 came with b
    assert "all known" in skipped["e"] and "undisclosed" in got[2].reason


def test_kind_and_cap_break_ties_and_unservable_teachers_say_why():
    cards = [_card("label", (5,), kinds=("label",)), _card("rich", (6,)),
             _card("big", (7,), per_class=50)]
    got = choose_teachers(cards, known=(), questioners=[load_questioner("entropy")])
    assert [c.robot_id for c in got if c.chosen] == ["big", "rich"]
    (label,) = [c for c in got if c.robot_id == "label"]
    assert not label.chosen and "entropy" in label.reason and "label" in label.reason


def test_limit():
    cards = [_card("a", (1,)), _card("b", (2, 3)), _card("c", (4, 5, 6))]
    got = choose_teachers(cards, known=(), questioners=QS, limit=2)
    assert [c.robot_id for c in got if c.chosen] == ["c", "b"]
    assert "at most 2 teachers" in [c for c in got if c.robot_id == "a"][0].reason


def test_students_spread_over_equal_teachers():
    """bench_fleet: with the id as the last tie-break, 25 students all bought from t0 and t1
    while 23 equal teachers idled."""
    cards = [_card(f"t{i}", (40 + i,)) for i in range(20)]
    firsts = {choose_teachers(cards, known=(), questioners=QS, limit=1, student=f"s{j}")[0].robot_id
              for j in range(20)}
    assert len(firsts) >= 8  # each student its own order
    again = choose_teachers(cards, known=(), questioners=QS, limit=1, student="s3")[0].robot_id
    assert again == choose_teachers(cards, known=(), questioners=QS, limit=1, student="s3")[0].robot_id


def test_equal_teachers_are_chosen_by_the_load_they_announce():
    """Issue 20: the load a teacher announces beside its card orders equal teachers — queued
    and running per worker first, then transfers started in the last minute — and a teacher
    that announces none counts as idle; a more useful teacher still wins whatever its load."""
    cards = [_card("busy", (1,)), _card("warm", (2,)), _card("idle", (3,)), _card("old", (4,)),
             _card("useful", (5, 6))]
    loads = {"busy": {"queued": 3, "running": 2, "workers": 2, "drain_s": 4.0, "recent": 9},
             "warm": {"queued": 0, "running": 0, "workers": 2, "drain_s": 0.0, "recent": 5},
             "idle": {"queued": 0, "running": 0, "workers": 2, "drain_s": 0.0, "recent": 0},
             "useful": {"queued": 8, "running": 2, "workers": 2, "drain_s": 9.0, "recent": 30},
             "old": None}
    import random

    for seed in range(5):  # whatever the student's own draw
        got = choose_teachers(cards, known=(), questioners=QS, loads=loads, tie_break=random.Random(seed))
        order = [c.robot_id for c in got if c.chosen]
        assert order[0] == "useful" and order[-2:] == ["warm", "busy"], order
        assert set(order[1:3]) == {"idle", "old"}
    assert any("load 3 queued, 2 running, 9 in the last minute" in c.reason for c in got)


def test_a_random_tie_break_is_the_students_own_draw():
    """Issue 20: with a per-student random draw, alike students (even with the same id)
    spread over equal, equally loaded teachers."""
    import random

    cards = [_card(f"t{i}", (40 + i,)) for i in range(25)]
    picks = [c.robot_id for j in range(25)
             for c in choose_teachers(cards, known=(), questioners=QS, limit=2, student="same",
                                      tie_break=random.Random(j))[:2]]
    assert len(set(picks)) >= 15  # 50 picks over 25 teachers; by id alone: 2
