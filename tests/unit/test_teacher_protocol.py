"""Both teacher handles are a ``qkit.Teacher``: the same members, with the same signatures.

The in-process :class:`TeacherHandle` and the sandbox's :class:`ChildTeacher` are compared
with the protocol member by member (names, parameters, resolved annotations), then one real
sandboxed transfer checks, from inside the questioner, what the handle it gets really is.
"""

from __future__ import annotations

import inspect
import typing

import numpy as np
import numpy.typing
import pytest

from owdl_mesh import qkit
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.sandbox.child import ChildTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import QuestionRecord, TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner, TeacherHandle

#: The handle as docs/questioners.md and qkit.Teacher's docstring describe it.
MEMBERS = {"ask": "method", "history": "method", "replay": "method", "budget": "property",
           "kind": "property", "questions_left": "property", "n_inputs": "property",
           "n_classes": "property", "rank_depth": "property", "k": "property",
           "params": "property"}
IMPLEMENTATIONS = [TeacherHandle, ChildTeacher]
BUDGET = Budget(max_questions=50, max_per_class=2, max_total=20, kind="ranks")
# the names the annotations use only under TYPE_CHECKING
TYPE_NAMES = {"ArrayLike": numpy.typing.ArrayLike, "Budget": Budget}


def _members(cls: type) -> dict[str, str]:
    out = {}
    for name in dir(cls):
        if name.startswith("_"):
            continue
        attr = inspect.getattr_static(cls, name)
        out[name] = ("property" if isinstance(attr, property)
                     else "method" if callable(attr) else "attribute")
    return out


def _signature(fn: typing.Callable) -> tuple:
    """Parameters (name, kind, default) and annotations resolved to objects."""
    hints = typing.get_type_hints(fn, globalns=vars(inspect.getmodule(fn)), localns=TYPE_NAMES)
    params = tuple((p.name, p.kind, p.default, hints.get(p.name))
                   for p in inspect.signature(fn).parameters.values())
    return params, hints.get("return")


def _callable_of(cls: type, name: str) -> typing.Callable:
    attr = inspect.getattr_static(cls, name)
    return attr.fget if isinstance(attr, property) else attr


def test_the_protocol_has_the_documented_members():
    assert _members(qkit.Teacher) == MEMBERS
    for name in MEMBERS:
        fn = _callable_of(qkit.Teacher, name)
        params, ret = _signature(fn)
        assert ret is not None, f"qkit.Teacher.{name} has no return annotation"
        assert all(a is not None for n, _, _, a in params if n != "self"), \
            f"qkit.Teacher.{name} has an untyped parameter"


@pytest.mark.parametrize("impl", IMPLEMENTATIONS, ids=lambda c: c.__name__)
def test_implementation_matches_the_protocol_member_by_member(impl):
    assert qkit.Teacher in impl.__mro__  # explicit: a type checker checks the class itself
    assert not getattr(impl, "__abstractmethods__", None), "abstract members left unimplemented"
    got = _members(impl)
    assert got == MEMBERS, "public members differ from qkit.Teacher's"
    for name in MEMBERS:
        assert _signature(_callable_of(impl, name)) == _signature(_callable_of(qkit.Teacher, name)), \
            f"{impl.__name__}.{name} has another signature than qkit.Teacher.{name}"


def _check_values(t: qkit.Teacher, budget: Budget, *, n_inputs: int, n_classes: int,
                  rank_depth: int, k: int, params: dict) -> None:
    assert isinstance(t, qkit.Teacher)
    assert t.budget is budget or t.budget == budget
    assert t.kind == budget.kind and type(t.kind) is str
    assert (t.n_inputs, t.n_classes, t.rank_depth, t.k) == (n_inputs, n_classes, rank_depth, k)
    assert all(type(v) is int for v in (t.n_inputs, t.n_classes, t.rank_depth, t.k,
                                         t.questions_left))
    assert t.params == params and t.params is not params
    x, y = t.history()
    assert x.shape == (0, n_inputs) and x.dtype == np.float32
    assert y.shape == (0, rank_depth) and y.dtype == np.int32


def test_both_handles_hold_the_same_facts():
    loc = PrototypeLocalizer.random(np.arange(5), n_classes=12, n_inputs=30, k=4, seed=1,
                                    rank_depth=6)
    record = QuestionRecord(TeacherModel(loc), BUDGET)
    params = {"a": 1, "b": "x"}
    h = TeacherHandle(record, params, 4)
    _check_values(h, BUDGET, n_inputs=30, n_classes=12, rank_depth=6, k=4, params=params)
    assert h.questions_left == 50
    c = ChildTeacher({"budget": BUDGET.to_dict(), "params": params, "k": 4, "n_inputs": 30,
                      "n_classes": 12, "rank_depth": 6, "questions_left": 50})
    _check_values(c, BUDGET, n_inputs=30, n_classes=12, rank_depth=6, k=4, params=params)
    assert c.questions_left == 50


# one questioner that checks its handle from the inside, run in-process and in the sandbox
CHECKER = '''"""Checks that its teacher is a qkit.Teacher, then asks once."""
import numpy as np
from owdl_mesh import qkit

NAME = "checker"
ACCEPTS = ("probs", "ranks", "label")
PARAMS = {"note": "x"}


def run(teacher: qkit.Teacher, rng: np.random.Generator) -> dict:
    assert isinstance(teacher, qkit.Teacher), type(teacher).__mro__
    for name in ("n_inputs", "n_classes", "rank_depth", "k", "questions_left"):
        assert type(getattr(teacher, name)) is int, name
    assert teacher.kind == teacher.budget.kind and teacher.params == {"note": "x"}
    left = teacher.questions_left
    y = teacher.ask(qkit.random_rr(rng, 5, teacher.n_inputs, teacher.k))
    assert teacher.questions_left == left - 5 and y.shape[0] == 5
    x, h = teacher.history()
    assert x.shape == (5, teacher.n_inputs) and (h == y).all()
    return {"history": [0, 1]}
'''


@pytest.mark.timeout(120)
def test_the_sandboxed_handle_is_a_teacher_from_inside():
    from owdl_mesh.sandbox import SandboxRunner

    program = QuestionerProgram.from_source(CHECKER, origin="test:checker")
    teacher = TeacherModel(PrototypeLocalizer.random(np.arange(0, 20, 2), seed=4))
    budget = BUDGET.replace(wall_time_s=30.0, think_time_s=20.0)
    ref = InProcessRunner().run(program, teacher, budget, seed=3)
    assert ref.ok, (ref.error_code, ref.error_message)
    with SandboxRunner() as sandbox:
        res = sandbox.run(program, teacher, budget, seed=3)
    assert res.ok, (res.error_code, res.error_message, res.stderr[-500:])
    assert res.samples.encode() == ref.samples.encode()
