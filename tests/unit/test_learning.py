"""The continual-learning loop: every hook fires, failures keep the student, checkpoints, config."""

from __future__ import annotations

import numpy as np
import pytest

from owdl_mesh.errors import ConfigError
from owdl_mesh.learning import EVENTS, ContinualLearner, LearningConfig, evaluate
from owdl_mesh.localizers import PrototypeLocalizer, ReplayBuffer
from owdl_mesh.localizers.mlp import MLPLocalizer, SupervisedConfig
from owdl_mesh.perception.rrf import random_rr
from owdl_mesh.service import LocalTeacher
from owdl_mesh.transfer.budget import Budget
from owdl_mesh.transfer.record import TeacherModel

pytestmark = pytest.mark.usefixtures("one_torch_thread")


CFG = LearningConfig(hidden=64, epochs=4, batch_size=64, self_replay_per_class=20,
                     self_replay_question_factor=5)


def _world():
    rng = np.random.default_rng(0)
    protos = random_rr(rng, 12)

    def data(classes, n):
        c = np.repeat(classes, n)
        return np.clip(protos[c] + 0.02 * rng.random((len(c), 100)), 0, 1).astype(np.float32), c

    x0, c0 = data(np.arange(0, 4), 20)
    student = MLPLocalizer(hidden=64, seed=0)
    student.train_supervised(x0, c0, SupervisedConfig(epochs=10, batch_size=16), session="s0")
    teachers = []
    for i, cl in enumerate((np.arange(4, 8), np.arange(8, 12)), start=1):
        loc = PrototypeLocalizer(protos[cl], cl, 100, temperature=0.3)
        x, c = data(cl, 10)
        teachers.append(LocalTeacher(f"t{i}", TeacherModel(loc, ReplayBuffer.from_samples(x, c, 5)),
                                     Budget(max_questions=3000, max_per_class=20, max_total=500,
                                            max_replay_per_class=5), classes=cl))
    xt, ct = data(np.arange(12), 10)
    return student, teachers, (xt, ct)


def test_every_hook_of_the_loop_fires_in_order(tmp_path):
    student, teachers, test = _world()
    events = []
    learner = ContinualLearner(student, "entropy", Budget(max_questions=1000, max_per_class=5, max_total=500),
                               CFG, evaluation=test, checkpoint_dir=tmp_path, on_event=events.append)
    reports = learner.run(teachers)
    assert [r.ok for r in reports] == [True, True]
    for stage in (1, 2):
        assert [e.name for e in events if e.stage == stage] == list(EVENTS)
    # stage 2 replays what the stage-1 student knew and the teacher does not cover
    # (RR self-replay may miss a class the old student rarely predicts: that class is forgotten)
    assert set(range(4, 8)) <= set(reports[0].classes) <= set(range(8))
    assert set(range(8, 12)) <= set(reports[1].classes) <= set(range(12))
    sr = [e for e in events if e.name == "self_replay"]
    assert [e.data["classes"] for e in sr] == [4, 8] and all(e.data["samples"] > 0 for e in sr)
    assert reports[1].bought == 20 and reports[1].reply_bytes > 0 and reports[1].questions_used == 1000
    back = MLPLocalizer.load(tmp_path / "stage-2.pt")
    assert back.meta.classes == reports[1].classes
    assert back.meta.lineage[0] == "supervised" and back.meta.lineage[-1].startswith("stage2:entropy@t2")
    np.testing.assert_array_equal(back.answer(test[0], "label"), learner.student.answer(test[0], "label"))
    assert evaluate(learner.student, *test).top1 == reports[1].evaluation.top1


def test_a_stage_says_where_its_time_went():
    student, teachers, test = _world()
    learner = ContinualLearner(student, "entropy", Budget(max_questions=1000, max_per_class=5, max_total=500),
                               CFG, evaluation=test)
    rep = learner.stage(teachers[0], 1)
    assert rep.ok and set(rep.timings) == {"transfer", "judge", "self_replay", "distil"}
    assert all(v > 0 for v in rep.timings.values()) and sum(rep.timings.values()) <= rep.wall_s


