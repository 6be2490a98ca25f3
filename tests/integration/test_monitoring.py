"""A real Prometheus server watches a live teacher and student (issue 20, "Watching a fleet").

The teacher is ``owdl peer teacher --metrics``, found by Prometheus through a file_sd
targets file that ``owdl peers --format prometheus-sd`` wrote, as examples/monitoring does;
the student is ``owdl peer student --follow --metrics``, a static target. After the
student's one transfer, Prometheus's own HTTP API shows the counters moved by exactly one.

Prometheus is Debian's ``prometheus`` package (setup.sh installs it when run as root). Where
the binary is missing the test skips with the reason; under CI it fails instead.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest

from mesh_peers import TeacherProcess, endpoint, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

OWDL = [sys.executable, "-m", "owdl_mesh.cli.main"]


def _prometheus() -> str:
    found = shutil.which("prometheus")
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("the prometheus binary is not installed; setup.sh installs Debian's package")
        pytest.skip("the prometheus binary is not installed (Debian package prometheus; setup.sh "
                    "installs it when run as root)")
    return found


class _Lines:
    """A child's stderr, line by line, read by a thread; :meth:`wait` for one that matches."""

    def __init__(self, stream) -> None:
        self.q: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream) -> None:
        with stream:
            for line in stream:
                self.q.put(line.rstrip("\n"))

    def wait(self, needle: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.q.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append(line)
            if needle in line:
                return line
        raise TimeoutError(f"never logged {needle!r}; last lines: {self.seen[-8:]}")


def _query(port: int, promql: str) -> list[dict]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": promql})
    with urllib.request.urlopen(url, timeout=10) as r:
        doc = json.load(r)
    assert doc["status"] == "success", doc
    return doc["data"]["result"]


def _until(port: int, promql: str, want, timeout: float = 60.0) -> list[dict]:
    """Ask Prometheus until ``want(result)`` holds. Prometheus is an outside server that
    scrapes on its own clock (every second here): its API can only be asked again."""
    deadline = time.monotonic() + timeout
    result: list[dict] = []
    while time.monotonic() < deadline:
        result = _query(port, promql)
        if want(result):
            return result
        time.sleep(0.25)
    raise AssertionError(f"{promql}: {result}")


def _check_json_lines(lines: list[str], *, robot: str, fleet: str) -> list[dict]:
    """Every line one JSON object with the fields docs/deployment.md promises."""
    events = [json.loads(line) for line in lines]
    assert events
    for e in events:
        assert {"ts", "level", "robot", "fleet", "event", "message"} <= set(e), e
        assert e["robot"] == robot and e["fleet"] == fleet and e["ts"].endswith("Z"), e
    return events


def _value(result: list[dict]) -> float | None:
    return float(result[0]["value"][1]) if len(result) == 1 else None


@pytest.mark.slow
def test_a_real_prometheus_scrapes_a_teacher_and_a_student_and_counts_one_transfer(tmp_path):
    binary = _prometheus()
    from owdl_mesh.localizers.mlp import MLPLocalizer
    from owdl_mesh.perception.rrf import random_rr

    rng = np.random.default_rng(0)
    student = MLPLocalizer(100, 100, 32, seed=0)
    student.train_supervised(random_rr(rng, 100, 100, 10), np.repeat([3, 7], 50), seed=0)
    student.save(tmp_path / "s0.pt")
    zport, t_metrics, s_metrics, p_port = free_port(), free_port(), free_port(), free_port()
    (tmp_path / "targets").mkdir()
    (tmp_path / "targets" / "students.json").write_text(json.dumps(
        [{"targets": [f"127.0.0.1:{s_metrics}"], "labels": {"robot": "s", "fleet": "itest"}}]))
    (tmp_path / "prometheus.yml").write_text("""
global: {scrape_interval: 1s, evaluation_interval: 1s}
scrape_configs:
  - job_name: owdl-teachers
    file_sd_configs: [{files: [targets/teachers.json], refresh_interval: 1s}]
  - job_name: owdl-students
    file_sd_configs: [{files: [targets/students.json], refresh_interval: 1s}]
""")
    teacher = TeacherProcess("ta", zport, tmp_path / "ta.db", model="prototype:1:11,19",
                             extra=("--metrics", f"127.0.0.1:{t_metrics}"))
    prom = student_proc = None
    with teacher:
        assert teacher.ready["metrics"] == f"127.0.0.1:{t_metrics}"
        # the example's path: owdl peers --format prometheus-sd → file_sd targets
        sd = subprocess.run([*OWDL, "peers", "--fleet", "itest", "--format", "prometheus-sd",
                             "-e", endpoint(zport), "--no-multicast-scouting"],
                            capture_output=True, text=True, timeout=60)
        assert sd.returncode == 0, sd.stderr
        targets = json.loads(sd.stdout)
        assert targets == [{"targets": [f"127.0.0.1:{t_metrics}"],
                            "labels": {"robot": "ta", "fleet": "itest", "role": "teacher"}}]
        (tmp_path / "targets" / "teachers.json").write_text(sd.stdout)
        try:
            prom = subprocess.Popen(
                [binary, f"--config.file={tmp_path / 'prometheus.yml'}",
                 f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{p_port}"],
                cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            _Lines(prom.stderr).wait("Server is ready to receive web requests", timeout=60)
            # scraped before any transfer: the teacher's counters stand at 0
            served = 'owdl_teacher_transfers_total{job="owdl-teachers",outcome="served",code="none"}'
            _until(p_port, served, lambda r: _value(r) == 0.0)
            student_proc = subprocess.Popen(
                [*OWDL, "peer", "student", "--robot", "s", "--fleet", "itest", "--model", "s0.pt",
                 "--follow", "--questioner", "rr", "--max-per-class", "2", "--max-questions", "300",
                 "--epochs", "1", "--metrics", f"127.0.0.1:{s_metrics}", "-e", endpoint(zport),
                 "--no-multicast-scouting", "--log-format", "json"], cwd=tmp_path,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            said = _Lines(student_proc.stderr)
            said.wait("[stage 1]   model saved", timeout=120)
            _check_json_lines(said.seen, robot="s", fleet="itest")
            assert any(e["event"] == "transfer" and e.get("transfer_id") for e in map(json.loads, said.seen))
            # after one transfer, each counter moved by exactly one
            assert _value(_until(p_port, served, lambda r: _value(r) == 1.0)) == 1.0
            learned = 'owdl_student_stages_total{job="owdl-students",outcome="learned"}'
            assert _value(_until(p_port, learned, lambda r: _value(r) == 1.0)) == 1.0
            assert _value(_query(p_port, f"increase({served}[2m])")) == pytest.approx(1.0, abs=0.5)
            assert _value(_query(p_port, "owdl_teacher_requests_total{op=\"transfer\"}")) == 1.0
            assert _value(_query(p_port, "owdl_teacher_transfer_seconds_count")) == 1.0
            assert _value(_query(p_port, "owdl_student_teachers_met_total")) == 1.0
            assert _value(_query(p_port, "owdl_teacher_questions_answered_total")) == 300.0
            assert _value(_query(p_port, "owdl_student_samples_learned_total")) == 4.0  # T=2, 2 classes
            assert _value(_query(p_port, 'sum(owdl_teacher_busy_refusals_total)')) == 0.0
            assert _value(_query(p_port, "owdl_teacher_request_bytes_total")) > 0
            # the receipt came: two ledger rows (served, delivered), none waiting
            _until(p_port, "owdl_teacher_ledger_rows", lambda r: _value(r) == 2.0)
            assert _value(_query(p_port, "owdl_teacher_unacknowledged_replies")) == 0.0
            assert _value(_query(p_port, "owdl_ledger_verify_ok")) == 1.0
            up = _query(p_port, "up")
            assert sorted((r["metric"]["job"], r["value"][1]) for r in up) == [
                ("owdl-students", "1"), ("owdl-teachers", "1")]
        finally:
            for proc in (student_proc, prom):
                if proc is not None:
                    proc.terminate()
                    proc.wait(timeout=30)


def test_a_teacher_announces_its_load_beside_its_card(tmp_path):
    """Issue 20: a student reads a teacher's load without asking for more than the card:
    transfers running and started recently ride beside it, outside its digest."""
    from owdl_mesh.mesh import Discovery, TeacherPeer, ZenohTeacher
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.questioner import QuestionerProgram
    from owdl_mesh.transfer.runner import InProcessRunner

    from mesh_peers import FLEET, SLOW_QUESTIONER, prototype_model, session

    port = free_port()
    slow = QuestionerProgram.from_source(SLOW_QUESTIONER, origin="slow.py")
    caps = Budget(max_questions=10_000_000, max_per_class=10, max_total=200, wall_time_s=30.0)
    with session(listen=[endpoint(port)]) as ts, \
            TeacherPeer(ts, fleet=FLEET, robot_id="t1", model=prototype_model(), caps=caps,
                        runner=InProcessRunner(), transfer_workers=1) as peer, \
            session(connect=[endpoint(port)]) as ss:
        with Discovery(ss, FLEET) as d:
            d.wait_for(["t1"], timeout=20)
        idle = ZenohTeacher(ss, FLEET, "t1", requester="probe", timeout=10)
        digest = idle.card().digest()
        assert idle.load == {"queued": 0.0, "running": 0.0, "workers": 1.0, "drain_s": 0.0, "recent": 0.0}
        link = ZenohTeacher(ss, FLEET, "t1", requester="s", timeout=10)
        worker = threading.Thread(target=lambda: link.transfer(
            slow, Budget(max_questions=30_000, kind="label", wall_time_s=30)), daemon=True)
        worker.start()
        deadline = time.monotonic() + 30
        while peer.load()["transfer"]["running"] == 0:  # the peer's own state
            assert time.monotonic() < deadline, "the transfer never started"
            time.sleep(0.02)
        assert idle.card(refresh=True).digest() == digest  # the load is not in the card
        assert idle.load["running"] == 1.0 and idle.load["recent"] == 1.0
        worker.join(timeout=60)


def test_json_logs_of_a_teacher_carry_transfer_ids_and_codes(tmp_path):
    """Issue 20: --log-format json: one JSON object per event on stderr, with the
    transfer's id and, where one applies, its code; text stays the default."""
    zport = free_port()
    teacher = TeacherProcess("tj", zport, tmp_path / "tj.db", model="prototype:1:11,19",
                             extra=("--log-format", "json"))
    with teacher:
        for questioner, rc in (("rr", 0), ("entropy", 2)):  # entropy needs probs: refused, a code
            r = subprocess.run([*OWDL, "transfer", "--from", "tj", "--fleet", "itest",
                                "--questioner", questioner, "--max-questions", "300", "--kind", "label",
                                "-e", endpoint(zport), "--no-multicast-scouting"],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == rc, r.stderr
    teacher.proc.wait(timeout=30)  # stopped: its stderr is closed and read to the end
    lines = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any("stopping" in line for line in lines):
        try:
            lines.append(teacher.lines.get(timeout=1))
        except queue.Empty:
            continue
    events = _check_json_lines(lines, robot="tj", fleet="itest")
    finished = [e for e in events if e["event"] == "transfer_finished"]
    assert len(finished) == 2 and all(e.get("transfer_id") for e in finished), finished
    assert [e.get("code") for e in finished] == [None, "questioner.kind"]
    assert {"serving", "stopping"} <= {e["event"] for e in events}


def test_a_routers_metrics_count_the_sessions_linked_to_it():
    from prometheus_client import generate_latest

    from owdl_mesh.mesh.metrics import RouterMetrics

    from mesh_peers import session

    port = free_port()
    with session(listen=[endpoint(port)], mode="router") as router, \
            session(connect=[endpoint(port)]):  # a peer (Zenoh lists no clients)
        deadline = time.monotonic() + 20
        text = ""
        while 'owdl_router_sessions{kind="peer"} 1.0' not in text:  # the link comes up on its own
            assert time.monotonic() < deadline, text
            text = generate_latest(RouterMetrics(router, robot="r", fleet="itest").registry).decode()
            time.sleep(0.05)
        assert 'owdl_info{fleet="itest",robot="r",role="router",version=' in text
