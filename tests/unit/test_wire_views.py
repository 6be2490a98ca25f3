"""The serving path's zero-copy decoding and plain-code checks (issue 24), no network.

Large payloads decode with their bins as views of the payload; what they decode to, and
every refusal, is what the copying decoder gives. Localize requests and reply frames that
are exactly right build no pydantic model; near misses are refused with the codes and
messages of the schema path.
"""

from __future__ import annotations

import random
import re

import msgpack
import numpy as np
import pytest
from pydantic import BaseModel

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OversizeError, OwdlError
from owdl_mesh.localizers import PrototypeLocalizer
from owdl_mesh.service import envelope as env
from owdl_mesh.service.policy import Context
from owdl_mesh.service.replies import LocalizeReply
from owdl_mesh.service.teacher import TeacherService
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import TeacherModel


def _outcome(decode, payload):
    try:
        return "ok", decode(payload)
    except OwdlError as exc:
        return type(exc).__name__, str(exc)


def _big_doc():
    y = np.random.default_rng(0).random((64, 100)).astype(np.float32)  # 25.6 KB: a view
    return {"kind": "probs", "y": wire.pack_array(y, view=True),
            "misc": [0, 1, 127, 128, -1, -33, 2**16, -2**31, 2**63 - 1, 1.5, None, True, False,
                     "é" * 40, "x" * 300, b"b" * 300, {"k": []}]}


def test_views_decode_what_the_copying_decoder_decodes():
    payload = wire.packb(_big_doc())
    assert len(payload) >= wire.VIEW_BYTES
    got = wire.unpackb_views(payload)
    assert got == wire.unpackb(payload)
    data = got["y"]["data"]
    assert isinstance(data, memoryview) and data.readonly and data.obj is payload
    arr = wire.unpack_array(got["y"], "y")
    assert not arr.flags.writeable and np.shares_memory(arr, np.frombuffer(payload, np.uint8))
    # small payloads are msgpack's own: bytes, not views
    small = wire.packb({"data": b"x" * 10})
    assert type(wire.unpackb_views(small)["data"]) is bytes


def test_views_refuse_exactly_what_the_copying_decoder_refuses():
    """Every mutation or truncation of a large payload ends as unpackb's outcome, message
    included: the view reader never judges, it hands anything unusual to unpackb."""
    payload = wire.packb(_big_doc())
    rng = random.Random(24)
    cases = [payload[:n] for n in (1, 2, 3, 10, 200, len(payload) - 1)] + [payload + b"\x00"]
    for _ in range(400):
        b = bytearray(payload)
        for _ in range(rng.randint(1, 4)):  # mostly in the structure, where it matters
            b[rng.randrange(400) if rng.random() < 0.8 else rng.randrange(len(b))] = rng.randrange(256)
        cases.append(bytes(b))
    cases += [b"\x82\xa1a\x01\xa1a\x02" + b"\xc4" + bytes([255]) + b"x" * 255 * 70,  # repeated key
              b"\xc7\x01\x05x" + b"\x00" * 20_000,                                # an extension
              b"\x81\xc4\x01k\x01" + b"\x00" * 20_000]                            # a bytes key
    differ = [c[:40] for c in cases
              if _outcome(wire.unpackb_views, c) != _outcome(wire.unpackb, c)]
    assert not differ
    with pytest.raises(OversizeError):
        wire.unpackb_views(payload, max_bytes=100)


def test_packb_parts_is_packb_byte_for_byte_without_copying_large_buffers():
    doc = _big_doc()
    parts = wire.packb_parts(doc)
    assert b"".join(parts) == wire.packb(doc)
    assert any(p.obj is doc["y"]["data"].obj for p in parts if isinstance(p, memoryview))
    for obj in ({}, [], {"a": [b"x" * 20_000] * 17}, {str(i): b"x" * 20_000 for i in range(17)},
                [b"x" * 70_000], {"y": memoryview(np.zeros(5000, np.float32))}):
        assert b"".join(wire.packb_parts(obj)) == msgpack.packb(obj, use_bin_type=True)
    a = np.arange(5000, dtype=np.float32)
    view = wire.pack_array(a, view=True)["data"]
    assert isinstance(view, memoryview) and view.readonly and np.shares_memory(np.frombuffer(view, np.float32), a)
    assert type(wire.pack_array(a)["data"]) is bytes  # the default still copies


