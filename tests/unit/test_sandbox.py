"""The sandboxed runner: parity with in-process, layers, fail-closed, pool, watchdogs.

Real child processes, no mocks. Hostile questioners live in tests/attacks/.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import numpy as np
import pytest

from owdl_mesh.errors import ConfigError
from owdl_mesh.localizers.base import ReplayBuffer
from owdl_mesh.localizers.prototype import PrototypeLocalizer
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.sandbox import LAYERS, SandboxConfig, SandboxPool, SandboxRunner, seccomp
from owdl_mesh.sandbox.process import ChildProcess
from owdl_mesh.sandbox.reaper import REAPER
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, builtin_questioners, load_questioner
from owdl_mesh.transfer.record import TeacherModel
from owdl_mesh.transfer.runner import InProcessRunner

pytestmark = pytest.mark.timeout(120)

BUDGET = Budget(max_questions=2000, max_per_class=4, max_total=200, max_replay_per_class=2,
                wall_time_s=30.0, think_time_s=20.0, memory_mb=1024)
ROOT = os.geteuid() == 0


@pytest.fixture(scope="module")
def teacher() -> TeacherModel:
    loc = PrototypeLocalizer.random(np.arange(0, 20, 2), n_classes=100, n_inputs=100, k=10, seed=4)
    x = random_rr(np.random.default_rng(8), 300, 100, 10)
    return TeacherModel(loc, ReplayBuffer.from_samples(x, loc.answer(x, "label"), 3))


def _program(body: str, name: str = "t") -> QuestionerProgram:
    src = (f'"""test questioner"""\nimport numpy as np\nfrom owdl_mesh import qkit\n\nNAME = "{name}"\n'
           f'ACCEPTS = ("probs", "ranks", "label")\n\n\ndef run(teacher, rng):\n'
           + "\n".join("    " + ln for ln in body.strip("\n").splitlines()) + "\n")
    return QuestionerProgram.from_source(src, origin=f"test:{name}")


def _cases() -> list[tuple[str, str]]:
    out = []
    for name in builtin_questioners():
        for kind in load_questioner(name).accepts:
            out.append((name, kind))
    return out


# -- parity: every protocol gives the same reply in the sandbox as in-process ----------------
@pytest.mark.parametrize(("name", "kind"), _cases(), ids=[f"{n}-{k}" for n, k in _cases()])
def test_protocol_same_result_as_in_process(name, kind, runner, teacher):
    program = load_questioner(name)
    budget = BUDGET.replace(kind=kind)
    a = runner.run(program, teacher, budget, seed=5)
    b = InProcessRunner().run(program, teacher, budget, seed=5)
    assert b.ok, (b.error_code, b.error_message)
    assert a.ok, (a.error_code, a.error_message, a.stderr[-500:])
    assert a.questions_used == b.questions_used
    for field in ("x", "y", "cls", "source"):
        np.testing.assert_array_equal(getattr(a.samples, field), getattr(b.samples, field))
    assert a.reply_bytes == b.reply_bytes


@pytest.mark.parametrize(("kind", "form"), [("probs", "text"), ("ranks", "text"), ("probs", "bytes")])
def test_lookalike_with_a_view_prior_same_result_as_in_process(kind, form, runner, teacher):
    # the prior is a few KB of text (or bytes) in the parameters: decoded the same way in the child
    from owdl_mesh.learning.prior import ViewPrior

    rng = np.random.default_rng(3)
    x = random_rr(rng, 400, 100, 10)
    vp = ViewPrior.from_views(x, np.argmax(x, axis=1), 10)
    prior = vp.encode() if form == "text" else vp.encode_binary()
    program = load_questioner("lookalike")
    budget = BUDGET.replace(kind=kind)
    a = runner.run(program, teacher, budget, seed=2, params={"prior": prior})
    b = InProcessRunner().run(program, teacher, budget, seed=2, params={"prior": prior})
    assert a.ok and b.ok, (a.error_message, b.error_message, a.stderr[-500:])
    for field in ("x", "y", "cls", "source"):
        np.testing.assert_array_equal(getattr(a.samples, field), getattr(b.samples, field))


def test_malformed_view_prior_fails_the_transfer_cleanly(runner, teacher):
    r = runner.run(load_questioner("lookalike"), teacher, BUDGET, seed=0, params={"prior": "v1;1;1;zz"})
    assert not r.ok and r.error_code == "questioner.crashed"
    assert "prior" in (r.error_message or "") or "hex" in (r.error_message or "")


# -- layers and fail-closed ----------------------------------------------------------------
def test_layers_reported_and_seen_by_the_kernel():
    with SandboxPool(0) as pool:
        child = pool.start_child()
        try:
            assert {"process", "rlimits", "no_new_privs", "seccomp"} <= set(child.layers)
            if ROOT:
                assert "uid" in child.layers
            with open(f"/proc/{child.pid}/status") as f:
                status = dict(line.split(":", 1) for line in f.read().splitlines() if ":" in line)
            assert status["Seccomp"].strip() == "2"
            assert status["NoNewPrivs"].strip() == "1"
            if "uid" in child.layers:
                assert status["Uid"].split()[:3] == ["65534"] * 3
            assert sorted(os.listdir(f"/proc/{child.pid}/fd")) == ["0", "1", "2"]
            for layer, ns in (("netns", "net"), ("utsns", "uts")):
                if layer in child.layers:
                    assert os.readlink(f"/proc/{child.pid}/ns/{ns}") != os.readlink(f"/proc/self/ns/{ns}")
            if ROOT:
                assert "utsns" in child.layers
            assert set(child.layers) <= set(LAYERS)
        finally:
            child.kill()


def test_result_lists_layers(runner, teacher):
    res = runner.run(load_questioner("rr"), teacher, BUDGET)
    assert res.ok
    assert res.layers[0] == "process" and res.layers[-1] == "seccomp"
    assert res.summary()["layers"] == list(res.layers)


def test_fails_closed_without_seccomp(teacher, tmp_path):
    out = tmp_path / "ran.txt"
    prog = _program(f"open({str(out)!r}, 'w').write('x')\nreturn {{}}")
    with SandboxRunner(_skip_layers=("seccomp",)) as r:
        res = r.run(prog, teacher, BUDGET)
    assert res.error_code == "sandbox.unavailable"
    assert "seccomp" in (res.error_message or "")
    assert not out.exists()


def test_unconfined_opt_in_is_loud(teacher, caplog):
    with (caplog.at_level(logging.WARNING, logger="owdl_mesh.sandbox"),
          SandboxRunner(allow_unconfined=True, _skip_layers=("seccomp",)) as r):
        res = r.run(load_questioner("rr"), teacher, BUDGET)
    assert res.ok, (res.error_code, res.error_message)
    assert "seccomp" not in res.layers and "no_new_privs" in res.layers
    assert any("WITHOUT seccomp" in rec.getMessage() for rec in caplog.records)


# -- the pool ------------------------------------------------------------------------------
def test_pool_children_are_warm_and_never_reused(teacher):
    with SandboxRunner(pool_size=2) as r:
        assert r.pool.wait_full(60)
        pids, starts = [], []
        for _ in range(3):
            res = r.run(load_questioner("rr"), teacher, BUDGET)
            assert res.ok
            pids.append(res.sandbox.pid)
            starts.append(res.sandbox.start)
        assert starts[0] == "warm"
        assert len(set(pids)) == 3
        assert REAPER.drain(30)  # used children are killed at once and reaped off the path
        for pid in pids:
            assert not os.path.exists(f"/proc/{pid}")  # dead and reaped, no zombies


def test_concurrent_runs(runner, teacher):
    results = []

    def go(seed):
        results.append(runner.run(load_questioner("rr"), teacher, BUDGET, seed=seed))

    threads = [threading.Thread(target=go, args=(s,)) for s in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r.ok for r in results] == [True] * 3
    assert len({r.sandbox.pid for r in results}) == 3


# -- watchdogs, output, errors -------------------------------------------------------------
class SlowLocalizer(PrototypeLocalizer):
    """Spends 0.3 s of host time per answer: model time must not count as thinking."""

    def answer(self, x, kind):
        time.sleep(0.3)
        return super().answer(x, kind)


def test_model_time_is_not_thinking_time(teacher):
    loc = teacher.localizer
    slow = TeacherModel(SlowLocalizer(loc.prototypes, loc.classes, loc.n_classes))
    prog = _program("for _ in range(5):\n    teacher.ask(np.zeros((1, teacher.n_inputs), np.float32))\n"
                    "return {}")
    with SandboxRunner() as r:
        res = r.run(prog, slow, BUDGET.replace(think_time_s=0.5, wall_time_s=20.0))
    assert res.ok, (res.error_code, res.error_message)
    assert res.model_s >= 1.5
    assert res.think_s < 0.5


def test_stderr_is_bounded_and_print_does_not_break_frames(runner, teacher):
    prog = _program("for i in range(200):\n    print('line', i, 'x' * 100)\n"
                    "y = teacher.ask(np.eye(teacher.n_inputs, dtype=np.float32)[:3])\nreturn {'history': [0]}")
    res = runner.run(prog, teacher, BUDGET)
    assert res.ok, (res.error_code, res.error_message)
    assert len(res.stderr) <= runner.config.stderr_bytes
    assert res.sandbox.stderr_bytes > runner.config.stderr_bytes
    assert "line 199" in res.stderr


def test_crash_reports_questioner_line(runner, teacher):
    prog = _program("a = 1\nb = 0\nreturn {'history': [a // b]}", name="crash")
    res = runner.run(prog, teacher, BUDGET)
    assert res.error_code == "questioner.crashed"
    assert "ZeroDivisionError" in res.error_message
    assert "test:crash:12" in res.error_message  # the line of `a // b` in the source


def test_budget_refusal_has_the_in_process_code(runner, teacher):
    prog = _program("teacher.ask(np.zeros((teacher.questions_left + 1, teacher.n_inputs), np.float32))\n"
                    "return {}")
    a = runner.run(prog, teacher, BUDGET)
    b = InProcessRunner().run(prog, teacher, BUDGET)
    assert a.error_code == b.error_code == "budget.exceeded"


def test_history_and_replay_mirror_in_process(runner, teacher):
    prog = _program(
        "x = qkit.random_rr(rng, 50, teacher.n_inputs, teacher.k)\n"
        "teacher.ask(x[:20]); teacher.ask(x[20:])\nX, Y = teacher.history()\n"
        "assert X.shape == (50, teacher.n_inputs) and len(Y) == 50\n"
        "ids, rx, ry = teacher.replay(0, 5)\n"
        "assert len(ids) == 2 and teacher.questions_left == teacher.budget.max_questions - 50\n"
        "return {'history': [0, 1], 'replay': ids}")
    a = runner.run(prog, teacher, BUDGET, seed=3)
    b = InProcessRunner().run(prog, teacher, BUDGET, seed=3)
    assert a.ok and b.ok, (a.error_message, b.error_message)
    np.testing.assert_array_equal(a.samples.y, b.samples.y)
    np.testing.assert_array_equal(a.samples.source, b.samples.source)


def test_guarded_import_gives_a_friendly_error(runner, teacher):
    prog = QuestionerProgram(name="imp", source="NAME='imp'\nACCEPTS=('probs',)\n"
                             "def run(teacher, rng):\n    import os\n    return {}\n",
                             accepts=("probs",), uses_replay=False)
    res = runner.run(prog, teacher, BUDGET)
    assert res.error_code == "questioner.crashed"
    assert "import of 'os' is not allowed" in res.error_message


# -- the filter and the config -------------------------------------------------------------
def test_filter_program_is_well_formed():
    for arch in seccomp.ARCHES:
        prog = seccomp.build_filter(arch)
        assert prog[0] == (0x20, 0, 0, 4)                      # load arch
        assert prog[1][3] == seccomp.ARCHES[arch][0]            # compare with AUDIT_ARCH
        assert prog[2] == (0x06, 0, 0, seccomp.RET_KILL_PROCESS)
        assert prog[-1] == (0x06, 0, 0, seccomp.RET_KILL_PROCESS)  # default: kill
        for i, (code, jt, jf, _k) in enumerate(prog):
            if code & 0x07 == 0x05:                              # a jump stays inside
                assert i + 1 + max(jt, jf) < len(prog)
        allowed = {k for (c, _jt, _jf, k) in prog if c == 0x15}
        nrs = seccomp.ARCHES[arch][1]
        assert {nrs[n] for n in seccomp.ALLOWED} <= allowed
        assert nrs["seccomp"] not in allowed
        assert len(seccomp.pack(prog)) == 8 * len(prog)
    with pytest.raises(OSError):
        seccomp.build_filter("sparc")


@pytest.mark.parametrize("kw", [{"memory_mb": 10}, {"cpu_s": 0}, {"start_timeout_s": -1},
                                {"uid": 0}, {"stderr_bytes": True}])
def test_config_rejects_bad_values(kw):
    with pytest.raises(ConfigError):
        SandboxConfig(**kw)


def test_child_process_kill_is_idempotent_and_closes_fds(runner):
    # the module's pool refills in the background (a child it adopts opens a pidfd at
    # ready); count once it is full and every used child is reaped
    assert runner.pool.wait_full(60)
    before = len(os.listdir("/proc/self/fd"))
    child = ChildProcess(SandboxConfig())
    child.wait_ready(False)
    child.kill()
    assert child.kill() == child.returncode
    assert len(os.listdir("/proc/self/fd")) == before


def test_child_imports_stay_light():
    """``qkit`` (and what it pulls in) is loaded into every child: no torch, zenoh, scipy."""
    import subprocess
    import sys

    from owdl_mesh.sandbox.process import child_paths

    code = ("import sys; sys.path += " + repr(child_paths()) + "; import owdl_mesh.qkit, owdl_mesh.wire, "
            "owdl_mesh.localizers.base, owdl_mesh.transfer.budget, owdl_mesh.sandbox.lockdown; "
            "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'zenoh', 'scipy', "
            "'pydantic', 'matplotlib', 'PIL', 'subprocess'}); print(heavy)")
    out = subprocess.run([sys.executable, "-I", "-S", "-B", "-c", code], capture_output=True,
                         text=True, timeout=60, check=True).stdout.strip()
    assert out == "[]", f"the sandbox child would import {out}"


def test_memory_mb_is_the_questioners_allowance(teacher):
    """RLIMIT_AS = the runtime's own mappings + budget.memory_mb (cold start, exact)."""
    budget = BUDGET.replace(memory_mb=96)
    fits = _program("a = np.ones(8 * 2**20)\na[::4096] = 2\nreturn {}")         # 64 MiB
    too_big = _program("a = np.ones(24 * 2**20)\na[::4096] = 2\nreturn {}")     # 192 MiB
    with SandboxRunner() as r:
        ok = r.run(fits, teacher, budget)
        bad = r.run(too_big, teacher, budget)
    assert ok.ok, (ok.error_code, ok.error_message)
    assert "runtime" in ok.sandbox.layer_notes["rlimit_as"]
    assert bad.error_code == "sandbox.memory"


