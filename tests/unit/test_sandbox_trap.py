"""``sandbox.violation`` names the forbidden system call (the seccomp trap report).

Real children, no mocks. The questioners reach ctypes/os through the runtime's frames, as
the attack suite's do, and are built without the static check.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from owdl_mesh.localizers.base import ReplayBuffer
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.sandbox import SandboxRunner, seccomp, syscalls
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram
from owdl_mesh.transfer.record import TeacherModel

pytestmark = pytest.mark.timeout(120)

BUDGET = Budget(max_questions=300, max_per_class=3, max_total=100, max_replay_per_class=2,
                wall_time_s=10.0, think_time_s=5.0, memory_mb=512)
SOCKET_NR = {"x86_64": 41, "aarch64": 198}
FRAMES = '''
def _g(name):
    try:
        raise Exception
    except Exception as e:
        f = e.__traceback__.tb_frame
    while f is not None:
        for ns in (f.f_locals, f.f_globals):
            if name in ns:
                return ns[name]
        f = f.f_back
    raise LookupError(name)


def _libc():
    return _g("sys").modules["ctypes"].CDLL(None)
'''


@pytest.fixture(scope="module")
def teacher() -> TeacherModel:
    loc = PrototypeLocalizer.random(np.arange(10), n_classes=100, n_inputs=100, k=10, seed=11)
    x = random_rr(np.random.default_rng(3), 200, 100, 10)
    return TeacherModel(loc, ReplayBuffer.from_samples(x, loc.answer(x, "label"), 3))


@pytest.fixture(scope="module")
def runner() -> SandboxRunner:
    r = SandboxRunner(pool_size=1)
    try:
        yield r
    finally:
        r.close()


def _run(runner: SandboxRunner, teacher: TeacherModel, body: str):
    src = ('NAME = "trap"\nACCEPTS = ("probs",)\n' + FRAMES + "\n\ndef run(teacher, rng):\n"
           + "\n".join("    " + ln for ln in body.strip("\n").splitlines()) + "\n")
    prog = QuestionerProgram(name="trap", source=src, accepts=("probs",), uses_replay=False,
                             origin="test:trap")
    res = runner.run(prog, teacher, BUDGET)
    assert not res.ok and res.error_code == "sandbox.violation", (res.error_code, res.error_message)
    return res


@pytest.mark.skipif(seccomp.machine() not in SOCKET_NR, reason="no syscall table for this machine")
def test_socket_through_ctypes_is_named(runner, teacher):
    res = _run(runner, teacher, "_libc().socket(2, 1, 0)\nreturn {}")
    assert f"forbidden system call: socket ({SOCKET_NR[seccomp.machine()]})" in res.error_message


def test_fork_is_named(runner, teacher):
    res = _run(runner, teacher, "_g('os').fork()\nreturn {}")
    assert re.search(r"forbidden system call: clone3? \(\d+\)", res.error_message), res.error_message


def test_a_forbidden_argument_is_named_too(runner, teacher):
    # write() is allowed on fds 1 and 2 only
    nr = seccomp.ARCHES[seccomp.machine()][1]["write"]
    res = _run(runner, teacher, "_g('os').write(5, b'x')\nreturn {}")
    assert f"forbidden system call: write ({nr})" in res.error_message


def test_nothing_runs_after_the_trapped_call(runner, teacher):
    # the handler is libc's _exit: the questioner never sees the call fail
    res = _run(runner, teacher, "_libc().socket(2, 1, 0)\n_g('os').write(2, b'STILL-HERE')\n"
                                "return {'history': [0]}")
    assert "STILL-HERE" not in res.stderr
    assert res.sandbox.exit == 31


def test_the_handler_cannot_be_replaced_or_ignored(runner, teacher):
    # signal(SIGSYS, SIG_IGN) is itself trapped; so is installing any other handler
    nr = seccomp.ARCHES[seccomp.machine()][1]["rt_sigaction"]
    res = _run(runner, teacher, "_libc().signal(31, 1)\n_libc().socket(2, 1, 0)\nreturn {}")
    assert f"forbidden system call: rt_sigaction ({nr})" in res.error_message
    res = _run(runner, teacher, "_g('sys').modules['signal'].signal(31, lambda *a: None)\n"
                                "_libc().socket(2, 1, 0)\nreturn {}")
    assert "rt_sigaction" in res.error_message


def test_blocking_sigsys_still_ends_the_child(runner, teacher):
    # the kernel unblocks a forced SIGSYS and resets it to the default: death by signal
    res = _run(runner, teacher, "_g('sys').modules['signal'].pthread_sigmask(0, [31])\n"
                                "_libc().socket(2, 1, 0)\n_g('os').write(2, b'STILL-HERE')\n"
                                "return {'history': [0]}")
    assert "STILL-HERE" not in res.stderr
    assert res.sandbox.exit == -31


def test_rt_sigaction_rule_guards_only_setting_sigsys():
    arch = seccomp.machine()
    deny = seccomp.RET_TRAP | 0x5EC
    prog = seccomp.build_filter(arch, deny=deny)
    assert prog[2] == (0x06, 0, 0, seccomp.RET_KILL_PROCESS)   # a foreign ABI still kills
    assert prog[-1] == (0x06, 0, 0, deny)                       # anything else traps
    nr = seccomp.ARCHES[arch][1]["rt_sigaction"]
    i = next(i for i, ins in enumerate(prog) if ins == (0x15, 0, 8, nr))
    assert prog[i + 2] == (0x15, 0, 5, 31)                        # SIGSYS …
    assert prog[i + 7] == (0x06, 0, 0, deny) and prog[i + 8] == (0x06, 0, 0, seccomp.RET_ALLOW)


def test_syscall_names_cover_the_allow_list():
    for arch, (_audit, nrs) in seccomp.ARCHES.items():
        for name, nr in nrs.items():
            assert syscalls.name(nr, arch) == name
    assert syscalls.name(10**6, "x86_64") is None and syscalls.name(0, "sparc") is None
