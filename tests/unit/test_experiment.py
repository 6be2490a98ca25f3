"""The experiment on the tiny world: shape of the results, reproducibility, files, CLI."""

from __future__ import annotations

import csv
import json

import pytest

from owdl_mesh.errors import ConfigError
from owdl_mesh.experiment import ExperimentConfig, ExperimentResults, run_experiment
from owdl_mesh.learning import LearningConfig
from owdl_mesh.learning.trust import TrustConfig
from owdl_mesh.localizers.mlp import SupervisedConfig
from owdl_mesh.world import WorldConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(**kw):
    # a smoke run: its teachers (3 supervised epochs on 8 views per class) answer mostly places
    # they never saw, which the students' trust checks rightly refuse (tests/unit/test_trust.py
    # covers the checks); here the pipeline's shape is under test, so they are off
    base = ExperimentConfig(trust=TrustConfig(enabled=False), world=WorldConfig.tiny(), students=(0,),
                            classes_per_robot=4, stages=2,
                            samples_per_class=8, schemes=("rr", "entropy", "replay"), t_values=(1, 3),
                            questions=400, replay_per_class=4, workers=1,
                            learning=LearningConfig(hidden=32, epochs=2, self_replay_per_class=10,
                                                    self_replay_question_factor=3),
                            supervised=SupervisedConfig(epochs=3))
    return base.replace(**kw)


@pytest.fixture(scope="module")
def results():
    return run_experiment(_cfg())


def test_results_cover_every_scheme_t_and_stage(results):
    keys = {(r["scheme"], r["T"], r["stage"]) for r in results.rows}
    assert keys == {(s, t, i) for s in ("rr", "entropy", "replay") for t in (1, 3) for i in (1, 2)}
    assert all(r["ok"] for r in results.rows)
    for r in results.rows:
        assert 0.0 <= r["top1"] <= 1.0 and r["reply_bytes"] > 0
        assert r["bought"] <= r["T"] * 4 * 2  # at most T per class of what the teacher predicts
    replay = [r for r in results.rows if r["scheme"] == "replay"]
    assert all(r["questions_used"] == 0 for r in replay)
    assert all(r["questions_used"] == 400 for r in results.rows if r["scheme"] != "replay")
    prep = results.prepared[0]
    assert [rb["session"] for rb in prep["robots"]] == ["2012-03-25", "2012-08-20", "2012-12-01"]  # s, 6+s, 12+s
    assert 0 < results.reference("floor")["top1_mean"] <= 1


def test_same_seed_same_numbers(results):
    again = run_experiment(_cfg(schemes=("entropy",), t_values=(3,)))
    a = [(r["stage"], r["top1"], r["reply_bytes"]) for r in results.rows if r["scheme"] == "entropy" and r["T"] == 3]
    b = [(r["stage"], r["top1"], r["reply_bytes"]) for r in again.rows]
    assert a == b