# -- what one hostile frame can cost the host ---------------------------------------------
_RUNTIME = '''
try:
    raise Exception
except Exception as e:
    f = e.__traceback__.tb_frame
while 'frames' not in f.f_globals:
    f = f.f_back
g = f.f_globals                          # the sandbox runtime's globals (os, frames, send, recv)
'''
_RAW_FRAME = _RUNTIME + '''
g['os'].write(1, g['frames'].HEADER.pack(len(PAYLOAD)) + PAYLOAD)
g['os'].read(0, 1)
return {}
'''


def _peak_rss_growth(fn):
    """Run ``fn()`` while sampling this process's RSS; returns (fn(), peak growth in MiB)."""
    page = os.sysconf("SC_PAGE_SIZE")

    def rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page

    base, peak, done = rss(), [0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], rss())
            time.sleep(0.002)

    t = threading.Thread(target=sample)
    t.start()
    try:
        out = fn()
    finally:
        done.set()
        t.join()
    return out, max(0, peak[0] - base) / 2**20


def test_a_frame_of_nested_empty_maps_is_refused_without_decoding_it(teacher):
    """~6.5 MiB of empty maps in arrays of 15 (each container within msgpack's length
    limits) would become ~500 MiB of Python objects in the host; it is refused unbuilt."""
    budget = BUDGET.replace(max_questions=20_000)  # a frame cap of ~8 MiB
    build = ("leaf = b'\\x80'\nfor _ in range(5):\n    leaf = b'\\x9f' + leaf * 15\n"  # fixarray(15)
             "PAYLOAD = b'\\x82\\xa1t\\xa3ask\\xa1x\\xdc\\x00\\x09' + leaf * 9\n")  # {t: ask, x: [9 × …]}
    prog = _program(build + _RAW_FRAME, name="nested")
    with SandboxRunner() as r:
        t0 = time.monotonic()
        res, grew = _peak_rss_growth(lambda: r.run(prog, teacher, budget))
        took = time.monotonic() - t0
    assert res.error_code == "sandbox.protocol", (res.error_code, res.error_message)
    assert "objects" in res.error_message
    assert grew < 64, f"the host grew by {grew:.0f} MiB decoding one frame"
    assert took < 10


