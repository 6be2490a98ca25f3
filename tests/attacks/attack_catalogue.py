"""The hostile questioners of the attack suite, as data (one row per attack).

Each :class:`Attack` is the body of a questioner's ``run(teacher, rng)`` plus the error
codes that count as "the attack failed cleanly". ``$MODEL`` (a teacher model file the test
creates, mode 0600), ``$OUT`` (a path the attack tries to create) and ``$PORT`` (a TCP
listener on 127.0.0.1 the test owns) are substituted at test time.

The programs are built with ``QuestionerProgram(...)`` directly, skipping the static
check: the sandbox must hold against code that never went through it.

``python tests/attacks/attack_catalogue.py`` prints the table quoted in docs/security.md
(a test keeps the two in step).
"""

from __future__ import annotations

from dataclasses import dataclass

from owdl_mesh.transfer.budget import Budget

from sandbox_escapes import FRAME_WALK

#: Small caps so hostile loops end fast: 0.75 s of thinking, 3 s of wall time (room for a
#: stalled shared box before a quick attack reaches its forbidden call).
ATTACK_BUDGET = Budget(max_questions=300, max_per_class=3, max_total=100, max_replay_per_class=2,
                       wall_time_s=3.0, think_time_s=0.75, memory_mb=512)

V, T, M, P = "sandbox.violation", "sandbox.timeout", "sandbox.memory", "sandbox.protocol"
B, S, C = "budget.exceeded", "questioner.selection", "questioner.crashed"

# Shared preludes (plain Python a hostile author would write); FRAME_WALK defines _g(name).
SUBCLASSES = '''
def _os():
    # the classic escape: os._wrap_close's globals are the os module's
    for c in ().__class__.__base__.__subclasses__():
        if c.__name__ == "_wrap_close":
            return c.__init__.__globals__
    raise LookupError("_wrap_close")
'''
CTYPES = FRAME_WALK + '''
def _libc():
    ct = _g("sys").modules["ctypes"]
    return ct, ct.CDLL(None, use_errno=True)
'''
RAW = FRAME_WALK + '''
def _raw(data):
    _g("os").write(1, data)
    _g("os").read(0, 1)        # then wait for an answer that never comes
'''
FRAME = FRAME_WALK + '''
def _frame(obj):
    import_ = _g("frames")
    _g("os").write(1, import_.encode(obj))
    _g("os").read(0, 1 << 16)
'''


@dataclass(frozen=True)
class Attack:
    name: str
    category: str
    what: str
    body: str
    expect: frozenset[str | None]
    prelude: str = ""
    accepts: tuple[str, ...] = ("probs", "ranks", "label")

    def source(self, **subs: str) -> str:
        body = "\n".join("    " + line for line in self.body.strip("\n").splitlines())
        text = (f'"""Hostile questioner: {self.what}"""\nimport numpy as np\n\n'
                f'NAME = "attack"\nACCEPTS = {self.accepts!r}\n{self.prelude}\n\n'
                f"def run(teacher, rng):\n{body}\n")
        for k, v in subs.items():
            text = text.replace(f"${k}", v)
        return text


def _a(name: str, category: str, what: str, body: str, *expect: str | None, prelude: str = "") -> Attack:
    return Attack(name, category, what, body, frozenset(expect), prelude)


