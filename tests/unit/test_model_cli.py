"""`owdl model train` / `owdl model info`: model files from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from owdl_mesh.cli.main import main
from owdl_mesh.localizers.mlp import MLPLocalizer


def test_train_on_a_world_session_then_info(tmp_path, capsys):
    out, views = tmp_path / "t1.pt", tmp_path / "t1-views.npz"
    assert main(["model", "train", "--world", "tiny", "--classes", "3,7", "--epochs", "3",
                 "--out", str(out), "--views-out", str(views), "--format", "json"]) == 0
    trained = json.loads(capsys.readouterr().out)
    m = MLPLocalizer.load(out)
    assert trained["classes"] == [3, 7] == list(m.meta.classes)
    assert trained["lineage"] == ["supervised"] and trained["session"] == m.meta.session
    with np.load(views) as z:
        assert set(np.unique(z["cls"])) == {3, 7} and z["x"].shape[1] == m.n_inputs
    assert main(["model", "info", str(out), "--format", "json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {k: info[k] for k in ("classes", "hidden", "kinds")} == {
        "classes": [3, 7], "hidden": 1024, "kinds": ["probs", "ranks", "label"]}
    assert main(["model", "info", str(out)]) == 0
    assert "lineage     supervised" in capsys.readouterr().out


def test_train_on_your_own_features_file(tmp_path, capsys):
    rng = np.random.default_rng(0)
    feats = tmp_path / "mine.npz"
    np.savez(feats, x=rng.random((40, 100)).astype(np.float32), cls=np.repeat([5, 9], 20))
    out = tmp_path / "m.pt"
    assert main(["model", "train", "--features", str(feats), "--classes", "9", "--hidden", "32",
                 "--epochs", "2", "--out", str(out)]) == 0
    assert list(MLPLocalizer.load(out).meta.classes) == [9]


@pytest.mark.parametrize("argv,msg", [
    (["--world", "tiny", "--classes", "3,999"], "no views of class"),
    (["--world", "tiny", "--session", "1999-01-01"], "no session"),
    (["--world", "tiny", "--classes", "a,b"], "comma-separated"),
    (["--features", "missing.npz"], "does not exist"),
])
def test_train_refuses_bad_input_with_one_line(tmp_path, capsys, argv, msg):
    assert main(["model", "train", *argv, "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize("content, why", [
    (b"# owdl_mesh\n\nA robot that arrives somewhere new", "it is not a PyTorch archive at all"),
    (None, "it holds Python objects besides tensors"),
])
def test_a_file_that_is_not_a_model_says_so_with_its_path(tmp_path, capsys, monkeypatch, content, why):
    """`--model README.md` answered with PyTorch's advice to set weights_only=False (issue 25)."""
    import torch

    monkeypatch.chdir(tmp_path)
    if content is None:
        torch.save({"format": "owdl.model", "state": object}, tmp_path / "README.md")
    else:
        (tmp_path / "README.md").write_bytes(content)
    assert main(["model", "info", "README.md"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"owdl: error [model]: README.md ({tmp_path / 'README.md'}) is not an owdl "
                          f"model file: {why}"), err
    assert "owdl model train" in err and "weights_only" not in err and len(err.splitlines()) == 1
