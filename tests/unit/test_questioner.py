"""Questioner programs: static checks, loading by reference, the in-process runner's outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh.errors import QuestionerCheckError, QuestionerLoadError
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, builtin_questioners, load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner

OK = "import numpy as np\nNAME='t'\nACCEPTS=('label',)\ndef run(teacher, rng):\n    return {'history': []}\n"
TEACHER = TeacherModel(PrototypeLocalizer.random(np.arange(3), seed=0))


@pytest.mark.parametrize("src,msg", [
    ("import os\n" + OK, "import of 'os' is not allowed"),
    (OK.replace("def run(teacher, rng)", "def run(teacher)"), r"exactly \(teacher, rng\)"),
    (OK.replace("NAME='t'", "NAME='Bad Name'"), "NAME"),
    (OK.replace("ACCEPTS=('label',)", "ACCEPTS=('smell',)"), "ACCEPTS"),
    ("def run(:", "syntax error"),
])
def test_static_check(src, msg):
    with pytest.raises(QuestionerCheckError, match=msg):
        QuestionerProgram.from_source(src)


def test_loading_by_name_and_file(tmp_path):
    assert {"random", "rr", "entropy", "mixup", "replay"} <= set(builtin_questioners())
    assert load_questioner("entropy").accepts == ("probs",)
    p = tmp_path / "mine.py"
    p.write_text(OK)
    assert load_questioner(str(p)).name == "t"
    with pytest.raises(QuestionerLoadError, match="unknown questioner"):
        load_questioner("nope")
    with pytest.raises(QuestionerLoadError, match="does not exist"):
        load_questioner(str(tmp_path / "missing.py"))


@pytest.mark.parametrize("body,code", [
    ("    raise ValueError('boom')", "questioner.crashed"),
    ("    teacher.ask(np.zeros((11, 100), np.float32))\n    return {}", "budget.exceeded"),
    ("    return {'history': [12345]}", "questioner.selection"),
    ("    return {'history': [], 'replay': [0]}", "questioner.selection"),
])
def test_runner_turns_questioner_failures_into_results(body, code):
    src = OK.split("def run", 1)[0] + "def run(teacher, rng):\n" + body + "\n"
    r = InProcessRunner().run(QuestionerProgram.from_source(src), TEACHER,
                              Budget(max_questions=10, kind="label"))
    assert not r.ok and r.error_code == code, r.error_message


def test_runner_success_counts_questions_and_bytes():
    src = OK.replace("return {'history': []}",
                     "teacher.ask(np.eye(100, dtype=np.float32)[:4])\n    return {'history': [0]}")
    r = InProcessRunner().run(QuestionerProgram.from_source(src), TEACHER, Budget(max_questions=10, kind="label"))
    assert r.ok and r.questions_used == 4 and r.reply_bytes == r.samples.count_bytes() and len(r.samples) == 1