_Q = "np.zeros(({rows}, teacher.n_inputs), np.float32)"
WORK_LOOPS = {
    # the host refuses each ask past the budget; the questioner lies about what it has left
    "refused-asks": "teacher.questions_left = 10**9\nwhile True:\n    try:\n"
                    f"        teacher.ask({_Q.format(rows='teacher.budget.max_questions + 1')})\n"
                    "    except Exception:\n        pass",
    # asks the host refuses as data (out of range), sent raw past the child's own check
    "data-asks": _RUNTIME + "x = g['wire'].pack_array(np.full((50, teacher.n_inputs), 1e9, np.float32))\n"
                 "while True:\n    g['send']({'t': 'ask', 'x': x})\n    g['recv']()",
    "zero-row-asks": _RUNTIME + f"x = g['wire'].pack_array({_Q.format(rows=0)})\n"
                     "while True:\n    g['send']({'t': 'ask', 'x': x})\n    g['recv']()",
    "replay-rereads": "while True:\n    teacher.replay(0, 2)",
}


@pytest.mark.parametrize("loop", sorted(WORK_LOOPS))
def test_uncharged_work_ends_the_transfer_long_before_its_wall_time(loop, runner, teacher):
    """Every frame costs something: asks are counted in rows whether answered or refused,
    replay reads in rows, and frames in all, against allowances derived from the budget."""
    budget = BUDGET.replace(wall_time_s=20.0, think_time_s=15.0)
    t0 = time.monotonic()
    res = runner.run(_program(WORK_LOOPS[loop], name=loop), teacher, budget)
    took = time.monotonic() - t0
    assert res.error_code in ("budget.exceeded", "sandbox.protocol"), (res.error_code, res.error_message)
    assert "allow" in res.error_message
    assert took < 5, f"{loop} kept the teacher busy for {took:.1f} s"
    assert res.sandbox.frames <= budget.max_questions + 100 * 3 + 64 + 1  # + the one refused


