"""``executor = "ray"``: the experiment's units as Ray tasks on a real local Ray instance (issue 24).

The instance is started here with 2 CPUs, one node that nothing else joins (Ray 2.61 has no
loopback-only mode: it resolves 127.0.0.1 to the node's address, and its servers listen on
every interface, so none is asked for). The sweep is the tiny world's, two
students (the quick world's sweep takes minutes per executor on 2 cores; ``benchmarks/
bench_executor.py`` compares its rows and times on the quick world).
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest
import ray

from owdl_mesh.cli.main import main
from owdl_mesh.errors import ConfigError
from owdl_mesh.experiment import ExperimentConfig, run_experiment
from owdl_mesh.experiment.cluster import pack_world, unpack_world
from owdl_mesh.learning import LearningConfig
from owdl_mesh.learning.trust import TrustConfig
from owdl_mesh.localizers.mlp import SupervisedConfig
from owdl_mesh.world import WorldConfig, tiny_world


def _cfg(**kw):
    # tests/unit/test_experiment.py's smoke sweep, with two students so units run side by side
    base = ExperimentConfig(trust=TrustConfig(enabled=False), world=WorldConfig.tiny(), students=(0, 1),
                            classes_per_robot=4, stages=2, samples_per_class=8, schemes=("rr", "entropy"),
                            t_values=(1, 3), questions=400, replay_per_class=4, workers=2,
                            learning=LearningConfig(hidden=32, epochs=2, self_replay_per_class=10,
                                                    self_replay_question_factor=3),
                            supervised=SupervisedConfig(epochs=3))
    return base.replace(**kw)


def _same(results):
    """What must not depend on the executor: every row and prepared unit but its times."""
    from owdl_mesh.experiment.results import TIMING_FIELDS

    def strip(d):
        return {k: v for k, v in d.items() if k not in TIMING_FIELDS}
    return [strip(r) for r in results.rows], [strip(p) for p in results.prepared], results.config


@pytest.fixture(scope="module")
def local_pool():
    return run_experiment(_cfg())  # the spawn pool of 2 workers


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


def _chain_workers() -> list[int]:
    """Pids of Ray worker processes running a chain now (Ray titles a busy worker ``ray::<task>``)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::experiment_chain"):
                pids.append(int(d.name))
    return pids


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_ray_rows_equal_the_local_pool(local_pool, local_ray, tmp_path):
    seen = []
    res = run_experiment(_cfg(executor="ray"), workdir=tmp_path, progress=lambda d, n: seen.append((d, n)))
    assert _same(res) == _same(local_pool)
    total = 2 + 2 * 2 * 2  # prepare per student, then student × scheme × T chains
    assert seen == [(i, total) for i in range(1, total + 1)]
    # the driver keeps the initial models in the work directory, as the local pool does
    assert sorted(p.name for p in (tmp_path / "student-1").iterdir()) == ["student.pt", "teacher-1.pt", "teacher-2.pt"]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_killed_worker_is_retried_and_the_run_completes(local_pool, local_ray):
    killed: list[int] = []

    def progress(done, total):
        # after the first unit, a chain is under way: kill the worker process running it
        if killed:
            return
        t_end = time.monotonic() + 60
        while not (pids := _chain_workers()) and time.monotonic() < t_end:
            time.sleep(0.01)
        assert pids, "no worker ever ran a chain"
        os.kill(pids[0], signal.SIGKILL)
        killed.append(pids[0])

    res = run_experiment(_cfg(executor="ray"), progress=progress)
    assert killed and not Path(f"/proc/{killed[0]}").exists()
    assert _same(res) == _same(local_pool)


def test_the_world_reaches_a_node_through_one_packed_object(tmp_path):
    cfg = _cfg(cache_dir=str(tmp_path / "driver"))
    world = tiny_world(cache_dir=cfg.cache_dir)
    fetched = []

    def fetch():
        fetched.append(1)
        return pack_world(world.path)

    node = unpack_world(cfg, fetch, root=tmp_path / "node")
    assert node != world.path and node.name == world.path.name
    assert pack_world(node) == pack_world(world.path)
    assert unpack_world(cfg, fetch, root=tmp_path / "node") == node and fetched == [1]  # once per node


def test_executor_setting_from_flag_and_toml(tmp_path):
    assert ExperimentConfig().executor_spec() == ("local", None)
    assert _cfg(executor="ray").executor_spec() == ("ray", None)
    assert _cfg(executor="ray=10.0.0.5:6379").executor_spec() == ("ray", "10.0.0.5:6379")
    assert _cfg(executor="ray://head:10001").executor_spec() == ("ray", "ray://head:10001")
    for bad in ("dask", "ray=", "", "rayy"):
        with pytest.raises(ConfigError, match="executor must be"):
            _cfg(executor=bad)
    p = tmp_path / "e.toml"
    p.write_text('[experiment]\nstudents = [0]\nexecutor = "ray=auto"\n')
    assert ExperimentConfig.from_toml(p).executor_spec() == ("ray", "auto")
    # where units ran is not part of the results' config
    assert "executor" not in _cfg(executor="ray").to_dict()
    from owdl_mesh.cli.experiment import build_config
    from owdl_mesh.cli.main import build_parser

    args = build_parser().parse_args(["experiment", "--config", str(p), "--executor", "ray=h:1"])
    assert build_config(args).executor == "ray=h:1"
    assert main(["experiment", "--quick", "--executor", "spark", "--no-progress"]) == 2


def test_without_ray_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if absent (before any world is built)
    with pytest.raises(ConfigError, match=r"owdl_mesh\[cluster\]"):
        run_experiment(_cfg(executor="ray", cache_dir="/nonexistent/never-built"))


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_unit_that_raises_stops_the_run_with_its_own_error(local_ray):
    # raised inside the prepare task (the session is looked up there), not retried
    with pytest.raises(ConfigError, match="no-such-session"):
        run_experiment(_cfg(executor="ray", eval_session="no-such-session"))