def test_a_self_replay_budget_caps_the_rows_of_a_stage():
    student, teachers, test = _world()
    budget = Budget(max_questions=1000, max_per_class=5, max_total=500)
    free = ContinualLearner(student, "entropy", budget, CFG)
    capped = ContinualLearner(student, "entropy", budget, CFG.replace(self_replay_budget=30))
    assert [free.self_replay_per_class(n) for n in (1, 4, 8)] == [20, 20, 20]
    # 30 rows for 4 classes: 7 each; never below 1
    assert [capped.self_replay_per_class(n) for n in (1, 4, 40)] == [20, 7, 1]
    rep_free, rep_capped = free.stage(teachers[0], 1), capped.stage(teachers[0], 1)
    assert rep_capped.self_replay <= 4 * 7 < rep_free.self_replay <= 4 * 20
    assert LearningConfig.from_dict(CFG.replace(self_replay_budget=30).to_dict()).self_replay_budget == 30
    with pytest.raises(ConfigError, match="self_replay_budget"):
        CFG.replace(self_replay_budget=-1)


def test_copies_fill_a_bought_class_no_further_than_the_budget_fills_a_remembered_one():
    student, teachers, test = _world()
    budget = Budget(max_questions=1000, max_per_class=2, max_total=500)
    # 4 remembered classes at 20 rows each (no budget bind): copies fill to augment_per_class
    free = ContinualLearner(student, "entropy", budget, CFG.replace(augment_per_class=30))
    assert free.stage(teachers[0], 1).ok
    assert max(_per_class_rows(free, teachers[0])) == 30
    # a budget of 40 rows for 4 classes cuts each to 10: copies fill bought classes to 10 too
    capped = ContinualLearner(student, "entropy", budget,
                              CFG.replace(augment_per_class=30, self_replay_budget=40))
    assert capped.self_replay_per_class(4) == 10
    assert max(_per_class_rows(capped, teachers[0])) == 10


def _per_class_rows(learner, teacher):
    """Rows per class of the balanced pseudo-dataset the learner's next stage trains on."""
    sizes = []
    learner.on_event = lambda e: sizes.append(e.data["per_class"]) if e.name == "balance" else None
    learner.stage(teacher, 2)
    return list(sizes[-1].values())


def test_a_failed_transfer_keeps_the_previous_student(tmp_path):
    student, teachers, test = _world()
    events = []
    # entropy needs probs and this teacher answers ranks only: refused, nothing trained
    learner = ContinualLearner(student, "entropy", Budget(max_questions=100, kind="label"), CFG,
                               evaluation=test, checkpoint_dir=tmp_path, on_event=events.append)
    ranks_only = LocalTeacher("ranky", TeacherModel(_RanksOnly(teachers[0].model.localizer)),
                              Budget(kind="ranks"))
    rep = learner.stage(ranks_only, 1)
    assert not rep.ok and rep.error_code == "questioner.kind"
    assert learner.student is student
    assert [e.name for e in events] == ["stage_start", "transfer", "transfer_failed", "stage_end"]
    assert not list(tmp_path.iterdir())
    assert rep.evaluation.top1 == evaluate(student, *test).top1


class _RanksOnly:
    """A real localizer restricted to rankings (a retrieval-like teacher)."""

    kinds = frozenset({"ranks", "label"})

    def __init__(self, inner):
        self.inner, self.n_inputs, self.n_classes, self.rank_depth = inner, inner.n_inputs, inner.n_classes, 10

    def answer(self, x, kind):
        return self.inner.answer(x, kind)


def test_label_answers_fall_back_to_hard_labels():
    student, teachers, test = _world()
    from owdl_mesh.localizers import LabelOnlyLocalizer

    t = teachers[0]
    lab = LocalTeacher("lab", TeacherModel(LabelOnlyLocalizer(t.model.localizer)), Budget(kind="label"))
    learner = ContinualLearner(student, "rr", Budget(max_questions=1000, max_per_class=5), CFG, evaluation=test)
    rep = learner.stage(lab, 1)
    assert rep.ok and rep.transfer["per_class"] and learner.student is not student


