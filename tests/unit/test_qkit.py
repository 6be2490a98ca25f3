"""qkit as the questioners' stable API: what ``__all__`` holds, how it is documented, and
the batching helper ``ask_in_batches`` (the ask loop the built-ins used to copy)."""

from __future__ import annotations

import inspect
import re

import numpy as np
import pytest

from owdl_mesh import qkit
from owdl_mesh.errors import BudgetExceeded
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import builtin_questioners
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel
from owdl_mesh.transfer.runner import TeacherHandle

LOC = PrototypeLocalizer.random(np.arange(3, 9), n_classes=12, n_inputs=30, k=4, seed=2,
                                rank_depth=5)


class Spy(TeacherHandle):
    """A real in-process handle that also notes the rows of every ask."""

    def __init__(self, kind: str = "probs", questions: int = 50) -> None:
        budget = Budget(max_questions=questions, max_per_class=3, max_total=30, kind=kind)
        super().__init__(QuestionRecord(TeacherModel(LOC), budget), {}, 4)
        self.sizes: list[int] = []

    def ask(self, x):
        self.sizes.append(int(np.shape(x)[0]))
        return super().ask(x)


def _make(rng):
    return lambda m: qkit.random_rr(rng, m, 30, 4)


# -- the API -------------------------------------------------------------------------------

def test_all_names_exist_and_cover_what_the_builtins_use():
    assert len(set(qkit.__all__)) == len(qkit.__all__)
    for name in qkit.__all__:
        assert hasattr(qkit, name), name
    used = set()
    for path in builtin_questioners().values():
        used |= set(re.findall(r"\bqkit\.([A-Za-z_]\w*)", path.read_text()))
    assert used <= set(qkit.__all__), f"built-ins use qkit names outside __all__: {used - set(qkit.__all__)}"


@pytest.mark.parametrize("name", [n for n in qkit.__all__ if inspect.isfunction(getattr(qkit, n))])
def test_every_public_helper_has_a_numpy_docstring_with_shapes(name):
    doc = inspect.getdoc(getattr(qkit, name)) or ""
    assert re.search(r"^Parameters\n-{10}$", doc, re.M), f"{name}: no Parameters section"
    assert re.search(r"^Returns\n-{7}$", doc, re.M), f"{name}: no Returns section"
    assert "(" in doc.split("Returns", 1)[1], f"{name}: the Returns section gives no shape"


def test_the_module_docstring_says_what_is_stable():
    doc = qkit.__doc__ or ""
    assert re.search(r"^Stability\n-{9}$", doc, re.M)
    assert "__all__" in doc.split("Stability", 1)[1]


# -- ask_in_batches ------------------------------------------------------------------------

def test_a_callable_is_asked_batch_by_batch_exactly_like_the_plain_loop():
    t = Spy(questions=50)
    y = qkit.ask_in_batches(t, _make(np.random.default_rng(4)), n=23, batch=8)
    assert t.sizes == [8, 8, 7]
    # the loop the built-ins used to copy, on a fresh record with the same seed
    ref, rng = Spy(questions=50), np.random.default_rng(4)
    want = [ref.ask(qkit.random_rr(rng, min(8, 23 - s), 30, 4)) for s in range(0, 23, 8)]
    np.testing.assert_array_equal(y, np.concatenate(want))
    np.testing.assert_array_equal(t.history()[0], ref.history()[0])
    assert y.dtype == np.float32 and y.shape == (23, 12)
    assert t.questions_left == 27


@pytest.mark.parametrize(("n", "asked"), [(None, 50), (0, 50), (7, 7), (80, 50)])
def test_n_defaults_to_every_question_left_and_is_capped_by_it(n, asked):
    t = Spy(questions=50)
    y = qkit.ask_in_batches(t, _make(np.random.default_rng(0)), n=n, batch=16)
    assert y.shape[0] == asked == sum(t.sizes)
    assert t.questions_left == 50 - asked


def test_an_array_is_asked_in_order_from_a_private_copy():
    t = Spy(questions=50)
    x = qkit.random_rr(np.random.default_rng(1), 11, 30, 4)
    y = qkit.ask_in_batches(t, x, batch=5)
    assert t.sizes == [5, 5, 1]
    np.testing.assert_array_equal(y, LOC.answer(x, "probs"))
    keep = x.copy()
    x[:] = 0  # the caller's array stays its own: the record holds what was asked
    np.testing.assert_array_equal(t.history()[0], keep)
    one = qkit.ask_in_batches(t, keep[0])
    assert one.shape == (1, 12)


def test_an_array_past_the_budget_is_refused_by_the_teacher():
    t = Spy(questions=10)
    with pytest.raises(BudgetExceeded):
        qkit.ask_in_batches(t, qkit.random_rr(np.random.default_rng(1), 12, 30, 4), batch=4)
    assert t.sizes == [4, 4, 4] and t.questions_left == 2


def test_batch_below_one_counts_as_one():
    t = Spy(questions=3)
    qkit.ask_in_batches(t, _make(np.random.default_rng(0)), batch=0)
    assert t.sizes == [1, 1, 1]


def test_bad_n_is_a_clear_error():
    with pytest.raises(ValueError, match=r"`n` must be >= 0 \(got -1\)"):
        qkit.ask_in_batches(Spy(), _make(np.random.default_rng(0)), n=-1)
    with pytest.raises(ValueError, match="callable"):
        qkit.ask_in_batches(Spy(), np.zeros((2, 30), np.float32), n=2)


@pytest.mark.parametrize(("kind", "shape", "dtype"),
                         [("probs", (0, 12), np.float32), ("ranks", (0, 5), np.int32),
                          ("label", (0,), np.int32)])
def test_nothing_asked_gives_the_empty_answers_of_the_kind(kind, shape, dtype):
    t = Spy(kind)
    y = qkit.ask_in_batches(t, np.zeros((0, 30), np.float32))
    assert y.shape == shape and y.dtype == dtype and t.sizes == []
    e = qkit.empty_answers(t)
    assert e.shape == shape and e.dtype == dtype
    hy = t.history()[1]  # the record's own empty history agrees
    assert hy.shape == shape and hy.dtype == dtype
    full = qkit.ask_in_batches(t, _make(np.random.default_rng(0)), n=3)
    assert full.shape[1:] == shape[1:] and full.dtype == dtype
