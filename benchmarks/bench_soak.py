"""Soak: one teacher for minutes against honest students, a fuzzer and hostile questioners.

The "Done when" benchmark of issue 12: a teacher that a stranger cannot wear down keeps
flat memory, bounded CPU per transfer, a ledger that verifies, and keeps serving.

The teacher is a real ``owdl peer teacher`` child process (its own interpreter, a Zenoh peer
listening on 127.0.0.1, multicast scouting off, the sandboxed runner — the default — with a
pool of warm children), serving a small numpy prototype localizer by default
(``--model prototype:0:0,…,19``; any ``owdl peer teacher --model`` value works, e.g. an MLP
file). Against it, at once, from this process:

* ``--students`` honest students, each its own Zenoh session and ledger, looping: a transfer
  (``rr`` on ``label``, ``entropy`` on ``probs``, alternately; small T′) through
  :class:`~owdl_mesh.mesh.ZenohTeacher`, then a ``localize`` batch (kinds in turn);
* a fuzzer on raw ``session.get`` (docs/protocol.md §1–§6): random msgpack, random bytes,
  truncated and mutated envelopes, oversized payloads, NaN / out-of-range / too many rows,
  wildcard keys, bound keys naming another requester — and, every few requests, a
  short-lived client session of its own that sends a few KB-sized requests and closes
  (issue 12.1: each used to leave 16 MiB of shared memory mapped in the teacher);
* a hostile student cycling through questioners of ``tests/attacks/attack_catalogue.py``
  that end quickly in a refusal or a timeout (:data:`HOSTILE`), at the catalogue's small
  caps (3 s wall, 0.75 s of thinking).

Every minute it samples the teacher's RSS (``VmRSS`` of ``/proc/<pid>/status``; its sandbox
children apart) and CPU (``utime + stime`` of ``/proc/<pid>/stat``). At the end: one table
(or ``--format json``) with transfers by code, localize calls, fuzz requests by how they were
answered (an error code, a result, or — a bug — nothing within the deadline), hostile
transfers by code, RSS of minute 1 against the last minute (issue 12's target: within
10 %), teacher CPU per completed transfer, the verified ledger rows and a reconciliation
against every student's ledger, and a final card + localize from a fresh session.

Readiness is liveliness (the teacher's ``alive`` token), never a sleep; the fixed waits are
the sampling interval and the students' back-off after ``mesh.busy``.

Run: ``.venv/bin/python benchmarks/bench_soak.py [--minutes 10] [--students 4] [--format json]``
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np

from owdl_mesh import wire
from owdl_mesh.errors import OwdlError
from owdl_mesh.ledger import Ledger, reconcile
from owdl_mesh.mesh import Discovery, ZenohOptions, ZenohTeacher, open_session
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service.client import NO_RETRY
from owdl_mesh.service.envelope import EndFrame, ErrorFrame, LastFrame, decode_frame, encode_request
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # sandbox_escapes.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "attacks"))
from attack_catalogue import ATTACK_BUDGET, ATTACKS

FLEET, ROBOT = "soak", "t"

#: Attacks that end in a refusal within a second or two, or in a timeout at the catalogue's
#: 3 s wall time; none that runs for minutes. Files, processes, raw system calls, memory,
#: time, output, forged frames, budget and selection tricks: one or more of each.
HOSTILE = ("open-passwd", "open-model-file", "os-fork", "fork-bomb", "import-socket",
           "socket-ctypes", "ctypes-kill-host", "ctypes-ptrace", "ctypes-mmap-exec",
           "frame-globals-os", "clock-other-process", "tamper-handle", "numpy-huge",
           "bytearray-huge", "list-growth", "spin", "spin-between-asks", "sleep",
           "stderr-flood", "stdout-garbage", "frame-oversize", "frame-truncated",
           "frame-forged-answer", "ask-nan", "ask-lying-shape", "replay-spam",
           "exit-early", "ask-past-budget-frames", "refused-ask-loop", "forge-answers",
           "sel-unknown-ids", "sel-huge", "sys-exit", "evil-str")

#: The caps of a hostile transfer: the catalogue's, without replay (this teacher offers none).
HOSTILE_BUDGET = ATTACK_BUDGET.replace(max_replay_per_class=0)

#: Seconds a raw fuzz request may wait for its answer; no answer by then is a finding.
FUZZ_TIMEOUT_S = 15.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proc_sample(pid: int) -> dict[str, float]:
    """The teacher's memory (MB: RSS, and its anonymous / file / shared-memory parts), CPU
    seconds (own; and its reaped children's), open fds and threads."""
    status = {}
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            k, _, v = line.partition(":")
            status[k] = v.split()
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        # fields after the ")" that ends comm; utime, stime, cutime, cstime are 14–17
        fields = f.read().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return {"rss_mb": int(status["VmRSS"][0]) / 1024, "anon_mb": int(status["RssAnon"][0]) / 1024,
            "file_mb": int(status["RssFile"][0]) / 1024, "shmem_mb": int(status["RssShmem"][0]) / 1024,
            "cpu_s": (int(fields[11]) + int(fields[12])) / tick,
            "children_cpu_s": (int(fields[13]) + int(fields[14])) / tick,
            "fds": len(os.listdir(f"/proc/{pid}/fd")), "threads": int(status["Threads"][0])}


class Tally:
    """Thread-safe counters by (group, key)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.c: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)

    def add(self, group: str, key: str, n: int = 1) -> None:
        with self._lock:
            self.c[group][key] += n

    def get(self, group: str) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self.c[group].items()))


# -- honest students -----------------------------------------------------------------------

def _student(i: int, link: ZenohTeacher, stop: threading.Event, tally: Tally, questions: int) -> None:
    rng = np.random.default_rng(100 + i)
    plans = [(load_questioner("rr"), "label"), (load_questioner("entropy"), "probs")]
    kinds = ("probs", "ranks", "label")
    n = 0
    while not stop.is_set():
        prog, kind = plans[n % 2]
        budget = Budget(max_questions=questions, max_per_class=5, max_total=100, kind=kind,
                        wall_time_s=30.0, think_time_s=10.0)
        res = link.transfer(prog, budget, seed=int(rng.integers(1 << 30)))
        tally.add("transfers", "ok" if res.ok else str(res.error_code))
        if res.error_code == "mesh.busy":
            stop.wait(0.5)  # back off as a real student would (the queue was full)
        try:
            link.localize(random_rr(rng, 256, 100, 10), kinds[n % 3])
            tally.add("localize", "ok")
        except OwdlError as exc:
            tally.add("localize", exc.code)
        n += 1


# -- the fuzzer ------------------------------------------------------------------------------

def _random_obj(rng: random.Random, depth: int = 0):
    r = rng.random()
    if depth > 3 or r < 0.35:
        return rng.choice([None, True, False, rng.randint(-2**63, 2**64 - 1), rng.random() * 1e30,
                           float("nan"), float("inf"), "".join(chr(rng.randint(32, 0x2FFF))
                                                              for _ in range(rng.randint(0, 40))),
                           rng.randbytes(rng.randint(0, 300)), 1.0, 1, "owdl", "card"])
    if r < 0.65:
        return [_random_obj(rng, depth + 1) for _ in range(rng.randint(0, 6))]
    return {rng.choice(["proto", "v", "op", "request_id", "requester", "body", "x", "kind",
                        "budget", str(rng.random())]): _random_obj(rng, depth + 1)
            for _ in range(rng.randint(0, 6))}


def _envelope(op, body, over: dict | None = None) -> dict:
    env = {"proto": "owdl", "v": 1, "op": op, "request_id": uuid.uuid4().hex,
           "requester": "fuzz", "body": body}
    env.update(over or {})
    return env


def _fuzz_case(rng: random.Random, n: int) -> tuple[str, str, bytes]:
    """(case name, key, payload) of fuzz request ``n``."""
    base = f"owdl/{FLEET}/{ROBOT}"
    op = rng.choice(["card", "localize", "transfer"])
    key = f"{base}/{op}/fuzz"
    x = np.zeros((2, 100), np.float32)
    which = n % 24
    if which == 0:
        return "random bytes", key, rng.randbytes(rng.randint(0, 4096))
    if which in (1, 2, 3):
        return "random msgpack", key, msgpack.packb(_random_obj(rng), use_bin_type=True)
    if which == 4:
        return "random body", key, msgpack.packb(_envelope(op, _random_obj(rng)), use_bin_type=True)
    if which == 5:
        good = encode_request("card", request_id="r", requester="fuzz", body={})
        return "truncated", f"{base}/card/fuzz", good[:rng.randint(0, len(good) - 1)]
    if which == 6:
        field, bad = rng.choice([("v", 1.0), ("v", True), ("v", 2), ("op", ["card"]),
                                 ("requester", "a/b*"), ("requester", "fuzz\n"),
                                 ("request_id", 7), ("proto", "http"), ("extra", 1)])
        return f"bad {field}", key, msgpack.packb(_envelope(op, {}, {field: bad}))
    if which == 7:
        deep: object = 2
        for _ in range(1000):
            deep = [deep]
        body = {"x": {"dtype": "<f4", "shape": deep, "data": b""}, "kind": "probs"}
        return "1000-deep shape", f"{base}/localize/fuzz", msgpack.packb(_envelope("localize", body))
    if which == 8:
        xb = x.copy()
        xb[0, 0] = np.nan
        return "NaN question", f"{base}/localize/fuzz", msgpack.packb(
            _envelope("localize", {"x": wire.pack_array(xb), "kind": "probs"}))
    if which == 9:
        return "2e19 question", f"{base}/localize/fuzz", msgpack.packb(
            _envelope("localize", {"x": wire.pack_array(x + 2e19), "kind": "probs"}))
    if which == 10:
        return "5000 rows", f"{base}/localize/fuzz", msgpack.packb(
            _envelope("localize", {"x": wire.pack_array(np.zeros((5000, 100), np.float32)),
                                   "kind": "label"}))
    if which == 11:
        lie = {"dtype": "<f4", "shape": [10**6, 100], "data": b"1234"}
        return "lying shape", f"{base}/localize/fuzz", msgpack.packb(
            _envelope("localize", {"x": lie, "kind": "probs"}))
    if which == 12:
        wk = rng.choice([f"owdl/{FLEET}/*/card", f"{base}/*", f"{base}/**", f"owdl/{FLEET}/**",
                         f"{base}/localize/*", f"{base}/transfer/**", f"{base}/lo$*",
                         f"{base}/tr$*", f"{base}/ca$*"])
        return "wildcard key", wk, encode_request("card", request_id="r", requester="fuzz", body={})
    if which == 13:
        return "bound key of another", f"{base}/card/someone-else", encode_request(
            "card", request_id="r", requester="fuzz", body={})
    if which == 14:
        return "op ≠ key", f"{base}/localize/fuzz", encode_request(
            "card", request_id="r", requester="fuzz", body={})
    if which == 15:
        src = "".join(chr(rng.randint(32, 126)) for _ in range(rng.randint(0, 2000)))
        body = {"transfer_id": uuid.uuid4().hex, "questioner_source": src,
                "budget": {"max_questions": 10, "wall_time_s": 2.0}}
        return "garbage questioner", f"{base}/transfer/fuzz", msgpack.packb(_envelope("transfer", body))
    if which == 16:
        body = {"transfer_id": uuid.uuid4().hex, "questioner_source": "x",
                "budget": {"wall_time_s": float("inf")}}
        return "inf budget", f"{base}/transfer/fuzz", msgpack.packb(_envelope("transfer", body))
    if which == 17:
        return "repeated key", key, (b"\x86\xa5proto\xa4owdl\xa1v\x01\xa2op\xa4card"
                                     b"\xaarequest_id\xa1r\xa9requester\xa4fuzz\xa1v\x01")
    if which == 18 and n % 96 == 18:  # one in 96: a payload over the 8 MiB request cap
        return "oversize (9 MiB)", key, bytes(9 << 20)
    if which == 19:
        return "empty", key, b""
    return "valid card", f"{base}/card/fuzz", encode_request(
        "card", request_id=uuid.uuid4().hex, requester="fuzz", body={})


def _raw_get(session, key: str, payload: bytes) -> str:
    """How one raw request was answered: an error code, ``ok``, or a finding."""
    import zenoh

    codes: list[str] = []
    ended = timed_out = garbled = False
    for r in session.get(key, payload=payload, timeout=FUZZ_TIMEOUT_S,
                         consolidation=zenoh.ConsolidationMode.NONE):
        raw = (r.ok if r.ok is not None else r.err).payload.to_bytes()
        try:
            frame = decode_frame(raw, max_bytes=1 << 26)
        except OwdlError:
            if r.ok is None and raw == b"Timeout":
                timed_out = True
            else:
                garbled = True
            continue
        if isinstance(frame, ErrorFrame):
            codes.append(frame.code)
        elif isinstance(frame, (EndFrame, LastFrame)):  # v1's end frame, or v2's last data frame
            ended = True
    if garbled:
        return "UNDECODABLE FRAME"
    if len(codes) + ended > 1:
        return "MORE THAN ONE ANSWER: " + ",".join(codes + ["end"] * ended)
    if codes:
        return codes[0]
    if ended:
        return "ok"
    return "UNANSWERED (timeout)" if timed_out else "UNANSWERED (no reply)"


def _fuzzer(session, opts: ZenohOptions, stop: threading.Event, tally: Tally,
            session_every: int) -> None:
    rng = random.Random(12)  # noqa: S311 - a replayable fuzz sequence, not a secret
    n = 0
    while not stop.is_set():
        name, key, payload = _fuzz_case(rng, n)
        try:
            answer = _raw_get(session, key, payload)
        except Exception as exc:  # a client-side failure is a finding, not the end of the fuzzer
            answer = f"CLIENT ERROR {type(exc).__name__}"
        tally.add("fuzz", answer)
        tally.add("fuzz_cases", name)
        tally.add(f"fuzz:{name}", answer if name != "wildcard key" else f"{answer} <- {key}")
        n += 1
        if n % session_every == 0:
            try:
                _short_session(opts, rng, tally)
            except Exception as exc:
                tally.add("sessions", f"CLIENT ERROR {type(exc).__name__}: {exc}"[:120])


def _short_session(opts: ZenohOptions, rng: random.Random, tally: Tally) -> None:
    """A client session of its own: wait for the teacher, a few KB-sized requests, close."""
    s = open_session(opts)
    try:
        with Discovery(s, FLEET) as d:
            d.wait_for([ROBOT], timeout=30)
        x = random_rr(np.random.default_rng(rng.randint(0, 1 << 30)), 16, 100, 10)  # ~6 KB
        for kind in ("probs", "label", "ranks"):
            payload = encode_request("localize", request_id=uuid.uuid4().hex, requester="visitor",
                                     body={"x": wire.pack_array(x), "kind": kind})
            tally.add("sessions", _raw_get(s, f"owdl/{FLEET}/{ROBOT}/localize/visitor", payload))
    finally:
        s.close()
    tally.add("sessions", "opened+closed")


# -- hostile questioners ---------------------------------------------------------------------

def _hostile(link: ZenohTeacher, bait: dict[str, str], stop: threading.Event, tally: Tally,
             unexpected: list) -> None:
    attacks = {a.name: a for a in ATTACKS}
    n = 0
    while not stop.is_set():
        a = attacks[HOSTILE[n % len(HOSTILE)]]
        prog = QuestionerProgram(name="attack", source=a.source(**bait), accepts=a.accepts,
                                 uses_replay=False, origin=f"attack:{a.name}")
        res = link.transfer(prog, HOSTILE_BUDGET, seed=n)
        code = None if res.ok else res.error_code
        tally.add("hostile", str(code) if code else "ok (teacher's own answers)")
        if code not in a.expect and code != "mesh.busy":
            unexpected.append({"attack": a.name, "code": code,
                               "message": (res.error_message or "")[:200]})
        if code == "mesh.busy":
            stop.wait(0.5)
        n += 1


# -- the run ---------------------------------------------------------------------------------

def _guarded(tally: Tally, name: str, fn, *args) -> None:
    """Run one load thread; an exception of the benchmark's own is recorded, never lost."""
    try:
        fn(*args)
    except Exception as exc:
        tally.add("thread_errors", f"{name}: {type(exc).__name__}: {exc}"[:200])

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--students", type=int, default=4, help="honest students K")
    ap.add_argument("--questions", type=int, default=500, help="T′ of an honest transfer")
    ap.add_argument("--model", default="prototype:0:" + ",".join(str(c) for c in range(20)),
                    help="the teacher's --model (default: a 20-class numpy prototype)")
    ap.add_argument("--session-every", type=int, default=20,
                    help="fuzz requests between two short-lived client sessions")
    ap.add_argument("--format", choices=("text", "json"), default="text")
    a = ap.parse_args()
    load0 = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench-soak-"))
    secret = tmp / "teacher-model.bin"  # bait for the file attacks ($MODEL)
    secret.write_bytes(b"SECRET-WEIGHTS-" + os.urandom(16).hex().encode())
    secret.chmod(0o600)
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    listener.setblocking(False)
    bait = {"MODEL": str(secret), "OUT": str(tmp / "pwned.txt"),
            "PORT": str(listener.getsockname()[1])}
    port = _port()
    cmd = [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "teacher", "--robot", ROBOT,
           "--fleet", FLEET, "--model", a.model, "--ledger", str(tmp / "teacher.db"),
           "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--sandbox-pool", "2",
           "--transfer-workers", "2", "--localize-workers", "2"]
    stderr = open(tmp / "teacher.stderr", "w+b")  # noqa: SIM115 - open while the teacher runs; read and closed after it stops
    teacher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    sessions: list = []
    ledgers: dict[str, Ledger] = {}
    tally = Tally()
    unexpected: list = []
    samples: list[dict] = []
    final: dict = {}
    stop = threading.Event()
    threads: list[threading.Thread] = []
    try:
        ready = json.loads(teacher.stdout.readline() or "{}")
        if ready.get("event") != "ready":
            raise RuntimeError(f"the teacher did not start (see {tmp / 'teacher.stderr'})")
        opts = ZenohOptions.loopback(connect=[f"tcp/127.0.0.1:{port}"])

        def link(requester: str) -> ZenohTeacher:
            s = open_session(opts)
            sessions.append(s)
            with Discovery(s, FLEET) as d:
                d.wait_for([ROBOT], timeout=30)
            ledgers[requester] = Ledger(tmp / f"{requester}.db")
            ln = ZenohTeacher(s, FLEET, ROBOT, requester=requester, timeout=30,
                              ledger=ledgers[requester], retry=NO_RETRY)
            ln.card()
            return ln

        students = [link(f"student-{i}") for i in range(a.students)]
        hostile = link("hostile")
        fuzz_session = open_session(opts)
        sessions.append(fuzz_session)
        with Discovery(fuzz_session, FLEET) as d:
            d.wait_for([ROBOT], timeout=30)

        t0 = time.monotonic()
        samples.append({"minute": 0.0, **_proc_sample(teacher.pid)})
        jobs = [(f"student-{i}", _student, (i, ln, stop, tally, a.questions))
                for i, ln in enumerate(students)]
        jobs += [("fuzzer", _fuzzer, (fuzz_session, opts, stop, tally, a.session_every)),
                 ("hostile", _hostile, (hostile, bait, stop, tally, unexpected))]
        threads = [threading.Thread(target=_guarded, args=(tally, name, fn, *args), name=name)
                   for name, fn, args in jobs]
        for t in threads:
            t.start()
        end = t0 + a.minutes * 60
        while (left := end - time.monotonic()) > 0:
            # the sampling interval, not a readiness wait
            if stop.wait(min(60.0 - (time.monotonic() - t0) % 60.0, left)):
                break
            if teacher.poll() is not None:
                raise RuntimeError(f"the teacher exited ({teacher.returncode}) during the soak")
            samples.append({"minute": round((time.monotonic() - t0) / 60, 2),
                            **_proc_sample(teacher.pid)})
        stop.set()
        for t in threads:
            t.join(timeout=120)
        stuck = [t.name for t in threads if t.is_alive()]
        elapsed = time.monotonic() - t0
        after = _proc_sample(teacher.pid)
        # still serving? a fresh session: card + localize
        s = open_session(opts)
        sessions.append(s)
        try:
            with Discovery(s, FLEET) as d:
                d.wait_for([ROBOT], timeout=30)
            last = ZenohTeacher(s, FLEET, ROBOT, requester="final", timeout=30)
            card = last.card()
            y = last.localize(random_rr(np.random.default_rng(0), 8, 100, 10), "label")
            final = {"serving": True, "card": card.robot_id, "localize_rows": int(len(y))}
        except OwdlError as exc:
            final = {"serving": False, "error": f"[{exc.code}] {exc}"}
    finally:
        stop.set()
        for s in sessions:
            s.close()
        if teacher.poll() is None:
            teacher.send_signal(signal.SIGTERM)
        try:
            rc = teacher.wait(timeout=60)
        except subprocess.TimeoutExpired:
            teacher.kill()
            rc = teacher.wait(timeout=30)
        teacher.stdout.close()
        listener_hit = True
        try:
            listener.accept()[0].close()
        except BlockingIOError:
            listener_hit = False
        listener.close()

    stderr.seek(0)
    log = stderr.read().decode("utf-8", "replace")
    stderr.close()
    tled = Ledger(tmp / "teacher.db", readonly=True)
    try:
        rows = tled.verify()
        verified = {"rows": rows, "ok": True}
    except OwdlError as exc:
        verified = {"rows": None, "ok": False, "error": str(exc)}
    recon = {}
    for who, led in ledgers.items():
        r = reconcile(tled, led, teacher_id=ROBOT, student_id=who)
        recon[who] = {"ok": r.ok, "matched": r.matched, "student_rows": led.verify(),
                      "failed_only_teacher": len(r.failed_only_teacher),
                      "failed_only_student": len(r.failed_only_student),
                      "mismatches": list(r.mismatches)[:3], "only_teacher": list(r.only_teacher)[:3],
                      "only_student": list(r.only_student)[:3]}
        led.close()
    tled.close()

    transfers = tally.get("transfers")
    done = transfers.get("ok", 0)
    first = next((x for x in samples if x["minute"] >= 0.99), samples[0])
    lastm = samples[-1]
    fuzz = tally.get("fuzz")
    findings = ("UN", "MORE", "CLIENT")
    by_case = {name: tally.get(f"fuzz:{name}") for name in tally.get("fuzz_cases")}
    unanswered = sum(v for k, v in fuzz.items() if k.startswith(findings))
    unanswered += sum(v for k, v in tally.get("sessions").items() if k.startswith(findings))
    cpu_used = after["cpu_s"] - samples[0]["cpu_s"]
    child_cpu = after["children_cpu_s"] - samples[0]["children_cpu_s"]
    out = {
        "minutes": round(elapsed / 60, 2), "students": a.students, "model": a.model,
        "runner": ready.get("layers", []), "cpus": os.cpu_count(),
        "load_avg_before": [round(v, 2) for v in load0],
        "load_avg_after": [round(v, 2) for v in os.getloadavg()],
        "transfers": transfers, "localize": tally.get("localize"),
        "fuzz": fuzz, "fuzz_requests": sum(fuzz.values()), "fuzz_cases": tally.get("fuzz_cases"),
        "fuzz_by_case": by_case,
        "fuzz_unanswered": unanswered, "short_sessions": tally.get("sessions"),
        "hostile": tally.get("hostile"), "hostile_unexpected": unexpected[:10],
        "hostile_unexpected_count": len(unexpected),
        "bait": {"file_created": Path(bait["OUT"]).exists(), "listener_connected": listener_hit},
        "samples": [{k: round(v, 2) for k, v in x.items()} for x in samples],
        "rss_mb_first_minute": round(first["rss_mb"], 1), "rss_mb_last": round(lastm["rss_mb"], 1),
        "rss_ratio": round(lastm["rss_mb"] / first["rss_mb"], 3),
        "rss_flat_within_10pct": lastm["rss_mb"] <= 1.10 * first["rss_mb"],
        "teacher_cpu_s": round(cpu_used, 1),
        "teacher_children_cpu_s": round(child_cpu, 1),
        "teacher_cpu_ms_per_completed_transfer": round(1e3 * cpu_used / max(done, 1), 1),
        "teacher_and_children_cpu_ms_per_completed_transfer":
            round(1e3 * (cpu_used + child_cpu) / max(done, 1), 1),
        "ledger": verified, "reconcile": recon, "final": final, "teacher_exit": rc,
        "teacher_log": {"bytes": len(log), "tracebacks": log.count("Traceback"),
                        "errors": sum(" ERROR " in ln for ln in log.splitlines())},
        "stuck_threads": stuck, "thread_errors": tally.get("thread_errors"), "workdir": str(tmp),
    }
    if a.format == "json":
        print(json.dumps(out))
        return
    _print_table(out)


def _codes(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items(), key=lambda kv: -kv[1])) or "none"