def test_plan_picks_a_questioner_and_codec_per_teacher_card(tmp_path):
    """One learner, several questioners: each teacher gets the first its card can serve."""
    student, teachers, test = _world()
    from owdl_mesh.localizers import LabelOnlyLocalizer

    lab = LocalTeacher("lab", TeacherModel(LabelOnlyLocalizer(teachers[0].model.localizer)),
                       Budget(kind="label"), codecs=("plain",))
    events = []
    learner = ContinualLearner(student, ["entropy", "rr"], Budget(max_questions=600, max_per_class=5),
                               CFG, codec=["compact8", "plain"], evaluation=test, on_event=events.append)
    reports = learner.run([teachers[1], lab])
    plans = [(e.data["questioner"], e.data["kind"], e.data["codec"]) for e in events if e.name == "plan"]
    assert plans == [("entropy", "probs", "compact8"), ("rr", "label", "plain")]
    assert [(r.questioner, r.codec, r.ok) for r in reports] == [("entropy", "compact8", True),
                                                               ("rr", "plain", True)]
    # the model carries what it learned from whom, through a save and a load
    stages = learner.student.meta.extra["stages"]
    assert [(st["stage"], st["teacher"], st["questioner"], st["kind"], st["T"]) for st in stages] == [
        (1, "t2", "entropy", "probs", 5), (2, "lab", "rr", "label", 5)]
    assert stages[0]["samples"] == reports[0].bought and stages[0]["transfer_id"]
    learner.student.save(tmp_path / "s.pt")
    assert MLPLocalizer.load(tmp_path / "s.pt").meta.extra["stages"] == stages
    only_entropy = ContinualLearner(student, ["entropy"], Budget(max_per_class=5), CFG, evaluation=test)
    rep = only_entropy.stage(lab, 1)
    assert not rep.ok and rep.error_code == "questioner.kind" and rep.questioner is None


def test_learning_config_validates_and_loads_toml(tmp_path):
    with pytest.raises(ConfigError, match="alpha"):
        LearningConfig(alpha=1.5)
    with pytest.raises(ConfigError, match="tau"):
        LearningConfig(tau=0)
    p = tmp_path / "l.toml"
    p.write_text("[learning]\ntau = 4.0\nalpha = 0.25\nepochs = 3\n")
    cfg = LearningConfig.from_toml(p)
    assert (cfg.tau, cfg.alpha, cfg.epochs) == (4.0, 0.25, 3)
    p.write_text("[learning]\ntemperature = 4.0\n")
    with pytest.raises(ConfigError, match="unknown learning setting.*temperature"):
        LearningConfig.from_toml(p)


def test_nothing_to_distil_is_a_failed_stage_not_a_crash():
    from owdl_mesh.transfer.questioner import QuestionerProgram

    student, teachers, test = _world()
    # a questioner that selects nothing: the transfer succeeds with 0 samples, and with
    # self-replay off there is nothing to learn from
    lazy = QuestionerProgram.from_source("NAME = 'lazy'\nACCEPTS = ('label',)\n"
                                         "def run(teacher, rng):\n    return {'history': []}\n")
    learner = ContinualLearner(student, lazy, Budget(max_per_class=3), CFG.replace(self_replay_per_class=0),
                               evaluation=test)
    rep = learner.stage(teachers[0], 1)
    assert rep.transfer["ok"] and not rep.ok and rep.error_code == "learning"
    assert learner.student is student


def _own_views():
    rng = np.random.default_rng(0)
    protos = random_rr(rng, 12)
    c = np.repeat(np.arange(0, 4), 20)
    return np.clip(protos[c] + 0.02 * rng.random((len(c), 100)), 0, 1).astype(np.float32), c


class _Spy(LocalTeacher):
    """A local teacher that keeps the params each transfer was sent."""

    def __init__(self, base: LocalTeacher) -> None:
        self.__dict__.update(base.__dict__)
        self.sent: list = []

    def transfer(self, program, budget, *, seed=0, params=None, codec="plain"):
        self.sent.append(dict(params or {}))
        return super().transfer(program, budget, seed=seed, params=params, codec=codec)


