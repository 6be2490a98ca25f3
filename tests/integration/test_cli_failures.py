"""Commands that fail say so in one line and leave nothing behind (issue 13, friction list).

Real processes in a temporary working directory, real sockets on 127.0.0.1.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mesh_peers import free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

OWDL = [sys.executable, "-m", "owdl_mesh.cli.main"]


def _owdl(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*OWDL, *args], cwd=cwd, capture_output=True, text=True, timeout=90)


def _model(path: Path) -> Path:
    from owdl_mesh.localizers.mlp import MLPLocalizer

    MLPLocalizer(n_inputs=100, n_classes=100, hidden=8, seed=0).save(path)
    return path


@pytest.mark.parametrize("role", ["teacher", "student", "router"])
def test_a_port_in_use_is_one_line_exit_2_and_no_ledger(role, tmp_path):
    with socket.socket() as held:  # a real listener holds the port
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        ep = f"tcp/127.0.0.1:{port}"
        args = {"teacher": ["peer", "teacher", "--robot", "t1", "--model", "prototype:0:3,7"],
                "student": ["peer", "student", "--robot", "s1", "--model", str(_model(tmp_path / "s.pt"))],
                "router": ["router"]}[role]
        r = _owdl([*args, "-l", ep, "--no-multicast-scouting"], tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert lines[-1] == (f"owdl: error [config]: cannot listen on {ep}: address already in use — "
                         "pick another --listen (-l)"), r.stderr
    assert ".rs:" not in r.stderr and "cargo" not in r.stderr
    assert not list(tmp_path.glob("*.db*")), list(tmp_path.iterdir())


def test_an_unreachable_teacher_leaves_no_ledger_files(tmp_path):
    ep = ["-e", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting"]
    tr = _owdl(["transfer", "--from", "t9", "--robot", "s1", "--questioner", "rr", "--wait", "0.5",
                "--ledger", "s1.db", *ep], tmp_path)
    assert tr.returncode == 2 and "[mesh." in tr.stderr, tr.stderr
    st = _owdl(["peer", "student", "--robot", "s1", "--model", str(_model(tmp_path / "s.pt")),
                "--teachers", "t9", "--wait", "0.5", *ep], tmp_path)
    assert st.returncode == 2 and "[mesh." in st.stderr, st.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.pt"]


def test_a_ledger_that_was_there_is_kept_even_when_the_command_fails(tmp_path):
    from owdl_mesh.ledger import Ledger

    Ledger(tmp_path / "s1.db").close()  # the user's, empty: not ours to remove
    ep = ["-e", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting"]
    tr = _owdl(["transfer", "--from", "t9", "--robot", "s1", "--questioner", "rr", "--wait", "0.5",
                "--ledger", "s1.db", *ep], tmp_path)
    assert tr.returncode == 2
    assert (tmp_path / "s1.db").is_file()


def test_a_bad_flag_found_before_work_creates_no_ledger(tmp_path):
    r = _owdl(["peer", "student", "--robot", "s1", "--model", str(_model(tmp_path / "s.pt")),
               "--questioner", "entrpy", "--no-multicast-scouting"], tmp_path)
    assert r.returncode == 2 and "did you mean 'entropy'?" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.pt"]


def test_zenoh_messages_lose_their_rust_source_paths():
    from owdl_mesh.cli.peering import zenoh_message

    raw = ("cannot open zenoh session: Can not create a new TCP listener bound to tcp/127.0.0.1:7447: "
           "[127.0.0.1:7447: Address already in use (os error 98) at /root/.cargo/git/checkouts/"
           "zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-link-commons/src/tcp.rs:61.] at /root/.cargo/"
           "git/checkouts/zenoh/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338.")
    assert zenoh_message(raw) == ("cannot listen on tcp/127.0.0.1:7447: address already in use — "
                                  "pick another --listen (-l)")
    other = "cannot open zenoh session: Invalid endpoint at /root/.cargo/x/src/endpoint.rs:12."
    assert zenoh_message(other) == "cannot open zenoh session: Invalid endpoint"


def test_transfer_out_makes_its_folder_and_keeps_the_buyers_ledger(tmp_path):
    """The two-terminal recipe writes under runs/two_terminals/: --out made no folder."""
    from mesh_peers import FLEET, TeacherProcess, endpoint

    port = free_port()
    with TeacherProcess("t1", port, tmp_path / "t1.db"):
        r = _owdl(["transfer", "--from", "t1", "--fleet", FLEET, "--robot", "s1", "--questioner", "rr",
                   "--max-per-class", "2", "--max-questions", "200", "--out", "runs/x/samples.owdl",
                   "-e", endpoint(port), "--no-multicast-scouting"], tmp_path)
        assert r.returncode == 0, r.stderr
        audit = _owdl(["audit", "t1.db", "--against", "s1.ledger.db", "--format", "json"], tmp_path)
    assert (tmp_path / "runs" / "x" / "samples.owdl").stat().st_size > 0
    # a command that buys keeps the buyer's ledger by default, so the teacher's audit agrees
    # (without it: "DISAGREE — delivered only on the teacher", exit 2)
    assert audit.returncode == 0, audit.stdout + audit.stderr
    rec = json.loads(audit.stdout)["reconciliation"]
    assert (rec["ok"], rec["matched"], rec["unacknowledged"]) == (True, 1, [])


def test_a_student_waiting_for_a_teacher_says_for_whom_at_once_and_counts_down(tmp_path):
    """`--teachers nobody` was silent for the whole --wait (60 s) before it said no token came."""
    ep = ["-e", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting"]
    st = _owdl(["peer", "student", "--robot", "s1", "--fleet", "lab", "--model",
                str(_model(tmp_path / "s.pt")), "--teachers", "nobody", "--wait", "3", *ep], tmp_path)
    lines = [ln for ln in st.stderr.splitlines() if ln.startswith("owdl: ") and "view" not in ln]
    assert st.returncode == 2, st.stderr
    assert lines[0] == ("owdl: waiting up to 3 s for teacher nobody in fleet 'lab' (their liveliness "
                        "tokens on owdl/lab/*/alive; --wait sets how long)"), st.stderr
    assert any(re.fullmatch(r"owdl: still waiting for teacher nobody: [12] s left \(alive now: none\)", ln)
               for ln in lines), st.stderr
    assert lines[-1] == ("owdl: error [mesh.unavailable]: no liveliness token from ['nobody'] in "
                         "fleet 'lab' within 3 s (alive: [])"), st.stderr