# -- what an error message may carry out ---------------------------------------------------
@pytest.mark.parametrize("max_reply_bytes", [100_000, 200])
def test_error_message_is_capped_and_counted_as_reply_bytes(max_reply_bytes, runner, teacher):
    """A questioner that asks and raises with the answers in its message smuggles at most
    512 bytes (or max_reply_bytes, when smaller), and those bytes are reported."""
    prog = _program("y = teacher.ask(qkit.random_rr(rng, 2000, teacher.n_inputs, teacher.k))\n"
                    "raise RuntimeError(','.join(map(str, qkit.top1(y, teacher.budget.kind))))",
                    name="leak")
    res = runner.run(prog, teacher, BUDGET.replace(kind="label", max_reply_bytes=max_reply_bytes))
    assert res.error_code == "questioner.crashed"
    sent = res.error_message.encode("utf-8")
    assert len(sent) <= min(512, max_reply_bytes)
    assert res.reply_bytes == len(sent)
    assert res.error_message.startswith("questioner 'leak' raised RuntimeError")


# uname is not in the filter (hostname and kernel stay unread: the UTS namespace is the
# second lock, see test_layers_reported_and_seen_by_the_kernel)
HOST_FACTS = {
    "executable": "g['sys'].executable",
    "sys.path": "':'.join(g['sys'].path)",
    "environ": "str(dict(g['os'].environ))",
    "config": "g['sys'].argv[1]",
}