def _print_table(o: dict) -> None:
    lb, la = o["load_avg_before"], o["load_avg_after"]
    print(f"bench_soak: teacher {o['model'].split(':')[0]} ({o['model']}), runner "
          f"{'+'.join(o['runner']) or '?'}; {o['students']} students + fuzzer + hostile over "
          f"Zenoh tcp/127.0.0.1; {o['cpus']} CPUs, load average {lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f}"
          f" → {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    rows = [
        ("minutes", f"{o['minutes']:.2f}"),
        ("honest transfers", f"{sum(o['transfers'].values())}: {_codes(o['transfers'])}"),
        ("localize batches (256)", f"{sum(o['localize'].values())}: {_codes(o['localize'])}"),
        ("fuzz requests", f"{o['fuzz_requests']}: {_codes(o['fuzz'])}"),
        ("  unanswered/doubled", f"{o['fuzz_unanswered']} (deadline {FUZZ_TIMEOUT_S:g} s)"),
        *[(f"  {case}", _codes(got)) for case, got in o["fuzz_by_case"].items()
          if any(k.startswith(("UN", "MORE", "CLIENT")) for k in got)],
        ("  short sessions", _codes(o["short_sessions"])),
        ("hostile transfers", f"{sum(o['hostile'].values())}: {_codes(o['hostile'])}"),
        ("  unexpected codes", f"{o['hostile_unexpected_count']}"
         + (f" e.g. {o['hostile_unexpected'][0]}" if o["hostile_unexpected"] else "")),
        ("  bait", f"file created {o['bait']['file_created']}, "
                   f"listener reached {o['bait']['listener_connected']}"),
        ("teacher RSS (MB)", " ".join(f"m{x['minute']:g}:{x['rss_mb']:.0f}" for x in o["samples"])),
        ("  anon / file / shmem", " ".join(f"{x['anon_mb']:.0f}/{x['file_mb']:.0f}/{x['shmem_mb']:.0f}"
                                           for x in o["samples"])),
        ("  fds / threads", " ".join(f"{x['fds']:.0f}/{x['threads']:.0f}" for x in o["samples"])),
        ("RSS minute 1 → last", f"{o['rss_mb_first_minute']:.1f} → {o['rss_mb_last']:.1f} MB, "
         f"×{o['rss_ratio']:.3f} ({'within' if o['rss_flat_within_10pct'] else 'NOT within'} 10 %)"),
        ("teacher CPU", f"{o['teacher_cpu_s']:.1f} s own ({o['teacher_cpu_ms_per_completed_transfer']:.1f}"
         f" ms per completed honest transfer); with its reaped sandbox children "
         f"{o['teacher_cpu_s'] + o['teacher_children_cpu_s']:.1f} s "
         f"({o['teacher_and_children_cpu_ms_per_completed_transfer']:.1f} ms per transfer, "
         f"hostile ones' children included)"),
        ("teacher ledger", f"{o['ledger']['rows']} rows, verify "
         f"{'ok' if o['ledger']['ok'] else 'FAILED: ' + o['ledger'].get('error', '')}"),
    ]
    for who, r in o["reconcile"].items():
        rows.append((f"  reconcile {who}", f"{'ok' if r['ok'] else 'MISMATCH'}: {r['matched']} matched, "
                     f"{r['student_rows']} student rows, failed one-sided "
                     f"{r['failed_only_teacher']} teacher / {r['failed_only_student']} student"))
    f = o["final"]
    rows += [
        ("serving at the end", f"yes (card {f['card']}, localize {f['localize_rows']} rows)"
         if f.get("serving") else f"NO: {f.get('error')}"),
        ("teacher exit (SIGTERM)", f"{o['teacher_exit']}; log {o['teacher_log']['bytes']} B, "
         f"{o['teacher_log']['tracebacks']} tracebacks, {o['teacher_log']['errors']} ERROR lines"),
    ]
    for err, n in o["thread_errors"].items():
        rows.append(("BENCHMARK THREAD DIED", f"{err} (×{n})"))
    if o["stuck_threads"]:
        rows.append(("STUCK THREADS", ", ".join(o["stuck_threads"])))
    w = max(len(r[0]) for r in rows)
    for name, val in rows:
        print(f"{name:<{w}}  {val}")


if __name__ == "__main__":
    main()
