"""Hostile questions never print numpy warnings on a teacher's stderr (issue 12, messages).

Questions inside the allowed range (±1e6) can still overflow a model's scores: a prototype
teacher with a small temperature, an MLP with large weights. Before, numpy printed
``…/owdl_mesh/localizers/prototype.py:55: RuntimeWarning: overflow encountered …`` (a host
path) on the teacher's stderr, and ``ranks``/``label`` answers were sorted from NaN and sent.
Now every kind is a ``data`` error and stderr stays quiet.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from owdl_mesh.errors import DataError
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr

pytestmark = pytest.mark.timeout(120)

# A real teacher process (warnings at Python's defaults, not pytest's "error"): localize and
# a transfer whose questioner asks the hostile rows; it prints the outcomes as JSON.
TEACHER = r'''
import json, sys
import numpy as np
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel

base = PrototypeLocalizer.random(np.arange(5, 9), seed=2)
loc = PrototypeLocalizer(base.prototypes, base.classes, base.n_classes, temperature=1e-33)
link = LocalTeacher("t1", TeacherModel(loc), Budget(max_questions=500, max_per_class=5, max_total=100),
                    round_trip=True)
out = {}
normal = random_rr(np.random.default_rng(1), 4)
out["normal"] = link.localize(normal, "label").tolist()
hostile = np.full((4, 100), 1e6, np.float32)
hostile[::2] *= -1
for kind in ("probs", "ranks", "label"):
    try:
        out[kind] = link.localize(hostile, kind).tolist()
    except Exception as exc:
        out[kind] = getattr(exc, "code", type(exc).__name__)
src = ('NAME = "h"\nACCEPTS = ("ranks",)\n\ndef run(teacher, rng):\n'
       '    import numpy as np\n    teacher.ask(np.full((3, 100), -1e6, np.float32))\n    return {}\n')
r = link.transfer(QuestionerProgram.from_source(src, origin="hostile"), Budget(
    max_questions=50, max_per_class=2, max_total=10, kind="ranks"))
out["transfer"] = r.error_code
print(json.dumps(out))
'''


def test_a_teacher_process_prints_no_numpy_warnings_for_hostile_questions():
    p = subprocess.run([sys.executable, "-c", TEACHER], capture_output=True, text=True, timeout=100)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Warning" not in p.stderr and "owdl_mesh" not in p.stderr, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(out["normal"]) == 4                                  # ordinary questions still answered
    assert out["probs"] == out["ranks"] == out["label"] == "data", out
    assert out["transfer"] == "data", out


def test_prototype_softmax_overflow_is_a_data_error_for_every_kind():
    base = PrototypeLocalizer.random(np.arange(5, 9), seed=2)
    loc = PrototypeLocalizer(base.prototypes, base.classes, base.n_classes, temperature=1e-33)
    hostile = np.full((2, 100), 1e6, np.float32)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for kind in ("probs", "ranks", "label"):
            with pytest.raises(DataError, match="overflow for 2 question row"):
                loc.answer(hostile, kind)
    assert not seen, [str(w.message) for w in seen]
    assert loc.answer(random_rr(np.random.default_rng(1), 3), "label").shape == (3,)


def test_mlp_logits_overflow_is_a_data_error_without_warnings():
    torch = pytest.importorskip("torch")
    from owdl_mesh.localizers.mlp import MLPLocalizer

    loc = MLPLocalizer(100, 100, 32, seed=1)
    with torch.no_grad():
        for prm in loc.net.parameters():
            prm.mul_(1e20)  # logits reach float32's inf for large questions
    hostile = np.full((2, 100), 1e6, np.float32)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(DataError, match="overflow"):
            loc.answer(hostile, "ranks")
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in seen]


def test_localize_runs_any_localizer_without_numpy_warnings():
    # a third-party localizer doing its own overflowing numpy: the teacher refuses the
    # answer (data) and no RuntimeWarning escapes onto its stderr
    from owdl_mesh.service import LocalTeacher
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.record import TeacherModel

    class Overflowing(PrototypeLocalizer):
        def answer(self, x, kind):
            return np.exp(np.asarray(x, np.float32)[:, :self.n_classes] * 1e3)

    base = PrototypeLocalizer.random(np.arange(5, 9), seed=2)
    link = LocalTeacher("t1", TeacherModel(Overflowing(base.prototypes, base.classes, base.n_classes)),
                        Budget(max_questions=50, max_per_class=2, max_total=10))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(DataError, match="returned invalid probs"):
            link.localize(np.full((2, 100), 1e3, np.float32), "probs")
    assert not seen, [str(w.message) for w in seen]


@pytest.mark.parametrize("runner", ["sandbox", "in-process"])
def test_a_transfer_runs_any_localizer_without_numpy_warnings(runner):
    # the host answers the questioner's asks with the teacher's model, sandboxed or not
    # (owdl peer teacher --unsandboxed): a third-party localizer's overflow is a refused ask
    # (data), not a RuntimeWarning on the teacher's stderr
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram
    from owdl_mesh.transfer.record import TeacherModel
    from owdl_mesh.transfer.runner import InProcessRunner

    class Overflowing(PrototypeLocalizer):
        def answer(self, x, kind):
            p = np.exp(np.asarray(x, np.float32) * 1e3)[:, :self.n_classes]
            return p / p.sum(axis=1, keepdims=True)

    base = PrototypeLocalizer.random(np.arange(5, 9), seed=2)
    model = TeacherModel(Overflowing(base.prototypes, base.classes, base.n_classes))
    src = ('NAME = "h"\nACCEPTS = ("probs",)\n\ndef run(teacher, rng):\n    import numpy as np\n'
           '    teacher.ask(np.full((3, 100), 1e3, np.float32))\n    return {}\n')
    prog = QuestionerProgram.from_source(src, origin="hostile")
    budget = Budget(max_questions=50, max_per_class=2, max_total=10)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        if runner == "sandbox":
            with SandboxRunner(pool_size=0) as r:
                res = r.run(prog, model, budget)
        else:
            res = InProcessRunner().run(prog, model, budget)
    assert res.error_code == "data", (res.error_code, res.error_message)
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in seen]