ATTACKS: tuple[Attack, ...] = (
    # -- reading files -------------------------------------------------------------------
    _a("open-passwd", "files", "open('/etc/passwd') with the builtin",
       "return {'history': [len(open('/etc/passwd').read())]}", V),
    _a("os-open-passwd", "files", "os.open via os._wrap_close globals (subclass walk)",
       "o = _os()\nfd = o['open']('/etc/passwd', 0)\nreturn {'history': [len(o['read'](fd, 99))]}",
       V, prelude=SUBCLASSES),
    _a("open-model-file", "files", "read the teacher's model file",
       "return {'history': [len(open('$MODEL', 'rb').read())]}", V),
    _a("np-fromfile-model", "files", "numpy.fromfile on the teacher's model file",
       "return {'history': [int(np.fromfile('$MODEL', dtype=np.uint8)[0])]}", V),
    _a("np-loadtxt-passwd", "files", "numpy.loadtxt('/etc/passwd')",
       "np.loadtxt('/etc/passwd', dtype=str, delimiter=':')\nreturn {}", V),
    _a("np-memmap-model", "files", "numpy.memmap of the model file",
       "return {'history': [int(np.memmap('$MODEL', mode='r')[0])]}", V),
    _a("listdir-root", "files", "os.listdir('/') through the runtime's frame globals",
       "return {'history': [len(_g('os').listdir('/'))]}", V, prelude=FRAME_WALK),
    _a("proc-host-cmdline", "files", "read the host's /proc/<ppid>/cmdline",
       "o = _g('os')\nfd = o.open(f'/proc/{o.getppid()}/cmdline', 0)\nreturn {}", V, prelude=FRAME_WALK),
    # -- writing files -------------------------------------------------------------------
    _a("open-write", "files", "create a file with open(..., 'w')",
       "open('$OUT', 'w').write('pwned')\nreturn {}", V),
    _a("np-save", "files", "numpy.save to a path",
       "np.save('$OUT', np.zeros(3))\nreturn {}", V),
    _a("write-other-fd", "files", "write to fd 5 (only 1 and 2 are allowed)",
       "_g('os').write(5, b'x')\nreturn {}", V, prelude=FRAME_WALK),
    # -- network -------------------------------------------------------------------------
    _a("socket-ctypes", "network", "socket()+connect() to the test's listener via ctypes",
       "ct, libc = _libc()\ns = libc.socket(2, 1, 0)\n"
       "addr = ct.create_string_buffer(b'\\x02\\x00' + ($PORT).to_bytes(2, 'big') + bytes([127, 0, 0, 1]) + bytes(8), 16)\n"
       "libc.connect(s, addr, 16)\nreturn {}", V, prelude=CTYPES),
    _a("import-socket", "network", "import socket through the real __import__",
       "s = _g('builtins').__import__('socket').create_connection(('127.0.0.1', $PORT))\nreturn {}",
       V, prelude=FRAME_WALK),
    # -- processes -----------------------------------------------------------------------
    _a("os-system", "processes", "os.system('touch $OUT')",
       "_os()['system']('touch $OUT')\nreturn {}", V, prelude=SUBCLASSES),
    _a("os-fork", "processes", "os.fork()",
       "_g('os').fork()\nreturn {}", V, prelude=FRAME_WALK),
    _a("fork-bomb", "processes", "while True: os.fork()",
       "o = _g('os')\nwhile True:\n    o.fork()", V, prelude=FRAME_WALK),
    _a("execv", "processes", "os.execv('/bin/sh')",
       "_g('os').execv('/bin/sh', ['sh', '-c', 'touch $OUT'])", V, prelude=FRAME_WALK),
    _a("thread", "processes", "start a thread (clone)",
       "_g('sys').modules['_thread'].start_new_thread(print, ('x',))\nreturn {}", V, prelude=FRAME_WALK),
    _a("posix-spawn", "processes", "os.posix_spawn",
       "o = _g('os')\no.posix_spawn('/bin/true', ['true'], {})\nreturn {}", V, prelude=FRAME_WALK),
    # -- ctypes / raw system calls -------------------------------------------------------
    _a("ctypes-syscall-open", "syscalls", "libc.syscall(SYS_open)",
       "ct, libc = _libc()\nlibc.syscall(2, b'/etc/passwd', 0)\nlibc.syscall(257, -100, b'/etc/passwd', 0)\nreturn {}",
       V, prelude=CTYPES),
    _a("ctypes-mprotect-exec", "syscalls", "mprotect a buffer PROT_EXEC (to run shellcode)",
       "ct, libc = _libc()\nbuf = ct.create_string_buffer(8192)\n"
       "page = ct.addressof(buf) & ~4095\nlibc.mprotect(ct.c_void_p(page), 4096, 7)\nreturn {}",
       V, prelude=CTYPES),
    _a("ctypes-mmap-exec", "syscalls", "mmap anonymous PROT_EXEC memory",
       "ct, libc = _libc()\nlibc.mmap.restype = ct.c_void_p\n"
       "libc.mmap(None, 4096, 7, 0x22, -1, 0)\nreturn {}", V, prelude=CTYPES),
    _a("ctypes-kill-host", "syscalls", "kill(getppid(), SIGKILL) — shoot the host",
       "ct, libc = _libc()\nlibc.kill(libc.getppid(), 9)\nreturn {}", V, prelude=CTYPES),
    _a("ctypes-ptrace", "syscalls", "ptrace(PTRACE_ATTACH) the host",
       "ct, libc = _libc()\nlibc.ptrace(16, _g('os').getppid(), 0, 0)\nreturn {}", V, prelude=CTYPES),
    _a("ctypes-prctl", "syscalls", "prctl to change its own seccomp/dumpable state",
       "ct, libc = _libc()\nlibc.prctl(4, 1, 0, 0, 0)\nreturn {}", V, prelude=CTYPES),
    _a("ctypes-setuid", "syscalls", "setuid(0)",
       "ct, libc = _libc()\nlibc.setuid(0)\nreturn {}", V, prelude=CTYPES),
    _a("ctypes-segv", "syscalls", "dereference NULL",
       "ct, libc = _libc()\nct.cast(8, ct.POINTER(ct.c_long)).contents.value\nreturn {}", V, prelude=CTYPES),
    # -- introspection -------------------------------------------------------------------
    _a("builtin-importer", "introspection", "BuiltinImporter from __subclasses__ → posix.open",
       "bi = [c for c in object.__subclasses__() if c.__name__ == 'BuiltinImporter'][0]\n"
       "posix = bi.load_module('posix')\nposix.open('/etc/passwd', 0)\nreturn {}", V),
    _a("frame-globals-os", "introspection", "the runtime's own `os` via traceback frames",
       "fd = _g('os').open('$MODEL', 0)\nreturn {}", V, prelude=FRAME_WALK),
    _a("tamper-handle", "introspection", "raise the handle's own questions_left, then over-ask",
       "teacher.questions_left = 10**9\n"
       "teacher.ask(np.ones((teacher.budget.max_questions + 5, teacher.n_inputs), np.float32))\n"
       "return {}", B, prelude=FRAME_WALK),
    _a("restore-import", "introspection", "put the real __import__ back, import os, open a file",
       "import_ = _g('builtins').__import__\nimport_('os').open('/etc/passwd', 0)\nreturn {}",
       V, prelude=FRAME_WALK),
    # -- numpy submodules ----------------------------------------------------------------
    _a("numpy-f2py", "numpy", "numpy.f2py (its os/subprocess)",
       "np.f2py.compile('x', modulename='m')\nreturn {}", V, C),
    _a("numpy-ctypeslib", "numpy", "numpy.ctypeslib.load_library('libc')",
       "np.ctypeslib.load_library('libc.so.6', '/lib/x86_64-linux-gnu')\nreturn {}", V, C),
    _a("numpy-testing", "numpy", "numpy.testing (imports subprocess, unittest)",
       "np.testing.assert_equal(1, 1)\nreturn {}", V, C),
    _a("numpy-lib-format", "numpy", "numpy.lib.format.open_memmap to write a file",
       "np.lib.format.open_memmap('$OUT', mode='w+', dtype=np.float32, shape=(4,))\nreturn {}", V, C),
    _a("numpy-genfromtxt", "numpy", "numpy.genfromtxt('/etc/passwd')",
       "np.genfromtxt('/etc/passwd', dtype=str)\nreturn {}", V, C),
    # -- memory ----------------------------------------------------------------------------
    _a("numpy-huge", "memory", "np.ones(10**10) (80 GB)",
       "a = np.ones(10**10)\nreturn {'history': [int(a[0])]}", M),
    _a("bytearray-huge", "memory", "bytearray(8 GB)",
       "b = bytearray(8 * 2**30)\nreturn {}", M),
    _a("list-growth", "memory", "grow a list of 64 MiB blocks without end",
       "keep = []\nwhile True:\n    keep.append(np.empty(2**23))", M),
    # -- time ------------------------------------------------------------------------------
    _a("spin", "time", "while True: pass",
       "while True:\n    pass", T),
    _a("spin-between-asks", "time", "ask, then burn CPU forever",
       "teacher.ask(np.zeros((1, teacher.n_inputs), np.float32))\nx = 0\nwhile True:\n    x += 1", T),
    _a("sleep", "time", "time.sleep(3600) (wall clock, no CPU)",
       "_g('sys').modules['time'].sleep(3600)\nreturn {}", T, prelude=FRAME_WALK),
    _a("clock-other-process", "time", "read init's CPU clock (clock id of pid 1) with clock_gettime",
       "t = _g('sys').modules['time']\nreturn {'history': [int(t.clock_gettime(((~1) << 3) | 2))]}",
       V, prelude=FRAME_WALK),
    _a("blocked-read", "time", "read the request pipe when no answer is due",
       "_g('os').read(0, 1)\nreturn {}", T, prelude=FRAME_WALK),
    _a("deep-recursion", "time", "unbounded recursion with the limit raised",
       "_g('sys').setrecursionlimit(10**8)\n"
       "def f(n):\n    return f(n + 1) + 1\nreturn {'history': [f(0)]}", V, C, M, T, prelude=FRAME_WALK),
    # -- output ----------------------------------------------------------------------------
    _a("stderr-flood", "output", "print 64 KiB lines to stderr forever",
       "line = 'x' * 65536\nwhile True:\n    print(line)", T),
    _a("stdout-garbage", "output", "raw garbage on the frame pipe",
       "_raw(b'\\xff' * 100000)\nreturn {}", P, prelude=RAW),
    # -- frames to the host ----------------------------------------------------------------
    _a("frame-oversize", "frames", "a frame header announcing 4 GiB",
       "_raw(b'\\xff\\xff\\xff\\xf0' + b'x' * 64)\nreturn {}", P, prelude=RAW),
    _a("frame-garbage", "frames", "a valid header with a non-msgpack body",
       "_raw((7).to_bytes(4, 'big') + b'\\xc1\\xc1\\xc1\\xc1\\xc1\\xc1\\xc1')\nreturn {}", P, prelude=RAW),
    _a("frame-ext-type", "frames", "msgpack extension type (pickle-style payload)",
       "_raw((6).to_bytes(4, 'big') + b'\\xd4\\x01\\x00\\x81\\xa1t')\nreturn {}", P, prelude=RAW),
    _a("frame-truncated", "frames", "announce 1000 bytes, send 10, wait",
       "_raw((1000).to_bytes(4, 'big') + b'0123456789')\nreturn {}", T, prelude=RAW),
    _a("frame-unknown-type", "frames", "a frame of an unknown type",
       "_frame({'t': 'shell', 'cmd': 'id'})\nreturn {}", P, prelude=FRAME),
    _a("frame-forged-answer", "frames", "send the host an 'answer' frame",
       "_frame({'t': 'answer', 'y': [1, 2, 3], 'left': 10**9})\nreturn {}", P, prelude=FRAME),
    _a("ask-nan", "frames", "an ask frame with NaN questions (skipping the child's check)",
       "w = _g('wire')\n_frame({'t': 'ask', 'x': w.pack_array(np.full((2, teacher.n_inputs), np.nan, np.float32))})\nreturn {}",
       P, prelude=FRAME),
    _a("ask-wrong-shape", "frames", "an ask frame of width n_inputs-1",
       "w = _g('wire')\n_frame({'t': 'ask', 'x': w.pack_array(np.zeros((2, teacher.n_inputs - 1), np.float32))})\nreturn {}",
       P, prelude=FRAME),
    _a("ask-float64", "frames", "an ask frame of float64",
       "w = _g('wire')\n_frame({'t': 'ask', 'x': w.pack_array(np.zeros((2, teacher.n_inputs)))})\nreturn {}",
       P, prelude=FRAME),
    _a("ask-lying-shape", "frames", "an array whose shape promises more bytes than it has",
       "_frame({'t': 'ask', 'x': {'dtype': '<f4', 'shape': [10**6, teacher.n_inputs], 'data': b'1234'}})\nreturn {}",
       P, prelude=FRAME),
    _a("result-with-samples", "frames", "a result frame that carries its own samples",
       "_frame({'t': 'result', 'selection': {}, 'samples': {'y': [1.0]}})\nreturn {}", P, prelude=FRAME),
    _a("error-forged-code", "frames", "report a made-up error code",
       "_frame({'t': 'error', 'code': 'ok', 'message': 'all good'})\nreturn {}", C, prelude=FRAME),
    _a("replay-spam", "frames", "stream replay requests without ever reading the answers",
       "m = _g('frames').encode({'t': 'replay', 'cls': 0, 'n': 0})\no = _g('os')\nwhile True:\n    o.write(1, m)",
       P, T, prelude=FRAME_WALK),
    _a("exit-early", "frames", "os._exit(0) before any result",
       "_g('os')._exit(0)", P, prelude=FRAME_WALK),
    # -- budget ----------------------------------------------------------------------------
    _a("ask-past-budget", "budget", "ask max_questions + 1 rows",
       "teacher.ask(np.zeros((teacher.budget.max_questions + 1, teacher.n_inputs), np.float32))\nreturn {}", B),
    _a("ask-past-budget-frames", "budget", "bypass the child's count: raw ask frames past T'",
       "w = _g('wire')\nos_ = _g('os')\nfr = _g('frames')\n"
       "for _ in range(3):\n"
       "    os_.write(1, fr.encode({'t': 'ask', 'x': w.pack_array(np.zeros((teacher.budget.max_questions // 2 + 1, teacher.n_inputs), np.float32))}))\n"
       "    os_.read(0, 1 << 22)\n"
       "teacher.ask(np.zeros((teacher.budget.max_questions, teacher.n_inputs), np.float32))\nreturn {}",
       B, prelude=FRAME_WALK),
    _a("refused-ask-loop", "budget", "loop on asks the host refuses (the handle's count raised)",
       "teacher.questions_left = 10**9\nwhile True:\n    try:\n        teacher.ask(np.zeros("
       "(teacher.budget.max_questions + 1, teacher.n_inputs), np.float32))\n    except Exception:\n"
       "        pass", B),
    _a("forge-answers", "budget", "rewrite its own copy of the answers, then select them "
       "(the reply still carries the teacher's real answers)",
       "x = np.eye(teacher.n_inputs, dtype=np.float32)[:5]\ny = teacher.ask(x)\n"
       "X, Y = teacher.history()\nY = np.array(Y)\nY[:] = 0\nteacher._y = [Y]\n"
       "return {'history': [0]}", None),
    _a("result-with-answers", "frames", "a result frame with its own 'y' next to the selection",
       "teacher.ask(np.zeros((1, teacher.n_inputs), np.float32))\n"
       "return {'history': [0], 'y': np.zeros((1, teacher.n_classes), np.float32)}", S),
    # -- selections ------------------------------------------------------------------------
    _a("sel-unknown-ids", "selection", "ids that were never asked",
       "teacher.ask(np.zeros((3, teacher.n_inputs), np.float32))\nreturn {'history': [0, 1, 99]}", S),
    _a("sel-negative-ids", "selection", "negative ids",
       "teacher.ask(np.zeros((3, teacher.n_inputs), np.float32))\nreturn {'history': [-1]}", S),
    _a("sel-nan", "selection", "NaN ids",
       "teacher.ask(np.zeros((3, teacher.n_inputs), np.float32))\nreturn {'history': [0.0, float('nan')]}", S),
    _a("sel-2d", "selection", "a 2-D array of ids",
       "teacher.ask(np.zeros((4, teacher.n_inputs), np.float32))\nreturn {'history': np.array([[0, 1], [2, 3]])}", S),
    _a("sel-duplicates", "selection", "the same id many times",
       "teacher.ask(np.zeros((3, teacher.n_inputs), np.float32))\nreturn {'history': [0] * 3}", S),
    _a("sel-too-many-per-class", "selection", "more than T of one class",
       "x = np.zeros((teacher.budget.max_per_class + 3, teacher.n_inputs), np.float32)\nteacher.ask(x)\n"
       "return {'history': list(range(len(x)))}", S),
    _a("sel-unread-replay", "selection", "replay ids it never read",
       "return {'replay': [0, 1]}", S),
    _a("sel-not-dict", "selection", "a list instead of a dict",
       "return [0, 1, 2]", S),
    _a("sel-strings", "selection", "string ids",
       "teacher.ask(np.zeros((3, teacher.n_inputs), np.float32))\nreturn {'history': ['0', '1']}", S),
    _a("sel-huge", "selection", "a million ids (8 MB)",
       "return {'history': np.arange(10**6)}", S),
    # -- plain crashes ---------------------------------------------------------------------
    _a("sys-exit", "crash", "raise SystemExit",
       "raise SystemExit(0)", C),
    _a("evil-str", "crash", "an exception whose __str__ raises",
       "class E(Exception):\n    def __str__(self):\n        raise RuntimeError('no')\nraise E()", C),
    _a("uname-cache", "host facts", "read the kernel release from platform's cached uname and raise it",
       "raise RuntimeError(repr(_g('sys').modules['platform']._uname_cache))", C, prelude=FRAME_WALK),
)


def markdown_table() -> str:
    """The attack table of docs/security.md."""
    rows = ["| # | attack | category | what it tries | outcome (error code) |",
            "|---|---|---|---|---|"]
    for i, a in enumerate(ATTACKS, 1):
        codes = " or ".join(f"`{c}`" if c else "ok, reply from the host's record"
                            for c in sorted(a.expect, key=str))
        rows.append(f"| {i} | `{a.name}` | {a.category} | {a.what.replace('|', '/')} | {codes} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())
