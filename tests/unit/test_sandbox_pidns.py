"""The questioner runs as pid 1 of its own PID namespace (layer ``pidns``, issue 12.6).

Real children, no mocks. Before, the child was a host pid: it could name the teacher's and
other jobs' pids (and, with the filter bypassed, list them in /proc and signal them).
Kills, timeouts, the warm pool and the reaper must work as before with the keeper process.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from owdl_mesh.localizers.base import ReplayBuffer
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.sandbox import LAYERS, SandboxConfig, SandboxPool, SandboxRunner
from owdl_mesh.sandbox.reaper import REAPER
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner
from owdl_mesh.transfer.record import TeacherModel

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(os.geteuid() != 0, reason="a PID namespace needs root here")]

BUDGET = Budget(max_questions=300, max_per_class=3, max_total=100, max_replay_per_class=2,
                wall_time_s=10.0, think_time_s=5.0, memory_mb=512)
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
'''


@pytest.fixture(scope="module")
def teacher() -> TeacherModel:
    loc = PrototypeLocalizer.random(np.arange(10), n_classes=100, n_inputs=100, k=10, seed=11)
    x = random_rr(np.random.default_rng(3), 200, 100, 10)
    return TeacherModel(loc, ReplayBuffer.from_samples(x, loc.answer(x, "label"), 3))


def _prog(body: str) -> QuestionerProgram:
    src = ('NAME = "pid"\nACCEPTS = ("probs",)\n' + FRAMES + "\n\ndef run(teacher, rng):\n"
           + "\n".join("    " + ln for ln in body.strip("\n").splitlines()) + "\n")
    return QuestionerProgram(name="pid", source=src, accepts=("probs",), uses_replay=False,
                             origin="test:pid")


def _zombies_of_this_process() -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", "rb") as f:
                    fields = f.read().rsplit(b")", 1)[1].split()
            except OSError:
                continue
            if fields[0] == b"Z" and int(fields[1]) == os.getpid():
                out.append(int(d))
    return out


def test_the_questioner_is_pid_1_of_its_own_namespace(teacher):
    with SandboxRunner(pool_size=0) as r:
        res = r.run(_prog("raise RuntimeError(f'pid={_g(\"os\").getpid()}')"), teacher, BUDGET)
    assert "pidns" in res.layers, res.sandbox.layer_notes
    assert res.layers.index("utsns") < res.layers.index("pidns") < res.layers.index("rlimits")
    assert set(res.layers) <= set(LAYERS)
    assert res.error_code == "questioner.crashed" and "pid=1" in (res.error_message or ""), res.error_message
    assert res.sandbox.pid != 1  # the host knows the questioner by its host pid


def test_without_the_filter_it_still_sees_no_host_pid(teacher):
    # seccomp off on purpose (the filter alone forbids open/kill/getppid), and the fd limit
    # (listdir needs a fourth fd): the namespace is the second lock — /proc lists only its
    # own pid, the teacher's pid does not exist
    body = (f"o = _g('os')\npids = sorted(int(p) for p in o.listdir('/proc') if p.isdigit())\n"
            f"try:\n    o.kill({os.getpid()}, 0)\n    seen = 'alive'\nexcept ProcessLookupError:\n"
            f"    seen = 'none'\nraise RuntimeError(f'pids={{pids}} ppid={{o.getppid()}} teacher={{seen}}')")
    with SandboxRunner(pool_size=0, allow_unconfined=True, _skip_layers=("seccomp", "rlimits")) as r:
        res = r.run(_prog(body), teacher, BUDGET)
    assert "pidns" in res.layers and "seccomp" not in res.layers
    msg = res.error_message or ""
    assert "ppid=0" in msg and "teacher=none" in msg, msg
    if "remounted" in res.sandbox.layer_notes.get("proc", ""):
        assert "pids=[1]" in msg, msg
    assert len(os.listdir("/proc")) > 3  # the host's /proc is untouched


def test_kill_timeouts_pool_and_reaper_leave_no_process(teacher):
    before = set(_zombies_of_this_process())
    # the pool's memory cap is the budget's: this host cannot lower a warm child's
    with SandboxRunner(pool_size=1, config=SandboxConfig(memory_mb=BUDGET.memory_mb)) as r:
        assert r.pool.wait_full(60)
        spin = r.run(_prog("while True:\n    pass"), teacher, BUDGET.replace(think_time_s=0.3))
        block = r.run(_prog("_g('os').read(0, 1)\nreturn {}"), teacher,
                      BUDGET.replace(wall_time_s=0.5))
        trap = r.run(_prog("_g('os').fork()\nreturn {}"), teacher, BUDGET)
        assert r.pool.wait_full(60)
        ok = r.run(load_questioner("rr"), teacher, BUDGET)
        results = (spin, block, trap, ok)
        assert [x.error_code for x in results] == ["sandbox.timeout", "sandbox.timeout",
                                                  "sandbox.violation", None], \
            [(x.error_code, x.error_message) for x in results]
        assert ok.ok and ok.sandbox.start == "warm" and "pidns" in ok.layers
        assert REAPER.drain(30)
        for x in results:
            assert not os.path.exists(f"/proc/{x.sandbox.pid}")  # reaped by its keeper
    assert set(_zombies_of_this_process()) <= before  # and every keeper reaped by the host


def test_killing_an_idle_child_kills_and_reaps_both_processes():
    with open("/proc/self/mountinfo") as f:
        mounts = f.read()
    with SandboxPool(0) as pool:
        child = pool.start_child()
        with open("/proc/self/mountinfo") as f:  # the /proc remount stayed in the child's
            assert f.read() == mounts           # mount namespace (made private first)
        qpid, keeper = child.pid, child.proc.pid
        assert qpid != keeper and "pidns" in child.layers
        with open(f"/proc/{qpid}/status") as f:
            nspid = next(line for line in f if line.startswith("NSpid:")).split()[1:]
        assert nspid == [str(qpid), "1"]
        assert child.kill() == -9
    assert not os.path.exists(f"/proc/{qpid}") and not os.path.exists(f"/proc/{keeper}")


def test_pidns_can_be_skipped_and_is_then_reported_as_such(teacher):
    with SandboxRunner(pool_size=0, _skip_layers=("pidns",)) as r:
        res = r.run(_prog("raise RuntimeError(f'pid={_g(\"os\").getpid()}')"), teacher, BUDGET)
    assert "pidns" not in res.layers
    assert res.sandbox.layer_notes["pidns"] == "skipped on request"
    assert f"pid={res.sandbox.pid}" in (res.error_message or "")


def test_a_keeper_killed_first_takes_its_questioner_along():
    import signal
    import time

    with SandboxPool(0) as pool:
        child = pool.start_child()
        qpid, keeper = child.pid, child.proc.pid
        os.kill(keeper, signal.SIGKILL)  # not how the host kills; PR_SET_PDEATHSIG covers it
        end = time.monotonic() + 10
        state = b"R"
        while time.monotonic() < end:
            try:
                with open(f"/proc/{qpid}/stat", "rb") as f:
                    state = f.read().rsplit(b")", 1)[1].split()[0]
            except OSError:
                state = b"gone"
            if state in (b"Z", b"X", b"gone"):
                break
            time.sleep(0.01)
        assert state in (b"Z", b"X", b"gone")
        child.kill()


def test_the_cpu_rlimit_still_ends_pid_1(teacher):
    # as a namespace's init the questioner ignores RLIMIT_CPU's soft SIGXCPU; the hard limit
    # (one second later) kills it, and that is still a timeout. The watchdog is set far
    # away (20 s) so the 1 s rlimit of the pool's children is what ends it.
    spin = QuestionerProgram(name="s", source="NAME = 's'\nACCEPTS = ('probs',)\n\n\n"
                             "def run(teacher, rng):\n    while True:\n        pass\n",
                             accepts=("probs",), uses_replay=False, origin="test:spin")
    with SandboxRunner(pool_size=1, config=SandboxConfig(memory_mb=BUDGET.memory_mb, cpu_s=1)) as r:
        assert r.pool.wait_full(60)
        res = r.run(spin, teacher, BUDGET.replace(think_time_s=20.0, wall_time_s=30.0))
    assert res.sandbox.start == "warm" and "pidns" in res.layers
    assert res.error_code == "sandbox.timeout" and res.sandbox.exit == -9, (res.error_message, res.sandbox)
