"""TLS, mTLS and the ACL of examples/multi_machine, loaded as shipped (cert paths overridden).

Certificates are made here with openssl: a CA, a teacher, two students of that CA, and an
impostor "student-a" signed by a different CA.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from owdl_mesh.errors import AccessDenied, PeerUnavailable
from owdl_mesh.ledger import Ledger, reconcile
from owdl_mesh.mesh import BudgetPolicy, Discovery, TeacherPeer, ZenohOptions, ZenohTeacher, load_policy, open_session
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner
from owdl_mesh.transfer.runner import InProcessRunner

from mesh_peers import CAPS, free_port, prototype_model

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120),
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]
EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "multi_machine"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}-key.pem", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign",
             cwd=d)


def _leaf(d: Path, name: str, ca: str) -> None:
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}-key.pem", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    (d / f"{name}.ext").write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}-key.pem",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    _ca(d, "ca")
    _ca(d, "rogue-ca")
    for name in ("teacher-1", "student-a", "student-b"):
        _leaf(d, name, "ca")
    impostor = d / "impostor"
    impostor.mkdir()
    for f in ("rogue-ca.pem", "rogue-ca-key.pem"):
        shutil.copy(d / f, impostor / f)
    _leaf(impostor, "student-a", "rogue-ca")
    return d


def _s(path: Path) -> str:
    return json.dumps(str(path))


@pytest.fixture(scope="module")
def teacher_ledger(tmp_path_factory):
    with Ledger(tmp_path_factory.mktemp("ledgers") / "teacher-1.ledger.db") as led:
        yield led


@pytest.fixture(scope="module")
def secure_teacher(certs, teacher_ledger):
    port = free_port()
    opts = ZenohOptions(config_file=str(EXAMPLES / "teacher.json5"), cfg=(
        f"listen/endpoints:{json.dumps([f'tls/127.0.0.1:{port}'])}",
        f"transport/link/tls/root_ca_certificate:{_s(certs / 'ca.pem')}",
        f"transport/link/tls/listen_certificate:{_s(certs / 'teacher-1.pem')}",
        f"transport/link/tls/listen_private_key:{_s(certs / 'teacher-1-key.pem')}",
        f"transport/link/tls/connect_certificate:{_s(certs / 'teacher-1.pem')}",
        f"transport/link/tls/connect_private_key:{_s(certs / 'teacher-1-key.pem')}",
    ))
    policy = BudgetPolicy(load_policy(EXAMPLES / "policy.toml"))
    session = open_session(opts)
    try:
        with TeacherPeer(session, fleet="lab", robot_id="teacher-1", model=prototype_model(),
                         caps=CAPS, runner=InProcessRunner(), middlewares=[policy],
                         ledger=teacher_ledger):
            yield port
    finally:
        session.close()


def _student(certs: Path, port: int, name: str, ca: Path | None = None):
    ca = ca or certs / "ca.pem"
    folder = certs if name != "impostor" else certs / "impostor"
    cn = "student-a" if name == "impostor" else name
    return open_session(ZenohOptions(config_file=str(EXAMPLES / "student.json5"), cfg=(
        f"connect/endpoints:{json.dumps([f'tls/localhost:{port}'])}",
        f"transport/link/tls/root_ca_certificate:{_s(ca)}",
        f"transport/link/tls/connect_certificate:{_s(folder / f'{cn}.pem')}",
        f"transport/link/tls/connect_private_key:{_s(folder / f'{cn}-key.pem')}",
    )))


def _link_up(session, timeout: float = 20) -> bool:
    """Whether a transport to another peer opens within ``timeout`` (event, not polling)."""
    import threading

    up = threading.Event()
    listener = session.info.declare_transport_events_listener(lambda ev: up.set(), history=True)
    try:
        return up.wait(timeout)
    finally:
        listener.undeclare()


def test_student_with_the_right_certificate_is_served(certs, secure_teacher, teacher_ledger, tmp_path):
    s = _student(certs, secure_teacher, "student-a")
    try:
        with Discovery(s, "lab") as d:
            d.wait_for(["teacher-1"], timeout=30)
        with Ledger(tmp_path / "student-a.ledger.db") as mine:
            link = ZenohTeacher(s, "lab", "teacher-1", requester="student-a", timeout=10,
                                ledger=mine)
            assert link.card().robot_id == "teacher-1"
            res = link.transfer(load_questioner("rr"), Budget(max_questions=200, kind="label"))
            assert res.ok, res.error_message
            # the ACL lets the delivery receipt through: the teacher's row is delivered, not
            # "sent, not acknowledged" (the receipt is answered before transfer() returns)
            tid = res.transfer_id
            assert res.receipt == "acknowledged", res.receipt
            assert teacher_ledger.state(tid, "teacher").outcome == "delivered"
            rec = reconcile(teacher_ledger, mine)
            assert (rec.ok, rec.matched, rec.unacknowledged) == (True, 1, ())
        # the ACL passes only keys bound to the certificate's name; the bare key is refused
        # before the teacher sees it (nothing comes back), and so is another student's key
        bare = ZenohTeacher(s, "lab", "teacher-1", requester="student-a", timeout=3,
                            bind_requester=False)
        with pytest.raises(PeerUnavailable):
            bare.card()
        with pytest.raises(PeerUnavailable):
            ZenohTeacher(s, "lab", "teacher-1", requester="student-b", timeout=3).card()
    finally:
        s.close()


def test_student_outside_the_acl_cannot_query(certs, secure_teacher):
    s = _student(certs, secure_teacher, "student-b")  # a valid certificate, not in the ACL
    try:
        assert _link_up(s), "the TLS link itself must be up (only the ACL denies)"
        link = ZenohTeacher(s, "lab", "teacher-1", requester="student-b", timeout=3)
        with pytest.raises(PeerUnavailable):
            link.localize(np.zeros((1, 100), np.float32))
    finally:
        s.close()


def test_impostor_certificate_cannot_connect(certs, secure_teacher):
    s = _student(certs, secure_teacher, "impostor", ca=certs / "ca.pem")  # signed by rogue-ca
    try:
        assert not _link_up(s, timeout=3)
        with Discovery(s, "lab") as d, pytest.raises(PeerUnavailable, match="no liveliness"):
            d.wait_for(["teacher-1"], timeout=3)
        with pytest.raises(PeerUnavailable):
            ZenohTeacher(s, "lab", "teacher-1", requester="student-a", timeout=2).card()
    finally:
        s.close()


def test_policy_requires_bound_keys_even_without_acl():
    """Where no ACL filters keys, the teacher's own policy still refuses unbound requests."""
    from owdl_mesh.mesh import PolicyConfig

    from mesh_peers import endpoint, session

    port = free_port()
    with session(listen=[endpoint(port)]) as ts, session(connect=[endpoint(port)]) as ss:
        pol = BudgetPolicy(PolicyConfig(require_bound=True, allow=["s1"]))
        with TeacherPeer(ts, fleet="lab", robot_id="t", model=prototype_model(), caps=CAPS,
                         runner=InProcessRunner(), middlewares=[pol]), Discovery(ss, "lab") as d:
            d.wait_for(["t"])
            with pytest.raises(AccessDenied, match="requires the requester id"):
                ZenohTeacher(ss, "lab", "t", requester="s1", bind_requester=False).card()
            with pytest.raises(AccessDenied, match="not allowed"):
                ZenohTeacher(ss, "lab", "t", requester="s2").card()
            assert ZenohTeacher(ss, "lab", "t", requester="s1").card().robot_id == "t"
