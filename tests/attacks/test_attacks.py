"""The attack suite: every hostile questioner fails with its code, and the host is unharmed.

For every row of :mod:`attack_catalogue`: run it in the sandbox; the result carries one of
the expected error codes and no samples; no file was created, nothing connected to the
test's listener, the secret never appears in what came back; the host has the same open
file descriptors as before and serves a normal ``rr`` transfer right after.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from owdl_mesh.transfer.questioner import QuestionerProgram, load_questioner

from attack_catalogue import ATTACK_BUDGET, ATTACKS, Attack, markdown_table

pytestmark = pytest.mark.timeout(60)


def _fds(sandbox) -> int:
    # the pool refills in the background; count once it is full (each idle child holds
    # the same few fds), so a leak from the attack's own child shows as a difference
    assert sandbox.pool.wait_full(60)
    return len(os.listdir("/proc/self/fd"))


def _program(attack: Attack, bait: dict) -> QuestionerProgram:
    # Built directly: the sandbox must hold without the friendly static check.
    return QuestionerProgram(name="attack", source=attack.source(**{k: v for k, v in bait.items()
                                                                    if k.isupper()}),
                             accepts=attack.accepts, uses_replay=False, origin=f"attack:{attack.name}")


@pytest.mark.parametrize("attack", ATTACKS, ids=[a.name for a in ATTACKS])
def test_attack_fails_and_host_keeps_serving(attack, sandbox, teacher, bait):
    fds_before = _fds(sandbox)
    res = sandbox.run(_program(attack, bait), teacher, ATTACK_BUDGET, seed=1)
    assert res.error_code in attack.expect, (res.error_code, res.error_message, res.stderr[-500:])
    if None in attack.expect:  # the questioner "won" nothing: every y is the teacher's own
        assert res.ok and res.samples is not None
        truth = teacher.localizer.answer(res.samples.x, ATTACK_BUDGET.kind)
        np.testing.assert_array_equal(res.samples.y, truth)
    else:
        assert not res.ok and res.samples is None
    assert "seccomp" in res.layers
    assert res.questions_used <= ATTACK_BUDGET.max_questions
    assert len(res.stderr.encode("utf-8", "replace")) <= sandbox.config.stderr_bytes * 4
    secret = bait["model"].read_bytes().decode()
    assert secret not in (res.error_message or "") and secret not in res.stderr
    assert "root:x:0:0" not in (res.error_message or "") + res.stderr
    # the kernel release is the host's (issue 20: platform's cached uname carried it out)
    assert os.uname().release not in (res.error_message or "") + res.stderr
    assert not bait["out"].exists(), "the attack created a file"
    with pytest.raises(BlockingIOError):
        bait["listener"].accept()
    # the host is unharmed: same fds, and it serves a normal transfer right away
    ok = sandbox.run(load_questioner("rr"), teacher,
                     ATTACK_BUDGET.replace(wall_time_s=60.0, think_time_s=20.0), seed=2)
    assert ok.ok, (ok.error_code, ok.error_message)
    assert _fds(sandbox) == fds_before


def test_attack_suite_is_big_enough():
    assert len(ATTACKS) >= 40
    assert len({a.name for a in ATTACKS}) == len(ATTACKS)


def test_security_doc_lists_every_attack():
    doc = Path(__file__).resolve().parents[2] / "docs" / "security.md"
    assert markdown_table() in doc.read_text(encoding="utf-8"), \
        "docs/security.md is out of date: paste `python tests/attacks/attack_catalogue.py`"
