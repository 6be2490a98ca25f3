"""docs/protocol.md is enough: a client written with plain zenoh + msgpack queries a teacher.

This module deliberately imports nothing from owdl_mesh: the teacher is an `owdl peer
teacher` child process, and everything this side does follows the spec's text.
"""

from __future__ import annotations

import hashlib
import json
import socket
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    led = tmp_path_factory.mktemp("plain") / "t.db"
    proc = subprocess.Popen(
        [sys.executable, "-m", "owdl_mesh.cli.main", "peer", "teacher", "--robot", "t1", "--fleet",
         "lab", "--model", "prototype:0:3,7,11,19", "--ledger", str(led), "--unsandboxed",
         "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = None
    try:
        assert json.loads(proc.stdout.readline())["event"] == "ready"
        session = zenoh.open(conf)
        # §3: wait for the liveliness token (a subscriber with history), never sleep
        seen = threading.Event()
        keys = []

        def on_token(sample):
            keys.append(str(sample.key_expr))
            seen.set()

        sub = session.liveliness().declare_subscriber("owdl/lab/*/alive", on_token, history=True)
        assert seen.wait(30)
        sub.undeclare()
        assert keys == ["owdl/lab/t1/alive"]
        yield session
    finally:
        if session is not None:
            session.close()
        proc.terminate()
        proc.wait(timeout=30)
        proc.stdout.close()


def array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def from_array(m: dict) -> np.ndarray:
    dt = np.dtype(m["dtype"])
    assert len(m["data"]) == int(np.prod(m["shape"])) * dt.itemsize
    return np.frombuffer(m["data"], dtype=dt).reshape(m["shape"])


def ask(session, op: str, body: dict, *, me: str = "plain", v: int = 1, timeout: float = 10,
        frames: list | None = None):
    """One request; returns ("ok", document) or ("error", frame) exactly as §5 (v1) and §5.1
    (v2) say. ``frames`` collects the type of every reply frame."""
    rid = uuid.uuid4().hex
    req = {"proto": "owdl", "v": v, "op": op, "request_id": rid, "requester": me, "body": body}
    parts, end, err = {}, None, None
    closing = "end" if v == 1 else "last"
    for r in session.get(f"owdl/lab/t1/{op}/{me}", payload=msgpack.packb(req), timeout=timeout,
                         consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            f = msgpack.unpackb(r.ok.payload.to_bytes())
            assert f["proto"] == "owdl" and f["v"] == v and f["request_id"] == rid
            assert end is None, "nothing may follow the closing frame"
            if frames is not None:
                frames.append(f["type"])
            if f["type"] == "data":
                assert set(f) == {"proto", "v", "request_id", "type", "seq", "data"}
                parts[f["seq"]] = f["data"]
            else:
                assert f["type"] == closing
                if closing == "last":  # §5.1: the last slice travels in the closing frame
                    assert set(f) == {"proto", "v", "request_id", "type", "seq", "data", "parts",
                                      "nbytes", "sha256"} and f["parts"] == f["seq"] + 1
                    parts[f["seq"]] = f["data"]
                end = f
        else:
            raw = r.err.payload.to_bytes()
            assert raw != b"Timeout", "no end marker before the deadline"
            err = msgpack.unpackb(raw)
            assert err["type"] == "error" and err["v"] in (1, v)
            if frames is not None:
                frames.append("error")
    if err is not None:
        return "error", err
    assert end is not None, "a stream without end marker is never success"
    blob = b"".join(parts[i] for i in range(end["parts"]))
    assert len(blob) == end["nbytes"] and hashlib.sha256(blob).hexdigest() == end["sha256"]
    return "ok", msgpack.unpackb(blob)


def test_card_localize_transfer_by_the_spec(teacher):
    status, card = ask(teacher, "card", {})
    assert status == "ok" and card["robot_id"] == "t1" and card["protocol_version"] == 1
    assert card["classes"] == [3, 7, 11, 19] and "probs" in card["kinds"]

    x = np.zeros((3, card["n_inputs"]), np.float32)
    x[np.arange(3), [0, 5, 9]] = 1.0
    status, doc = ask(teacher, "localize", {"x": array(x), "kind": "probs"})
    assert status == "ok" and doc["kind"] == "probs"
    y = from_array(doc["y"])
    assert y.shape == (3, card["n_classes"]) and np.allclose(y.sum(axis=1), 1, atol=1e-5)
    assert set(np.argmax(y, axis=1).tolist()) <= set(card["classes"])

    source = (ROOT / "protocols" / "rr.py").read_text()
    status, res = ask(teacher, "transfer", {"transfer_id": "plain-1", "questioner_source": source,
                                            "budget": {"max_questions": 300, "max_per_class": 4,
                                                       "kind": "label"}, "seed": 1})
    assert status == "ok" and res["ok"], res.get("error_message")
    assert res["sha256"] == hashlib.sha256(source.encode()).hexdigest()
    assert res["granted"]["max_per_class"] == 4 and res["questions_used"] <= 300
    assert len(res["samples"]) == res["reply_bytes"]
    ss = msgpack.unpackb(res["samples"])
    assert ss["format"] == "owdl.sampleset" and ss["codec"] == "plain" and ss["kind"] == "label"
    cls = from_array(ss["cls"])
    assert from_array(ss["x"]).shape == (ss["n"], 100) and from_array(ss["y"]).shape == (ss["n"],)
    counts = {str(c): int(n) for c, n in zip(*np.unique(cls, return_counts=True))}
    assert counts == res["per_class"] and max(counts.values()) <= 4


def test_wire_v2_by_the_spec(teacher):
    """§5.1: to a teacher whose card lists wire2, v2 requests; a small answer is one frame."""
    status, card = ask(teacher, "card", {})
    assert status == "ok" and "wire2" in card["features"]
    seen: list = []
    x = np.zeros((2, card["n_inputs"]), np.float32)
    x[[0, 1], [1, 4]] = 1.0
    status, doc = ask(teacher, "localize", {"x": array(x), "kind": "probs"}, v=2, frames=seen)
    assert status == "ok" and seen == ["last"]
    y = from_array(doc["y"])
    assert y.shape == (2, card["n_classes"]) and np.allclose(y.sum(axis=1), 1, atol=1e-5)
    # the same answer as in v1 (the model is deterministic)
    status, doc1 = ask(teacher, "localize", {"x": array(x), "kind": "probs"})
    assert status == "ok" and np.array_equal(from_array(doc1["y"]), y)
    seen.clear()
    source = (ROOT / "protocols" / "rr.py").read_text()
    status, res = ask(teacher, "transfer", {"transfer_id": "plain-v2", "questioner_source": source,
                                            "budget": {"max_questions": 200, "max_per_class": 2,
                                                       "kind": "label"}, "seed": 2}, v=2, frames=seen)
    assert status == "ok" and res["ok"] and seen == ["last"], res.get("error_message")
    seen.clear()  # an error in a v2 stream: the same error frame
    status, err = ask(teacher, "localize", {"x": array(np.full((1, 100), np.nan, np.float32)),
                                            "kind": "probs"}, v=2, frames=seen)
    assert status == "error" and err["code"] == "wire.decode" and seen == ["error"]


def test_error_frames_by_the_spec(teacher):
    status, err = ask(teacher, "card", {}, v=3)
    assert status == "error" and err["code"] == "wire.version"
    status, err = ask(teacher, "localize", {"x": array(np.full((1, 100), np.nan, np.float32)),
                                            "kind": "probs"})
    assert status == "error" and err["code"] == "wire.decode" and "NaN" in err["message"]
    # an empty reply list is not success: nobody serves this robot
    replies = list(teacher.get("owdl/lab/nobody/card/plain", timeout=2,
                               consolidation=zenoh.ConsolidationMode.NONE))
    assert replies == []
