"""A model made by `owdl model train` is served by `owdl peer teacher --model` and sells samples."""

from __future__ import annotations

import pytest

from owdl_mesh.cli.main import main
from owdl_mesh.mesh import Discovery, ZenohTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.questioner import load_questioner

from mesh_peers import FLEET, TeacherProcess, endpoint, free_port, session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_trained_model_file_serves_a_transfer(tmp_path, capsys):
    model = tmp_path / "t1.pt"
    assert main(["model", "train", "--world", "tiny", "--classes", "2,5,8", "--epochs", "3",
                 "--out", str(model)]) == 0
    capsys.readouterr()
    port = free_port()
    with TeacherProcess("t1", port, tmp_path / "t1.db", model=str(model)) as t, \
            session(connect=[endpoint(port)]) as ss, Discovery(ss, FLEET) as disc:
        disc.wait_for(["t1"], timeout=30)
        link = ZenohTeacher(ss, FLEET, "t1", requester="s", timeout=30)
        card = link.card()
        assert card.classes == (2, 5, 8) and card.n_inputs == 16
        r = link.transfer(load_questioner("rr"), Budget(max_questions=500, max_per_class=3,
                                                        max_total=30))
        assert t.proc.poll() is None
    assert r.ok, r.error_message
    assert set(r.samples.per_class_counts()) <= {2, 5, 8} and len(r.samples) > 0