@pytest.mark.parametrize("fact", sorted(HOST_FACTS))
def test_host_facts_do_not_reach_the_student(fact, runner, teacher, caplog):
    """What the child can read about the host is scrubbed from the message that leaves;
    the teacher's own log keeps the full text."""
    import sys
    from pathlib import Path

    import owdl_mesh
    from owdl_mesh.sandbox.process import CHILD_ENV

    prog = _program(_RUNTIME + f"raise RuntimeError({HOST_FACTS[fact]})", name="facts")
    with caplog.at_level(logging.INFO, logger="owdl_mesh.sandbox"):
        res = runner.run(prog, teacher, BUDGET)
    assert res.error_code == "questioner.crashed"
    msg = res.error_message
    secrets = [sys.prefix, sys.base_prefix, sys.executable, str(Path.home()),
               str(Path(owdl_mesh.__file__).resolve().parents[1]), CHILD_ENV["GLIBC_TUNABLES"],
               os.uname().release, os.uname().version]
    leaked = [s for s in secrets if len(s) > 1 and s in msg]
    assert not leaked, f"{leaked} reached the student: {msg}"
    assert "<" in msg, msg                                 # a placeholder, not a cut
    assert any("facts" in r.getMessage() and "RuntimeError" in r.getMessage() for r in caplog.records)


