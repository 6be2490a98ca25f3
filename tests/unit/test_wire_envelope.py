"""Mesh envelopes and reply streams, no network: round trips, strictness, reassembly checks."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from pydantic import BaseModel

from owdl_mesh import wire
from owdl_mesh.errors import DecodeError, OversizeError, VersionError
from owdl_mesh.mesh import keys
from owdl_mesh.service.envelope import (
    Assembler,
    TransferBody,
    decode_frame,
    decode_request,
    encode_request,
    encode_result,
    error_frame,
)


def test_request_round_trip_per_op():
    x = np.ones((2, 100), np.float32)
    r = decode_request(encode_request("localize", request_id="r1", requester="s1",
                                      body={"x": wire.pack_array(x), "kind": "ranks"}))
    assert r.op == "localize" and r.body.kind == "ranks"
    r = decode_request(encode_request("transfer", request_id="r2", requester="s1",
                                      body={"transfer_id": "t", "questioner_source": "src",
                                            "budget": {"max_per_class": 3}, "params": {"a": 1.5}}))
    assert isinstance(r.body, TransferBody) and r.body.budget.max_per_class == 3
    assert r.body.budget.max_questions == 10_000 and r.body.params == {"a": 1.5}


@pytest.mark.parametrize("mutate,exc,match", [
    (lambda o: o.update(v=3), VersionError, "version 3"),
    (lambda o: o.update(v=True), DecodeError, "v must be an integer"),
    (lambda o: o.update(proto="x"), DecodeError, "proto"),
    (lambda o: o.update(op="delete"), DecodeError, "op must be"),
    (lambda o: o.update(extra=1), DecodeError, "extra"),
    (lambda o: o.update(requester="a/b"), DecodeError, "requester"),
    (lambda o: o.update(request_id=""), DecodeError, "request_id"),
    (lambda o: o.update(request_id=7), DecodeError, "request_id"),
    (lambda o: o["body"].update(budget={"kind": "smell"}), DecodeError, "kind"),
    (lambda o: o["body"].update(budget={"max_total": 0}), DecodeError, "max_total"),
    (lambda o: o["body"].update(seed=-1), DecodeError, "seed"),
    (lambda o: o["body"].update(params={"p": [1, 2]}), DecodeError, "params"),
    (lambda o: o["body"].pop("questioner_source"), DecodeError, "questioner_source"),
])
def test_request_strictness(mutate, exc, match):
    obj = {"proto": "owdl", "v": 1, "op": "transfer", "request_id": "r", "requester": "s",
           "body": {"transfer_id": "t", "questioner_source": "x", "budget": {}}}
    mutate(obj)
    with pytest.raises(exc, match=match):
        decode_request(msgpack.packb(obj))


def test_request_size_cap_before_parsing():
    with pytest.raises(OversizeError):
        decode_request(b"\x90" * 100, max_bytes=10)
    with pytest.raises(DecodeError, match="no payload"):
        decode_request(None)


def _frames(doc, chunk):
    return [decode_frame(f, max_bytes=1 << 20) for f in encode_result("r1", doc, chunk_bytes=chunk)]


def test_stream_reassembles_in_any_order():
    doc = {"blob": bytes(range(256)) * 40}
    frames = _frames(doc, 1000)
    assert len(frames) > 5 and frames[-1].type == "end"
    asm = Assembler("r1", max_bytes=1 << 20)
    for f in [*reversed(frames[:-1]), frames[-1]]:
        asm.add(f)
    assert asm.document() == doc


def test_stream_faults_are_detected():
    frames = _frames({"blob": b"x" * 5000}, 1000)
    asm = Assembler("r1", max_bytes=1 << 20)
    for f in frames[1:]:
        asm.add(f)  # first slice lost
    with pytest.raises(DecodeError, match="data frames"):
        asm.document()
    asm = Assembler("r1", max_bytes=1 << 20)
    asm.add(frames[0])
    with pytest.raises(DecodeError, match="twice"):
        asm.add(frames[0])
    asm = Assembler("r1", max_bytes=2000)
    with pytest.raises(OversizeError):
        for f in frames:
            asm.add(f)
    with pytest.raises(DecodeError, match="request"):
        Assembler("other", max_bytes=1 << 20).add(frames[0])
    asm = Assembler("r1", max_bytes=1 << 20)
    with pytest.raises(DecodeError, match="no end"):
        asm.document()


def test_tampered_slice_fails_the_checksum():
    frames = _frames({"blob": b"x" * 3000}, 1000)
    bad = dataclasses.replace(frames[1], data=b"y" * 1000)
    asm = Assembler("r1", max_bytes=1 << 20)
    for f in [frames[0], bad, *frames[2:]]:
        asm.add(f)
    with pytest.raises(DecodeError, match="sha256"):
        asm.document()


def _frames_v2(doc, chunk):
    return [decode_frame(f, max_bytes=1 << 20) for f in encode_result("r1", doc, chunk_bytes=chunk, v=2)]


def test_wire_v2_closes_the_stream_with_its_last_slice():
    """Issue 24: a document of one slice is one frame; more slices end with a ``last`` one."""
    small = {"y": b"x" * 100}
    (only,) = _frames_v2(small, 1000)
    assert only.type == "last" and only.v == 2 and only.seq == 0 and only.parts == 1
    asm = Assembler("r1", max_bytes=1 << 20, v=2)
    asm.add(only)
    assert asm.end is only and asm.document() == small
    doc = {"blob": bytes(range(256)) * 40}
    frames = _frames_v2(doc, 1000)
    assert [f.type for f in frames] == ["data"] * (len(frames) - 1) + ["last"]
    assert len(frames) == len(_frames(doc, 1000)) - 1  # v1: one frame more, its end frame
    asm = Assembler("r1", max_bytes=1 << 20, v=2)
    for f in [*reversed(frames[:-1]), frames[-1]]:
        asm.add(f)
    assert asm.document() == doc
    # an empty-ish document is still one last frame (parts >= 1)
    (one,) = _frames_v2({}, 1000)
    assert one.parts == 1 and one.nbytes == 1


def test_wire_v2_stream_faults_are_detected():
    frames = _frames_v2({"blob": b"x" * 5000}, 1000)
    asm = Assembler("r1", max_bytes=1 << 20, v=2)
    asm.add(frames[-1])  # the last frame first: its earlier slices are missing
    with pytest.raises(DecodeError, match="data frames"):
        asm.document()
    with pytest.raises(DecodeError, match="after the end"):
        asm.add(frames[0])
    with pytest.raises(DecodeError, match="v2 last frame in the reply to a v1 request"):
        Assembler("r1", max_bytes=1 << 20).add(frames[-1])
    with pytest.raises(DecodeError, match="v1 end frame in the reply to a v2 request"):
        Assembler("r1", max_bytes=1 << 20, v=2).add(_frames({"a": 1}, 1000)[-1])
    bad = dataclasses.replace(frames[-1], data=b"y" * len(frames[-1].data))
    asm = Assembler("r1", max_bytes=1 << 20, v=2)
    for f in [*frames[:-1], bad]:
        asm.add(f)
    with pytest.raises(DecodeError, match="sha256"):
        asm.document()
    last = wire.unpackb(encode_result("r1", {"a": 1}, v=2).__next__())
    for change, match in [({"parts": 2}, "parts"), ({"v": 1}, "v"), ({"type": "end"}, "end frame is wire v1"),
                          ({"sha256": "ab"}, "sha256"), ({"extra": 1}, "extra")]:
        with pytest.raises(DecodeError, match=match):
            decode_frame(wire.packb({**last, **change}), max_bytes=1 << 20)
    # error frames of either version close a v2 stream (a teacher that could not read v answers v1)
    asm = Assembler("r1", max_bytes=1 << 20, v=2)
    asm.add(decode_frame(error_frame("r1", VersionError("nope")), max_bytes=4096))
    assert asm.error is not None and asm.error.code == "wire.version"
    assert decode_request(encode_request("card", request_id="r1", requester="s1", body={}, v=2)).v == 2


def test_error_frame_round_trip():
    f = decode_frame(error_frame("r1", VersionError("nope")), max_bytes=4096)
    assert f.type == "error" and f.code == "wire.version" and f.message == "nope"


def test_keys():
    assert keys.op_key("f", "t1", "card") == "owdl/f/t1/card"
    assert keys.op_key("f", "t1", "card", "s1") == "owdl/f/t1/card/s1"
    assert keys.queryable_key("f", "t1", "transfer") == "owdl/f/t1/transfer/**"
    assert keys.robot_of_alive("owdl/f/t9/alive") == "t9"
    assert keys.robot_of_alive("owdl/f/t9/card") is None
    assert keys.requester_of_key("owdl/f/t1/card/s1", "f", "t1", "card") == "s1"
    assert keys.requester_of_key("owdl/f/t1/card", "f", "t1", "card") is None
    from owdl_mesh.errors import ConfigError

    with pytest.raises(ConfigError):
        keys.requester_of_key("owdl/f/t1/card/a/b", "f", "t1", "card")
    with pytest.raises(ConfigError):
        keys.op_key("f", "t*", "card")


def test_hot_paths_build_what_the_schema_builds():
    """Localize requests and data/end/last frames are checked by plain code and build no
    pydantic model when exact; what they build equals what the schema path builds."""
    from owdl_mesh.service import envelope as env

    payload = env.encode_request("localize", request_id="r1", requester="s1",
                                 body={"x": wire.pack_array(np.zeros((2, 100), np.float32)), "kind": "ranks"})
    fast = env.decode_request(payload)
    obj = wire.unpackb(payload)
    assert env._fast_localize(obj) is not None  # the payload above takes the hot path
    schema = env._RequestSchema.model_validate({**obj, "body": env._LocalizeSchema.model_validate(obj["body"])})
    assert type(fast) is env.Request and type(fast.body) is env.LocalizeBody
    assert fast == env.Request(**{**schema.model_dump(), "body": env.LocalizeBody(**schema.body.model_dump())})
    for frame in [*env.encode_result("r1", {"y": b"x" * 10}),
                  *env.encode_result("r1", {"y": b"x" * 3000}, chunk_bytes=1000, v=2),
                  *env.encode_result("r1", {"y": b"x" * 40_000}, v=2)]:
        got = env.decode_frame(frame, max_bytes=1 << 20)
        assert not isinstance(got, BaseModel)
        schema_frame = env._SCHEMAS[got.type].model_validate(wire.unpackb(frame))
        assert {f.name: getattr(got, f.name) for f in dataclasses.fields(got)} == schema_frame.model_dump()
    # near misses go to the schema and get its message
    for bad, match in [({"seq": True}, "seq"), ({"seq": -1}, "seq"), ({"request_id": "a/b"}, "request_id"),
                       ({"extra": 1}, "extra")]:
        head = wire.unpackb(next(env.encode_result("r1", {"y": 1})))
        with pytest.raises(DecodeError, match=match):
            env.decode_frame(wire.packb({**head, **bad}), max_bytes=1 << 20)
    for body, match in [({"x": {}, "kind": "probz"}, "kind"), ({"x": [], "kind": "probs"}, "x")]:
        with pytest.raises(DecodeError, match=match):
            env.decode_request(wire.packb({**obj, "body": body}))


def test_ids_and_names_with_a_trailing_newline_are_refused():
    """Python's ``$`` matches before a final newline: every id/name check must be a full match."""
    from owdl_mesh.errors import ConfigError, QuestionerCheckError
    from owdl_mesh.service import envelope as env
    from owdl_mesh.transfer.questioner import QuestionerProgram

    with pytest.raises(ConfigError):
        keys.check_id("robot\n", "robot id")
    body = {"x": wire.pack_array(np.zeros((1, 100), np.float32)), "kind": "probs"}
    for field in ("request_id", "requester"):
        ids = {"request_id": "r1", "requester": "s1", field: "evil\n"}
        with pytest.raises(DecodeError, match=field):
            env.decode_request(wire.packb({"proto": "owdl", "v": 1, "op": "localize", **ids, "body": body}))
    src = 'NAME = "evil\\n"\nACCEPTS = ("probs",)\n\ndef run(teacher, rng):\n    return {"history": []}\n'
    with pytest.raises(QuestionerCheckError, match="NAME"):
        QuestionerProgram.from_source(src, origin="t.py")


