"""`owdl localize IMAGE… --from ROBOT`: the front end here, the teacher's localize over Zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from owdl_mesh.cli.main import main
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.world import tiny_world

from mesh_peers import FLEET, TeacherProcess, endpoint, free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def test_localize_images_through_a_teacher_matches_the_model_file_and_the_world(tmp_path, capsys):
    world = tiny_world()
    s = world.test_session
    index = [0, 37, 100, 201]
    paths = []
    for i in index:
        p = tmp_path / f"view{i}.png"
        Image.fromarray(world.image(s, i, style="flat")).save(p)
        paths.append(str(p))
    model = tmp_path / "t1.pt"
    assert main(["model", "train", "--world", "tiny", "--classes", "0,2,5,8,11", "--epochs", "5",
                 "--out", str(model)]) == 0
    capsys.readouterr()
    local = ["localize", *paths, "--world", "tiny", "--segmenter", "palette", "--top", "3",
             "--format", "json"]
    assert main([*local, "--model", str(model)]) == 0
    mine = json.loads(capsys.readouterr().out)
    # the places are the model's own answer to the world's features of these views
    want = MLPLocalizer.load(model).probs(world.features(s).x[index])
    for row, p in zip(mine["images"], want):
        assert [pl["place"] for pl in row["places"]] == np.argsort(-p, kind="stable")[:3].tolist()
        np.testing.assert_allclose([pl["score"] for pl in row["places"]], np.sort(p)[::-1][:3], atol=1e-5)
    port = free_port()
    with TeacherProcess("t1", port, tmp_path / "t1.db", model=str(model)) as t:
        zenoh = ["--fleet", FLEET, "-e", endpoint(port), "--no-multicast-scouting"]
        assert main([*local, "--from", "t1", *zenoh]) == 0
        theirs = json.loads(capsys.readouterr().out)
        assert main(["localize", paths[0], "--from", "t1", "--world", "tiny", "--segmenter", "palette",
                     *zenoh]) == 0
        text = capsys.readouterr().out
        assert t.proc.poll() is None
    assert theirs["answered_by"] == "teacher t1" and theirs["kind"] == "probs"
    for a, b in zip(theirs["images"], mine["images"]):
        assert [pl["place"] for pl in a["places"]] == [pl["place"] for pl in b["places"]]
        np.testing.assert_allclose([pl["score"] for pl in a["places"]],
                                   [pl["score"] for pl in b["places"]], atol=1e-5)
    assert "teacher t1 answered 1 image(s)" in text and "rank place   score" in text


def test_localize_refuses_a_teacher_of_another_feature_space(tmp_path, capsys):
    """Same shape, other space: a model of 16 places whose features came from another
    embedding (its file says so) is refused before any question, as is a card with no
    digest; the teacher keeps serving."""
    world = tiny_world()
    p = tmp_path / "v.png"
    Image.fromarray(world.image(world.test_session, 3, style="flat")).save(p)
    f = world.features(world.training_sessions[0])
    np.savez(tmp_path / "own.npz", x=f.x, cls=f.cls)
    other = "fs1-" + "0" * 32
    model = tmp_path / "other.pt"
    assert main(["model", "train", "--features", str(tmp_path / "own.npz"), "--feature-space", other,
                 "--hidden", "32", "--epochs", "2", "--out", str(model)]) == 0
    capsys.readouterr()
    args = ["localize", str(p), "--world", "tiny", "--segmenter", "palette"]
    port = free_port()
    with TeacherProcess("t1", port, tmp_path / "t1.db", model=str(model)) as t:
        rc = main([*args, "--from", "t1", "--fleet", FLEET, "-e", endpoint(port), "--no-multicast-scouting"])
        assert t.proc.poll() is None
    assert rc == 2
    err = capsys.readouterr().err
    assert f"owdl: error [trust.feature_space]: teacher t1 answers in feature space {other}" in err
    assert world.feature_space in err and "refused before asking" in err
    # a card with no digest (a prototype teacher) is refused too
    port = free_port()
    with TeacherProcess("t2", port, tmp_path / "t2.db", model="prototype:0:1,2,3") as t:
        rc = main([*args, "--from", "t2", "--fleet", FLEET, "-e", endpoint(port), "--no-multicast-scouting"])
        assert t.proc.poll() is None
    assert rc == 2
    assert "teacher t2 answers in feature space none declared" in capsys.readouterr().err
    # and the robot's own model file, when it records another space
    assert main([*args, "--model", str(model)]) == 2
    assert f"model {model} answers in feature space {other}" in capsys.readouterr().err


def test_localize_input_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    assert main(["localize", str(bad), "--model", "m.pt", "--world", "tiny", "--segmenter", "palette"]) == 2
    assert "owdl: error [data.image]: image " in capsys.readouterr().err
    assert main(["localize", str(tmp_path / "none.png"), "--model", "m.pt", "--segmenter", "palette"]) == 2
    assert "does not exist" in capsys.readouterr().err
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "ok.png")
    assert main(["localize", str(tmp_path / "ok.png"), "--model", str(tmp_path / "m.pt"),
                 "--world", "tiny", "--segmenter", "palette"]) == 2
    assert "model file" in capsys.readouterr().err
    assert main(["localize", str(tmp_path / "ok.png"), "--model", "m.pt", "--world", "tiny",
                 "--segmenter", "nosuch"]) == 2
    assert "owdl: error [segmenter]: unknown segmenter 'nosuch'" in capsys.readouterr().err


def test_a_model_with_more_places_than_the_world_prints_them_without_a_centre(tmp_path, capsys):
    """A model file made from one's own features (100 classes) that declares the world's
    feature space: its places beyond the grid are printed, without a cell centre."""
    world = tiny_world()
    p = tmp_path / "v.png"
    Image.fromarray(world.image(world.test_session, 3, style="flat")).save(p)
    f = world.features(world.training_sessions[0])
    np.savez(tmp_path / "own.npz", x=f.x, cls=f.cls)
    model = tmp_path / "m.pt"
    assert main(["model", "train", "--features", str(tmp_path / "own.npz"), "--feature-space",
                 world.feature_space, "--hidden", "32", "--epochs", "1", "--out", str(model)]) == 0
    capsys.readouterr()
    assert main(["localize", str(p), "--model", str(model), "--world", "tiny", "--segmenter", "palette",
                 "--top", "100", "--format", "json"]) == 0
    places = json.loads(capsys.readouterr().out)["images"][0]["places"]
    assert len(places) == 100
    assert all((pl["x"] is None) == (pl["place"] >= 16) for pl in places)
    assert main(["localize", str(p), "--model", str(model), "--world", "tiny", "--segmenter", "palette",
                 "--top", "100"]) == 0
    assert "       -        -" in capsys.readouterr().out