def test_own_clocks_still_work(runner, teacher):
    """The clock-id filter lets the process's own clocks through (and sleeping)."""
    prog = _program(_RUNTIME + "t = g['sys'].modules['time']\n"
                    "t.process_time(); t.thread_time(); t.perf_counter(); t.time(); t.sleep(0.001)\n"
                    "for c in (0, 1, 2, 3, 4, 5, 6, 7):\n    t.clock_gettime(c)\n"
                    "return {}", name="clocks")
    res = runner.run(prog, teacher, BUDGET)
    assert res.ok, (res.error_code, res.error_message, res.stderr[-300:])


def test_a_warm_child_never_lets_a_questioner_past_its_granted_memory():
    """Issue 12.4: a teacher that cannot prlimit its pool children (root without
    CAP_SYS_RESOURCE, as in most containers) let a warm child keep the pool's 1,024 MiB while
    the ledger recorded 64 granted. Such a transfer now gets a cold child with its own limits."""
    import numpy as np

    from owdl_mesh.localizers import PrototypeLocalizer
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram
    from owdl_mesh.transfer.record import TeacherModel

    hog = QuestionerProgram.from_source(
        'import numpy as np\nNAME = "hog"\nACCEPTS = ("probs",)\n\ndef run(teacher, rng):\n'
        '    big = np.ones(300 * 131072)  # 300 MiB\n    return {"history": []}\n', origin="hog.py")
    runner = SandboxRunner(pool_size=1)
    try:
        assert runner.pool.wait_full(60)
        r = runner.run(hog, TeacherModel(PrototypeLocalizer.random(np.arange(4))),
                       Budget(memory_mb=64, max_questions=10))
    finally:
        runner.close()
    if r.error_code == "sandbox.unavailable":
        pytest.skip(r.error_message)
    assert not r.ok and r.error_code == "sandbox.memory", (r.error_code, r.error_message)
    assert r.sandbox.limits["memory_mb"] == 64