def test_table_files_and_plots(results, tmp_path):
    text = results.table()
    for s in ("rr", "entropy", "replay", "stage-0 floor", "upper bound", "forgetting"):
        assert s in text
    j = results.write_json(tmp_path / "r.json")
    back = ExperimentResults.read_json(j)
    assert back.rows == json.loads(json.dumps(results.rows))
    c = results.write_csv(tmp_path / "r.csv")
    with c.open() as f:
        assert len(list(csv.DictReader(f))) == len(results.rows)
    pngs = results.plot(tmp_path)
    assert [p.name for p in pngs] == ["top1_vs_T.png", "forgetting.png", "top1_vs_bytes.png",
                                      "top1_vs_stage.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_a_ranks_only_teacher_fails_probs_schemes_but_not_rr():
    res = run_experiment(_cfg(teacher_type="retrieval", schemes=("rr", "entropy"), t_values=(2,),
                              upper_bound=False))
    by = {(r["scheme"], r["stage"]): r for r in res.rows}
    assert by[("rr", 1)]["ok"] and by[("rr", 2)]["ok"]
    assert not by[("entropy", 1)]["ok"] and by[("entropy", 1)]["error_code"] == "questioner.kind"
    # the failed stage keeps the stage-0 student, so it scores the floor
    assert by[("entropy", 1)]["top1"] == res.prepared[0]["floor"]["top1"]


def test_config_rejects_unknown_and_bad_settings(tmp_path):
    with pytest.raises(ConfigError, match="teacher_type"):
        _cfg(teacher_type="oracle")
    p = tmp_path / "e.toml"
    p.write_text("[experiment]\nstudents = [0]\nlerning = {}\n")
    with pytest.raises(ConfigError, match="unknown experiment setting.*lerning"):
        ExperimentConfig.from_toml(p)
    p.write_text("[experiment]\nstudents = [0, 1]\nt_values = [2]\n[experiment.learning]\ntau = 3.0\n")
    cfg = ExperimentConfig.from_toml(p)
    assert cfg.students == (0, 1) and cfg.t_values == (2,) and cfg.learning.tau == 3.0


@pytest.mark.slow
def test_cli_runs_and_prints_json(tmp_path, capsys):
    from owdl_mesh.cli.main import main

    toml = tmp_path / "e.toml"
    toml.write_text("[experiment]\nstudents = [0]\nclasses_per_robot = 4\nstages = 1\nsamples_per_class = 8\n"
                    "t_values = [2]\nquestions = 200\nreplay_per_class = 2\nworkers = 1\n"
                    "schemes = ['random', 'mixup']\n"
                    "[experiment.world]\nrows = 4\ncols = 4\nviews_per_class = 8\nresolution = [32, 24]\n"
                    "k = 5\ngcn_width = 32\ngcn_epochs = 5\n"
                    "[experiment.learning]\nhidden = 32\nepochs = 2\nself_replay_per_class = 5\n"
                    "[experiment.supervised]\nepochs = 2\n")
    rc = main(["experiment", "--config", str(toml), "--format", "json", "--no-progress",
               "--out", str(tmp_path / "out")])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "owdl.experiment" and {r["scheme"] for r in doc["rows"]} == {"random", "mixup"}
    assert (tmp_path / "out" / "forgetting.png").exists()
    rc = main(["experiment", "--config", str(toml), "--schemes", "no-such-scheme", "--no-progress"])
    assert rc == 2
    assert "questioner.load" in capsys.readouterr().err


def _handmade(order_ok: bool) -> ExperimentResults:
    acc = {"replay": 0.8, "mixup": 0.6, "entropy": 0.5, "rr": 0.3, "random": 0.2}
    if not order_ok:
        acc["mixup"], acc["replay"] = acc["replay"], acc["mixup"]
    rows = []
    for s, a in acc.items():
        for t in (1, 10):
            for st in (1, 2):
                rows.append({"student": 0, "scheme": s, "T": t, "stage": st, "ok": True, "error_code": None,
                             "top1": a - (0.1 if t == 1 and s == "rr" else 0),
                             "acc_s0": a, "acc_s1": a, "acc_s2": a, "reply_bytes": 1, "bought": 1})
    cfg = {"schemes": list(acc), "t_values": [1, 10], "stages": 2, "forgetting_t": 10}
    prepared = [{"student": 0, "floor": {"top1": 0.2, "acc_s0": 0.8, "acc_s1": 0.0, "acc_s2": 0.0}}]
    return ExperimentResults(config=cfg, prepared=prepared, rows=rows, wall_s=0.0)


def test_claims_are_judged_by_their_rules():
    c = {x["claim"]: x["holds"] for x in _handmade(True).claims()}
    assert c["replay > mixup > entropy > rr"] is True
    assert c["entropy >= rr at every T"] is True
    assert c["entropy much better than rr at small T"] is True   # gap 0.3 at T=1 vs 0.2 at T=10
    assert c["random fails"] is True                              # 0.2 = the floor
    assert c["replay barely forgets"] is True                     # acc_s0 0.8 → 0.8
    assert c["mixup forgets least of the rest"] is True           # drops 0.1 on average, entropy 0.15
    assert {x["claim"]: x["holds"] for x in _handmade(False).claims()}["replay > mixup > entropy > rr"] is False


def test_gcn_route_runs_and_is_compared_with_the_supervised_route():
    res = run_experiment(_cfg(schemes=("rr",), t_values=(1,), stages=1, init_route="gcn",
                              compare_routes=True, upper_bound=False))
    routes = res.routes()
    assert set(routes) == {"gcn", "supervised"}
    assert all(0.0 <= v["top1_mean"] <= 1.0 for v in routes.values())
    assert "initial-model routes" in res.table()


def test_validation_session_is_one_no_robot_trains_on():
    from owdl_mesh.experiment import scenario
    from owdl_mesh.world import load_world

    cfg = _cfg()
    world = load_world(cfg.world, progress=False)
    val = scenario.eval_session(world, cfg.replace(eval_session="validation"))
    own = {rb.session for s in cfg.students for rb in scenario.robots_of(world, cfg, s)}
    assert val in world.training_sessions and val not in own and val != world.test_session
    assert scenario.eval_session(world, cfg) == world.test_session
    with pytest.raises(ConfigError, match="own training session"):
        scenario.eval_session(world, cfg.replace(eval_session=sorted(own)[0]))
    with pytest.raises(ConfigError, match="not a session"):
        scenario.eval_session(world, cfg.replace(eval_session="2099-01-01"))


def test_paper_protocol_preset_keeps_the_old_self_replay():
    from owdl_mesh.learning import LearningConfig

    p = LearningConfig.paper(hidden=64)
    assert (p.self_replay_questioner, p.lr, p.batch_size, p.hidden) == ("rr", 3e-3, 256, 64)
    assert p.self_replay_budget == 0  # that run remembered every class with all its rows
    assert LearningConfig().self_replay_questioner == "lookalike"
    # and it asked 10,000 questions per transfer, whatever today's default T′ is
    from owdl_mesh.cli.experiment import build_config
    from owdl_mesh.cli.main import build_parser

    args = build_parser().parse_args(["experiment", "--paper-protocol"])
    assert build_config(args).questions == 10_000
    args = build_parser().parse_args(["experiment", "--paper-protocol", "--questions", "500"])
    assert build_config(args).questions == 500


def test_targets_are_judged_by_fixed_rules(results):
    from owdl_mesh.experiment.results import ExperimentResults

    res = ExperimentResults(config={**results.config, "schemes": ["lookalike", "replay"]},
                            prepared=results.prepared,
                            rows=[{**r, "scheme": "lookalike" if r["scheme"] == "entropy" else r["scheme"]}
                                  for r in results.rows if r["scheme"] in ("entropy", "replay")],
                            wall_s=0.0)
    got = {t["target"]: t for t in res.targets()}
    assert ">= replay at every T" in got
    gap = got[">= replay at every T"]["numbers"]["T=3"]
    assert got[">= replay at every T"]["holds"] == (gap >= 0)
    bar = got[">= 0.93 x upper bound at T=1"]  # issue 22's bar for a probs teacher
    assert bar["holds"] == (bar["numbers"]["top-1"] >= bar["numbers"]["needed"])
    assert "quality targets" in res.table()


def test_plots_show_every_bar_keep_the_legend_off_them_and_title_the_bytes_plot(results, tmp_path):
    """forgetting.png's legend covered a bar and a 0 % bar was invisible; top1_vs_bytes.png had
    no title and no error bars (issue 25)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.container import BarContainer, ErrorbarContainer

    from owdl_mesh.experiment.aggregation import summary
    from owdl_mesh.experiment.plots import forgetting_figure, top1_vs_bytes_figure

    # one scheme forgot the first stage's classes entirely: its bar is 0 %
    rows = [dict(r, acc_s1=0.0) if r["scheme"] == "rr" else r for r in results.rows]
    res = ExperimentResults(config=results.config, prepared=results.prepared, rows=rows, wall_s=0.0)
    fig, ax = forgetting_figure(res, summary(res))
    fig.canvas.draw()
    bars = [b for c in ax.containers if isinstance(c, BarContainer) for b in c]
    labels = [t.get_text() for t in ax.texts]
    assert len(labels) == len(bars) and "0" in labels  # every bar says its value, zero too
    legend = ax.get_legend().get_window_extent()
    assert not any(b.get_window_extent().overlaps(legend) for b in bars)
    assert legend.y1 <= ax.get_window_extent().y0  # below the axes, not over the bars
    plt.close(fig)
    fig, ax = top1_vs_bytes_figure(res, summary(res))
    assert ax.get_title().startswith("Top-1 vs bytes per transfer (mean ± std over")
    assert sum(isinstance(c, ErrorbarContainer) for c in ax.containers) == len(res.config["schemes"])
    plt.close(fig)


def test_a_smoke_run_says_the_claims_are_not_expected_to_hold(results):
    """--quick printed "does not hold" lines without saying a quick run is not expected to
    meet the paper's claims (issue 25)."""
    from owdl_mesh.experiment.config import ExperimentConfig
    from owdl_mesh.experiment.report import smoke_run

    text = results.table()
    assert "paper's claims on this run — a smoke run (a smaller world" in text
    assert "its numbers are not expected to meet them" in text
    full = ExperimentResults(config=ExperimentConfig().to_dict(), prepared=[], rows=[], wall_s=0.0)
    assert smoke_run(full) is None
    quick = ExperimentResults(config=ExperimentConfig.quick().to_dict(), prepared=[], rows=[], wall_s=0.0)
    assert smoke_run(quick) == "a smoke run (a smaller world, 2 of the full run's 6 students)"


def _life(wall_last: float, own_last: float, g1_last: float, top1: float):
    """A synthetic four-stage record (two students, T = 5) for the long-life targets."""
    from owdl_mesh.experiment.results import ExperimentResults

    groups = {f"acc_s{g}": 0.6 for g in range(5)}
    prepared = [{"student": s, "floor": {"top1": 0.1, **groups, "acc_s0": 0.9},
                 "upper": {"top1": 0.6, **groups, "acc_s0": 0.8}} for s in (0, 1)]
    rows = []
    for s in (0, 1):
        for stage in range(1, 5):
            acc = {f"acc_s{g}": 0.7 for g in range(5)}
            if stage == 4:
                acc.update(acc_s0=own_last, acc_s1=g1_last)
            rows.append({"student": s, "scheme": "lookalike", "T": 5, "stage": stage, "ok": True,
                         "error_code": None, "reply_bytes": 1, "bought": 5, "top1": top1,
                         "wall_s": 10.0 if stage == 1 else wall_last, **acc})
    return ExperimentResults(config={"schemes": ["lookalike"], "t_values": [5], "stages": 4},
                             prepared=prepared, rows=rows, wall_s=0.0)


def test_a_long_life_is_judged_by_its_own_targets():
    ok = {t["target"]: t for t in _life(wall_last=19.0, own_last=0.76, g1_last=0.61, top1=0.55).targets()}
    assert set(ok) == {">= 0.90 x upper bound at T=5", "T=5: stage 4 time within 2x stage 1's",
                       "T=5: own classes within 5 points of the upper bound on them",
                       "T=5: teachers' classes within 10 points of right after their stage"}
    assert all(t["holds"] for t in ok.values()), ok
    assert ok["T=5: stage 4 time within 2x stage 1's"]["numbers"]["ratio"] == 1.9
    bad = {t["target"]: t["holds"] for t in _life(wall_last=21.0, own_last=0.74, g1_last=0.59, top1=0.53).targets()}
    assert not any(bad.values()), bad  # 0.88 x UB; 2.1x the time; own 6 under UB; group 1 -11