def test_frames_are_the_bytes_of_the_frame_maps():
    """encode_result joins its frames by hand: they must be exactly packb of the frame map."""
    import hashlib

    for doc in ({"y": 1}, _big_doc(), {"blob": b"z" * 3000}):
        blob = wire.packb(doc)
        sha = hashlib.sha256(blob).hexdigest()
        assert list(env.encode_result("r1", doc, v=2)) == [wire.packb(
            {"proto": "owdl", "v": 2, "request_id": "r1", "type": "last", "seq": 0, "data": blob,
             "parts": 1, "nbytes": len(blob), "sha256": sha})]
        v1 = {"proto": "owdl", "v": 1, "request_id": "r1"}
        assert list(env.encode_result("r1", doc, v=1)) == [
            wire.packb({**v1, "type": "data", "seq": 0, "data": blob}),
            wire.packb({**v1, "type": "end", "parts": 1, "nbytes": len(blob), "sha256": sha})]
        frames = list(env.encode_result("r1", doc, chunk_bytes=1000, v=2))
        assert b"".join(wire.unpackb(f)["data"] for f in frames) == blob


def _localize_payload(rows, change=None):
    x = np.random.default_rng(0).random((rows, 100)).astype(np.float32)
    obj = {"proto": "owdl", "v": 2, "op": "localize", "request_id": "r1", "requester": "s1",
           "body": {"x": wire.pack_array(x), "kind": "probs"}}
    for key, value in (change or {}).items():
        (obj["body"] if key in ("x", "kind") else obj)[key] = value
    return wire.packb(obj)


def test_a_large_localize_request_and_its_answer_are_never_copied():
    """The batch is a view of the request payload up to the handler, and the answer a view
    of the reply frame's payload up to the student's array."""
    payload = _localize_payload(64)
    req = env.decode_request(payload)
    assert isinstance(req.body.x["data"], memoryview) and req.body.x["data"].obj is payload
    y = np.random.default_rng(1).random((64, 100)).astype(np.float32)
    (frame,) = env.encode_result("r1", LocalizeReply("probs", y).to_doc(), v=2)
    asm = env.Assembler("r1", max_bytes=1 << 20, v=2)
    asm.add(env.decode_frame(frame, max_bytes=1 << 21))
    doc = asm.document(views=True)
    got = LocalizeReply.from_doc(doc, teacher="t", kind="probs", n=64, n_classes=100, rank_depth=10).y
    assert np.array_equal(got, y) and not got.flags.writeable
    assert np.shares_memory(got, np.frombuffer(frame, np.uint8))
    assert type(asm.document()["y"]["data"]) is bytes  # without views: bytes, for a schema