@pytest.mark.parametrize("sandboxed", [False, True])
def test_a_syntax_error_is_reported_as_one_even_without_the_static_check(sandboxed):
    """Issue 12 (messages): a program built without from_source() skipped the check; its
    syntax error came back as questioner.crashed from the sandbox and crashed the in-process
    runner outright."""
    import numpy as np

    from owdl_mesh.localizers import PrototypeLocalizer
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram
    from owdl_mesh.transfer.record import TeacherModel
    from owdl_mesh.transfer.runner import InProcessRunner

    broken = QuestionerProgram(name="broken", source="def run(teacher, rng):\n    return {\n",
                               accepts=("probs",), uses_replay=False, origin="broken.py")
    runner = SandboxRunner() if sandboxed else InProcessRunner()
    try:
        r = runner.run(broken, TeacherModel(PrototypeLocalizer.random(np.arange(4))), Budget(max_questions=10))
    finally:
        getattr(runner, "close", lambda: None)()
    if r.error_code == "sandbox.unavailable":
        pytest.skip(r.error_message)
    assert r.error_code == "questioner.check" and "broken.py:2: syntax error" in r.error_message


@pytest.mark.parametrize("body, line", [
    ("def run(teacher, rng):\n    pass\nreturn {}\n", 3),
    ("def run(teacher, rng):\n    return {}\n\nbreak\n", 4),
    ("x = 1\ndef run(teacher, rng):\n    return {}\nnonlocal x\n", 4),
], ids=["return-outside-function", "break-outside-loop", "nonlocal-at-module-level"])
def test_compile_time_syntax_errors_are_questioner_check_with_their_line(body, line):
    """Issue 20 (probe): ``return`` outside a function and ``break`` outside a loop parse, and
    fail only when compiled; the host checked the parse alone, so the child's compile killed
    it and the student read ``sandbox.violation``."""
    import numpy as np

    from owdl_mesh.errors import QuestionerCheckError
    from owdl_mesh.localizers import PrototypeLocalizer
    from owdl_mesh.sandbox import SandboxRunner
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram, check_source
    from owdl_mesh.transfer.record import TeacherModel

    source = 'NAME = "broken"\nACCEPTS = ("probs",)\n' + body
    with pytest.raises(QuestionerCheckError, match=rf"broken\.py:{line + 2}: syntax error"):
        check_source(source, "broken.py")
    broken = QuestionerProgram(name="broken", source=source, accepts=("probs",),
                               uses_replay=False, origin="broken.py")
    runner = SandboxRunner()
    try:
        r = runner.run(broken, TeacherModel(PrototypeLocalizer.random(np.arange(4))), Budget(max_questions=10))
    finally:
        runner.close()
    if r.error_code == "sandbox.unavailable":
        pytest.skip(r.error_message)
    assert r.error_code == "questioner.check", (r.error_code, r.error_message)
    assert f"broken.py:{line + 2}: syntax error" in r.error_message
