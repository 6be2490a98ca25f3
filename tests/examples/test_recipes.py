"""The documented recipes, run as written: every ```bash block of the README, docs/deployment.md
and examples/*/README.md, parsed from the markdown (so a doc change is tested), command by
command, as real processes in a temporary folder laid out like a fresh clone.

What changes between the page and the run, and why (applied by :func:`adapt`, nothing else):

- ports 7447/7448 and the metrics ports 9464-9466 become free ports (one per documented port
  and page), ``0.0.0.0`` becomes
  ``127.0.0.1``, and the lab's host names become loopback (``tcp/router.lab`` →
  ``tcp/127.0.0.1``, ``tls/teacher-1.lab`` → ``tls/localhost``, a name in its certificate):
  the "machines" are processes on one box;
- a mesh command that relies on multicast discovery (no ``-e``, no ``-c``) gets
  ``--no-multicast-scouting`` and ``-e`` for the endpoints the page's running peers listen
  on: tests never scout by multicast, and other test runs share this host;
- the quick world becomes the tiny one (``--world quick``, ``--preset quick``), with small
  widths and few epochs (``owdl model train``, ``owdl peer student``, ``owdl demo``): the
  same commands in seconds, on the world the tests have cached;
- ``source .venv/bin/activate`` is not run in a shell of its own but puts the clone's
  ``.venv/bin`` on the ``PATH`` of the page's later commands, as it would in the reader's
  shell (a page starts without it: bare ``owdl`` runs only after the page says how);
- ``bash setup.sh &&`` is dropped (the venv the tests run in is the one it made) and
  ``pip install`` installs into a temporary folder (``--target``, then ``PYTHONPATH``) rather
  than into that venv; the test suite itself (``python -m pytest``) and the bad-links
  rehearsal (root, network namespaces) are not run from here (:data:`NOT_HERE` says where).

Long-running commands (``owdl peer teacher``, ``owdl router``, a student with ``--serve`` or
``--follow``) start in the background; the next command runs once they print their ready
line. A peer that listens where a later command listens is stopped first (the page moves
on), and every one is stopped (SIGTERM, exit 0) when the page ends. Any other command must
exit 0 without an ``owdl: error`` or a ``did not reach`` on its stderr.

An exit code is not the promise, though: a student whose receipts an ACL dropped exits 0,
and so does the audit that then labels every transfer "sent, not acknowledged". So after
its commands each page's promises are checked (:data:`PROMISES`): the ledger pairs it
creates reconcile with every transfer delivered on both sides and acknowledged, no
student that was given ``--test`` left its stages unevaluated, and the folder (a git
repository with the project's ``.gitignore``) has no untracked file — what a reader who
runs the page from the repository root would find in ``git status``.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = ["README.md", "docs/deployment.md", "examples/two_terminals/README.md",
         "examples/questioner_plugin/README.md", "examples/multi_machine/README.md"]
#: a page whose commands need another page's long-running peers first
NEEDS = {"examples/questioner_plugin/README.md": "examples/two_terminals/README.md"}
#: What each page promises beyond exit codes: (teacher ledger, student ledger, at least this
#: many transfers delivered on both sides, receipts acknowledged).
PROMISES: dict[str, list[tuple[str, str, int]]] = {
    "docs/deployment.md": [("t1.ledger.db", "s1.ledger.db", 2),  # §1 and §2
                           ("teacher-1.ledger.db", "student-a.ledger.db", 1)],  # §3, mTLS + ACL
    "examples/two_terminals/README.md": [("runs/two_terminals/t1.db", "runs/two_terminals/s1.db", 1)],
    "examples/questioner_plugin/README.md": [("runs/two_terminals/t1.db", "runs/two_terminals/s1.db", 2)],
}
ACTIVATE = "source .venv/bin/activate"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def blocks(page: str) -> list[str]:
    """The ```bash blocks of ``page``, in order."""
    return re.findall(r"^```bash\n(.*?)^```", (ROOT / page).read_text(), flags=re.S | re.M)


def commands(block: str) -> list[str]:
    """One string per command: continuation lines joined, comments and blank lines dropped."""
    out = []
    for raw in block.replace("\\\n", " ").splitlines():
        line = _strip_comment(raw).strip()
        if line:
            out.append(" ".join(line.split()) if "'" not in line else line)
    return out


def _strip_comment(line: str) -> str:
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


MESH = re.compile(r"\bowdl (peer (teacher|student)|peers|transfer|router)\b")
LONG = re.compile(r"\bowdl (peer teacher|router)\b")


@dataclass
class Background:
    """A long-running command: its process, the readers of its output, its stderr so far."""

    cmd: str
    proc: subprocess.Popen[str]
    readers: list[threading.Thread]
    err: list[str]


@dataclass
class Page:
    """One page's run: its folder, ports, environment and background peers."""

    cwd: Path
    env: dict[str, str]
    ports: dict[str, str] = field(default_factory=dict)
    running: list[Background] = field(default_factory=list)
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def port(self, doc_port: str) -> str:
        if doc_port not in self.ports:
            self.ports[doc_port] = str(_free_port())
        return self.ports[doc_port]

    def listening(self) -> list[str]:
        return [ep for item in self.running for ep in re.findall(r"-l (tcp/\S+)", item.cmd)]


#: Commands this test does not run, and where they are run instead.
NOT_HERE = [
    (r"-m pytest\b", "the test suite itself"),
    (r"\bip (-n \S+ )?netns\b|\bowdl_mesh\.testing\.netem\b|&$",
     "the bad-links rehearsal needs root, network namespaces and shell job control; "
     "tests/integration/test_netns.py runs the relay and the namespaces"),
    (r"\bray (start|stop|status|get-auth-token)\b|--executor ray",
     "a Ray cluster needs machines of its own, and `ray stop` ends every Ray process of the "
     "host; tests/unit/test_experiment_ray.py runs the sweep's units on a local Ray instance"),
]


def adapt(cmd: str, page: Page) -> str | None:
    """The command as this test runs it (see the module docstring), or None: not run here
    (:data:`NOT_HERE`)."""
    for pattern, _why in NOT_HERE:
        if re.search(pattern, cmd):
            page.skipped.append(cmd)
            return None
    cmd = re.sub(r"^bash setup\.sh && ", "", cmd)
    cmd = re.sub(r":(744[78]|946[4-6])\b", lambda m: ":" + page.port(m[1]), cmd)
    cmd = cmd.replace("0.0.0.0", "127.0.0.1")  # noqa: S104 - the opposite: a doc's bind-all made loopback
    cmd = re.sub(r"\btcp/[a-z0-9-]+\.lab\b", "tcp/127.0.0.1", cmd)
    cmd = re.sub(r"\btls/[a-z0-9-]+\.lab\b", "tls/localhost", cmd)
    cmd = cmd.replace("--world quick", "--world tiny").replace("--preset quick", "--preset tiny")
    if re.search(r"\bowdl model train\b", cmd) and "--hidden" not in cmd:
        cmd += " --hidden 64 --epochs 30"  # fewer leave a model at chance on its own views
    if re.search(r"\bowdl peer student\b", cmd) and "--epochs" not in cmd:
        cmd += " --epochs 2 --max-questions 2000"
    if re.search(r"\bowdl demo\b", cmd):
        cmd += (("" if "--world" in cmd else " --world tiny")
                + " --hidden 64 --epochs 5 --kd-epochs 2 --classes 4 --questions 2000 --T 5")
    if MESH.search(cmd) and " -c " not in cmd:
        if "--no-multicast-scouting" not in cmd:
            cmd += " --no-multicast-scouting"
        if not re.search(r"(^| )(-e|--connect) ", cmd) and not LONG.search(cmd):
            cmd += "".join(f" -e {ep}" for ep in page.listening())
    if re.search(r"\bpip install\b", cmd):
        site = page.cwd.parent / "site"
        cmd += f" -q --no-deps --target {site}"
        page.env["PYTHONPATH"] = str(site)
    return cmd


def _is_long(cmd: str) -> bool:
    return bool(LONG.search(cmd)) or (re.search(r"\bowdl peer student\b", cmd) is not None
                                      and re.search(r"--serve|--follow", cmd) is not None)


def _start(cmd: str, page: Page) -> None:
    for ep in re.findall(r"-l ((?:tcp|tls)/\S+)", cmd):  # the page moved on: stop what listens there
        for item in [r for r in page.running if f"-l {ep}" in r.cmd]:
            _stop(item)
            page.running.remove(item)
    proc = subprocess.Popen(["bash", "-c", "exec " + cmd], cwd=page.cwd, env=page.env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines: queue.Queue[str] = queue.Queue()
    err: list[str] = []
    readers = [threading.Thread(target=lambda s=stream, f=sink: [f(x) for x in s], daemon=True)
               for stream, sink in ((proc.stdout, lines.put), (proc.stderr, err.append))]
    for t in readers:
        t.start()
    item = Background(cmd, proc, readers, err)
    try:
        line = lines.get(timeout=90)
    except queue.Empty:
        line = ""
    if not line.startswith("{") or json.loads(line).get("event") != "ready":
        proc.kill()
        _reap(item)
        raise AssertionError(f"{cmd!r} never said ready: {line!r}\n{''.join(err)[-3000:]}")
    page.running.append(item)


def _reap(item: Background) -> int:
    rc = item.proc.wait(timeout=30)
    for t in item.readers:
        t.join(timeout=10)
    for stream in (item.proc.stdout, item.proc.stderr):
        if stream is not None:
            stream.close()
    return rc


def _stop(item: Background) -> None:
    item.proc.send_signal(signal.SIGTERM)
    try:
        item.proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        item.proc.kill()
        _reap(item)
        raise AssertionError(f"{item.cmd!r} did not stop on SIGTERM: {''.join(item.err)[-2000:]}") from None
    rc = _reap(item)
    assert rc == 0, f"{item.cmd!r} exited {rc} on SIGTERM: {''.join(item.err)[-2000:]}"


def run_page(page_name: str, page: Page) -> None:
    for block in blocks(page_name):
        for written in commands(block):
            if written == ACTIVATE:
                page.env["PATH"] = f"{page.cwd / '.venv' / 'bin'}{os.pathsep}{page.env['PATH']}"
                page.ran.append(written)
                continue
            cmd = adapt(written, page)
            if cmd is None:
                continue
            if _is_long(cmd):
                _start(cmd, page)
            else:
                r = subprocess.run(["bash", "-c", cmd], cwd=page.cwd, env=page.env, text=True,
                                   capture_output=True, timeout=240)
                said = f"{page_name}: {written!r}\nran as {cmd!r}: exit {r.returncode}\n" \
                       f"{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
                assert r.returncode == 0, said
                assert "owdl: error" not in r.stderr and "did not reach" not in r.stderr, said
                if re.search(r"\bowdl peer student\b.* --test ", cmd):
                    assert "not evaluated" not in r.stdout + r.stderr, said
                if re.search(r"\bowdl demo\b", cmd):  # what the README shows it ends with
                    assert r.stdout.count("verified+reconciled") == 3, said
                    assert re.search(r"^3 +teacher-3 +0\.\d+ .* ok$", r.stdout, flags=re.M), said
            page.ran.append(written)


def check_promises(page_name: str, page: Page) -> None:
    """What ``page_name`` promises (:data:`PROMISES`), checked on what its commands left."""
    for teacher, student, n in PROMISES.get(page_name, []):
        r = subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", "audit", teacher, "--against",
                            student, "--format", "json"], cwd=page.cwd, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, f"{page_name}: audit {teacher} --against {student}: {r.stderr}"
        rec = json.loads(r.stdout)["reconciliation"]
        lost = {k: rec[k] for k in ("unacknowledged", "receipt_lost", "failed_only_teacher",
                                    "failed_only_student") if rec[k]}
        assert rec["ok"] and rec["matched"] >= n and not lost, (
            f"{page_name}: {teacher} against {student}: {rec['matched']} of at least {n} "
            f"transfers delivered and acknowledged on both sides; {lost or rec}")
        for ledger in (teacher, student):  # and each one says so on its own
            r = subprocess.run([sys.executable, "-m", "owdl_mesh.cli.main", "audit", ledger,
                                "--transfers", "--format", "json"], cwd=page.cwd,
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr
            rows = json.loads(r.stdout)["transfers"]
            assert sum(t["status"] == "delivered" and t["samples"] > 0 for t in rows) >= n, rows
    untracked = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"],
                               cwd=page.cwd, capture_output=True, text=True, check=True).stdout
    left = [line[3:] for line in untracked.splitlines()
            if line[3:].split("/")[0] not in (".gitignore", ".venv", "examples")]
    assert not left, f"{page_name}: run from the repository root, it leaves untracked files: {left}"


@pytest.fixture
def clone(tmp_path):
    """A folder laid out like a fresh clone: examples/ and .venv as the repository's, the
    project's .gitignore in a git repository of its own, and no venv on PATH."""
    cwd = tmp_path / "clone"
    cwd.mkdir()
    (cwd / "examples").symlink_to(ROOT / "examples", target_is_directory=True)
    venv = Path(sys.executable).parents[1] if not (ROOT / ".venv").exists() else ROOT / ".venv"
    (cwd / ".venv").symlink_to(venv, target_is_directory=True)
    (cwd / ".gitignore").write_text((ROOT / ".gitignore").read_text())
    subprocess.run(["git", "init", "-q"], cwd=cwd, check=True)
    bins = {str(venv / "bin"), str(Path(sys.executable).parent)}
    path = os.pathsep.join(p for p in os.environ["PATH"].split(os.pathsep) if p not in bins)
    env = {**os.environ, "PATH": path}
    for name in ("PYTHONPATH", "VIRTUAL_ENV"):
        env.pop(name, None)
    return Page(cwd=cwd, env=env)


@pytest.mark.parametrize("page_name", PAGES)
def test_the_documented_commands_run_as_written(page_name, clone):
    if not blocks(page_name):
        pytest.skip(f"{page_name} has no commands to run (no ```bash block)")
    try:
        if page_name in NEEDS:
            run_page(NEEDS[page_name], clone)
        before = len(clone.ran)
        run_page(page_name, clone)
        assert len(clone.ran) > before, f"no command of {page_name} ran"
    finally:
        for item in reversed(clone.running):
            _stop(item)
    check_promises(page_name, clone)
    if page_name == "docs/deployment.md":  # the mTLS pair ran too, with the shipped configs
        assert any("student.json5" in c and "peer student" in c for c in clone.ran), clone.ran
    if page_name == "examples/two_terminals/README.md":  # everything under the work dir
        assert sorted(p.name for p in clone.cwd.iterdir()) == [".git", ".gitignore", ".venv",
                                                               "examples", "runs"]
        assert (clone.cwd / "runs" / "two_terminals" / "samples.owdl").is_file()