def test_view_prior_travels_only_to_questioners_that_declare_it():
    student, teachers, test = _world()
    x0, c0 = _own_views()
    spy = _Spy(teachers[0])
    ContinualLearner(student, "lookalike", Budget(max_questions=600, max_per_class=2, max_total=500),
                     CFG, own_views=(x0, c0)).run([spy])
    # a teacher of this revision takes binary parameters (params-bin): the half-size form
    assert spy.sent[0]["prior"].startswith(b"VP2")
    spy2 = _Spy(teachers[0])
    ContinualLearner(student, "entropy", Budget(max_questions=600, max_per_class=2, max_total=500),
                     CFG, own_views=(x0, c0)).run([spy2])
    assert "prior" not in spy2.sent[0]
    # the user's own prior wins
    spy3 = _Spy(teachers[0])
    ContinualLearner(student, "lookalike", Budget(max_questions=600, max_per_class=2, max_total=500),
                     CFG, own_views=(x0, c0), params={"prior": ""}).run([spy3])
    assert spy3.sent[0]["prior"] == ""


def test_own_views_must_fit_the_student():
    student, _, _ = _world()
    x0, c0 = _own_views()
    with pytest.raises(Exception, match="own_views"):
        ContinualLearner(student, "rr", Budget(), CFG, own_views=(x0[:, :50], c0))


@pytest.mark.parametrize("name", ["amalgamate", "avoid_own_classes", "own_view_anchor",
                                  "own_view_anchor_weight", "own_class_weight",
                                  "self_replay_own_views"])
def test_a_retired_learning_setting_is_refused_with_where_its_numbers_are(tmp_path, name):
    from owdl_mesh.experiment.config import ExperimentConfig

    with pytest.raises(ConfigError, match=f"{name}: an ablation lever.*docs/results.md"):
        LearningConfig.from_dict({"tau": 2.0, name: True})
    path = tmp_path / "old.toml"
    path.write_text(f"[experiment]\nt_values = [1]\n[experiment.learning]\n{name} = true\n")
    with pytest.raises(ConfigError, match=f"{name}: an ablation lever"):
        ExperimentConfig.from_toml(path)


def test_the_retired_life_long_lever_points_at_its_figures():
    with pytest.raises(ConfigError, match="bought_memory: a life-long lever.*A long life"):
        LearningConfig.from_dict({"bought_memory": True})

def test_augment_per_class_fills_each_bought_class_with_copies_of_its_questions():
    from owdl_mesh.learning.kd import ORIGIN_TEACHER
    from owdl_mesh.perception.rrf import khot_from_ranking

    class Recording(ContinualLearner):
        def balance(self, data, *, seed):
            self.seen = data
            return super().balance(data, seed=seed)

    # places whose real views rank themselves first, as RRF views do
    rng = np.random.default_rng(1)
    protos = khot_from_ranking(np.stack([np.r_[c, rng.permutation(np.delete(np.arange(100), c))[:9]]
                                         for c in range(12)]), 100)
    student = MLPLocalizer(hidden=64, seed=0)
    student.train_supervised(protos[np.repeat(np.arange(4), 5)], np.repeat(np.arange(4), 5),
                             SupervisedConfig(epochs=5, batch_size=8), session="s0")
    cl = np.arange(4, 8)
    teacher = LocalTeacher("t1", TeacherModel(PrototypeLocalizer(protos[cl], cl, 100, temperature=0.3)),
                           Budget(max_questions=3000, max_per_class=20, max_total=500), classes=cl)
    counts, distinct = {}, {}
    for per_class in (0, 12):
        learner = Recording(student, "lookalike", Budget(max_questions=500, max_per_class=1, max_total=500),
                            CFG.replace(augment_per_class=per_class))
        assert learner.stage(teacher, 1).ok
        bought = learner.seen.take(learner.seen.origin == ORIGIN_TEACHER)
        counts[per_class] = bought.per_class_counts()
        distinct[per_class] = {c: len(np.unique(bought.x[bought.cls == c], axis=0)) for c in bought.classes}
    assert set(counts[0].values()) == {1}  # T = 1: one bought row per class
    assert counts[12] == dict.fromkeys(counts[0], 12)
    assert all(n > 1 for n in distinct[12].values())  # the copies are not the question repeated