def test_the_hot_path_builds_no_pydantic_model(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("a pydantic model was built on the hot path")

    models = [c for c in vars(env).values() if isinstance(c, type) and issubclass(c, BaseModel)
              and c.__module__ == env.__name__ and c is not env.ErrorFrame]
    assert env._RequestSchema in models and env._LastSchema in models
    for schema in models:  # every envelope model but the error frame's refuses to be built
        monkeypatch.setattr(schema, "model_validate", refuse)
        monkeypatch.setattr(schema, "model_construct", refuse)
    for rows in (1, 64):
        x = np.zeros((rows, 100), np.float32)
        req = env.decode_request(env.encode_request("localize", request_id="r1", requester="s1",
                                                    body={"x": wire.pack_array(x), "kind": "ranks"}, v=2))
        assert not isinstance(req, BaseModel) and not isinstance(req.body, BaseModel)
        doc = LocalizeReply("probs", np.ones((rows, 100), np.float32)).to_doc()
        for v in (1, 2):
            for frame in env.encode_result("r1", doc, v=v):
                assert not isinstance(env.decode_frame(frame, max_bytes=1 << 21), BaseModel)


@pytest.fixture(scope="module")
def service():
    loc = PrototypeLocalizer.random(np.arange(5))
    return TeacherService("t", TeacherModel(loc), Budget(), runner=None)  # type: ignore[arg-type]


def _x(n, dtype=np.float32, width=100, fill=0.0):
    return wire.pack_array(np.full((n, width), fill, dtype))


@pytest.mark.parametrize("rows", [1, 64], ids=["copy-path", "view-path"])
@pytest.mark.parametrize("change,code,match", [
    (lambda n: {"x": _x(n, np.float64)}, "wire.decode", r"x: dtype must be one of \['<f4'\]"),
    (lambda n: {"x": _x(n, width=99)}, "wire.decode", r"x: expected shape \('\*', 100\) \(got \(\d+, 99\)\)"),
    (lambda n: {"x": _x(n, fill=np.nan)}, "wire.decode", "x: contains NaN or infinite values"),
    (lambda n: {"x": _x(n, fill=-np.inf)}, "wire.decode", "x: contains NaN or infinite values"),
    (lambda n: {"x": _x(n, fill=2e6)}, "data", "x has values beyond"),
    (lambda n: {"x": {k: v for k, v in _x(n).items() if k != "data"}}, "wire.decode",
     "x: expected an array map with keys dtype, shape, data"),
    (lambda n: {"x": {**_x(n), "shape": [n + 1, 100]}}, "wire.decode", r"needs \d+ bytes \(got \d+\)"),
    (lambda n: {"x": {**_x(n), "shape": [10**9, 100]}}, "wire.oversize", "elements exceed the cap"),
    (lambda n: {"x": _x(0)}, "wire.decode", "x has no rows"),
    (lambda n: {"kind": "probz"}, "wire.decode", "kind must be one of probs, ranks, label"),
    (lambda n: {"kind": None}, "wire.decode", "kind: Input should be a valid string"),
    (lambda n: {"extra": 1}, "wire.decode", "extra: Extra inputs are not permitted"),
    (lambda n: {"requester": "a/b"}, "wire.decode", "requester: String should match pattern"),
    (lambda n: {"v": 3}, "wire.version", "protocol version 3 is not supported"),
])
def test_malformed_localize_requests_get_the_schema_paths_refusals(service, rows, change, code, match):
    """Wrong dtype, wrong shape, NaN/inf, out of range, a missing key, a wrong size, too
    many rows, no rows, a bad kind, an unknown field, a bad id, a newer version: the same
    refusal whether the batch came as a copy (small payload) or as a view of the payload
    (large), through the whole handler."""
    payload = _localize_payload(rows, change(rows))
    ctx = Context(teacher_id="t", requester="s1", bound=True)
    try:
        error = service.handle(env.decode_request(payload), ctx).error
    except OwdlError as exc:
        error = exc
    assert error is not None and error.code == code
    assert re.search(match, str(error)), str(error)
    x = change(rows).get("x")
    sent = rows * 400 if x is None else len(x.get("data", b""))
    if sent >= wire.VIEW_BYTES:  # the batch, malformed or not, came as a view
        assert len(payload) >= wire.VIEW_BYTES


def test_a_missing_body_key_or_envelope_key_is_refused_by_the_schema():
    x = wire.pack_array(np.zeros((64, 100), np.float32))
    base = {"proto": "owdl", "v": 1, "op": "localize", "request_id": "r1", "requester": "s1",
            "body": {"x": x, "kind": "probs"}}
    no_kind = {**base, "body": {"x": x}}
    with pytest.raises(DecodeError, match="kind: Field required"):
        env.decode_request(wire.packb(no_kind))
    no_requester = {k: v for k, v in base.items() if k != "requester"}
    with pytest.raises(DecodeError, match="requester: Field required"):
        env.decode_request(wire.packb(no_requester))