def test_commands_are_parsed_with_their_continuations_and_without_comments():
    block = ("owdl peer teacher --robot t1 \\\n    --model t1.pt -l tcp/0.0.0.0:7447   # machine A\n\n"
             "owdl x --cfg 'a:\"#b\"'  # c\n")
    assert commands(block) == ["owdl peer teacher --robot t1 --model t1.pt -l tcp/0.0.0.0:7447",
                               "owdl x --cfg 'a:\"#b\"'"]


def test_adapt_rewrites_only_what_the_docstring_says(tmp_path):
    page = Page(cwd=tmp_path, env={})
    t = adapt("owdl peer teacher --robot t1 --model t1.pt -l tcp/0.0.0.0:7447", page)
    p = page.ports["7447"]
    assert t == f"owdl peer teacher --robot t1 --model t1.pt -l tcp/127.0.0.1:{p} --no-multicast-scouting"
    page.running.append(Background(t, None, [], []))  # type: ignore[arg-type]
    assert adapt("owdl peers --fleet lab", page) == \
        f"owdl peers --fleet lab --no-multicast-scouting -e tcp/127.0.0.1:{p}"
    assert adapt("owdl peer teacher -m client -e tcp/router.lab:7447", page).startswith(
        f"owdl peer teacher -m client -e tcp/127.0.0.1:{p}")
    assert adapt(".venv/bin/python -m pytest", page) is None