def test_the_source_limit_is_one_unit_bytes_at_decode_and_at_check():
    """Issue 12 (spec): decode counted characters (256 Ki), the check bytes (256 KiB)."""
    from owdl_mesh.service import envelope as env
    from owdl_mesh.spec import MAX_SOURCE_BYTES

    def body(source):
        return {"transfer_id": "t", "questioner_source": source, "budget": {}}

    wide = "é" * (MAX_SOURCE_BYTES // 2 + 1)  # fewer characters than the limit, more bytes
    assert len(wide) < MAX_SOURCE_BYTES < len(wide.encode())
    with pytest.raises(DecodeError, match=f"larger than {MAX_SOURCE_BYTES} bytes"):
        env.decode_request(wire.packb({"proto": "owdl", "v": 1, "op": "transfer", "request_id": "r",
                                       "requester": "s", "body": body(wide)}))
    ok = "#" * (MAX_SOURCE_BYTES - 1)
    assert env.make_request("transfer", request_id="r", requester="s", body=body(ok)).op == "transfer"


@pytest.mark.parametrize("change,code,match", [
    ({"op": ["localize"]}, "wire.decode", "op must be one of"),
    ({"v": 1.0}, "wire.decode", "v must be an integer"),
    ({"v": True}, "wire.decode", "v must be an integer"),
    ({"v": 3}, "wire.version", "version 3 is not supported"),
    ({"v": None}, "wire.decode", "v must be an integer"),
])
def test_envelope_field_types_are_exact(change, code, match):
    """Issue 12 (spec): an op given as a list was an internal error; v = 1.0 was accepted."""
    from owdl_mesh.service import envelope as env

    obj = {"proto": "owdl", "v": 1, "op": "card", "request_id": "r", "requester": "s", "body": {}, **change}
    with pytest.raises(DecodeError if code == "wire.decode" else VersionError, match=match) as exc:
        env.decode_request(wire.packb(obj))
    assert exc.value.code == code
    no_v = {k: v for k, v in obj.items() if k != "v"}
    with pytest.raises(DecodeError, match="no protocol version"):
        env.decode_request(wire.packb(no_v))


def test_a_deeply_nested_value_is_a_decode_error_not_a_crash():
    """A 1,000-deep shape made the error message itself recurse (teacher internal error)."""
    from owdl_mesh.localizers import PrototypeLocalizer
    from owdl_mesh.service import LocalTeacher
    from owdl_mesh.service import envelope as env
    from owdl_mesh.service.policy import Context
    from owdl_mesh.transfer.budget import Budget
    from owdl_mesh.transfer.record import TeacherModel

    deep: list = []
    for _ in range(1000):
        deep = [deep]
    svc = LocalTeacher("t", TeacherModel(PrototypeLocalizer.random(np.arange(3))), Budget()).service
    for x in ({"dtype": "<f4", "shape": deep, "data": b""}, {"dtype": deep, "shape": [1, 100], "data": b""}):
        req = env.decode_request(wire.packb({"proto": "owdl", "v": 1, "op": "localize", "request_id": "r",
                                             "requester": "s", "body": {"x": x, "kind": "probs"}}))
        r = svc.handle(req, Context(teacher_id="t", requester="s", bound=True))
        assert r.error.code == "wire.decode" and len(str(r.error)) < 400


def test_a_map_that_repeats_a_key_is_refused():
    """``msgpack`` keeps the last of two equal keys silently; two readers could disagree."""
    repeated = b"\x82\xa1a\x01\xa1a\x02"  # {"a": 1, "a": 2}
    with pytest.raises(DecodeError, match="repeats key 'a'"):
        wire.unpackb(repeated)
    envelope = wire.packb({"proto": "owdl", "v": 1, "op": "card", "request_id": "r",
                           "requester": "s", "body": {}})
    evil = b"\x87" + envelope[1:] + b"\xa9requester\xa4evil"  # requester given twice
    with pytest.raises(DecodeError, match="repeats key 'requester'"):
        decode_request(evil)
