"""The robots of the paper's scenario and their initial models (docs/design.md §5).

Student ``s`` trains on training session ``s``; its teacher ``i`` (i = 1..stages) on
session ``(6i + s) mod 25`` (mod the number of training sessions present). Every robot
draws its classes-in-charge from the classes populated in both its own session and the
test session, seeded by (experiment seed, session index), so one robot is the same robot
in every run; it keeps ``samples_per_class`` supervised views per class.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from owdl_mesh.errors import ConfigError
from owdl_mesh.experiment.config import ExperimentConfig
from owdl_mesh.learning.kd import ORIGIN_TEACHER, PseudoDataset, distil, soft_targets
from owdl_mesh.localizers.base import Localizer, ReplayBuffer
from owdl_mesh.localizers.mlp import MLPLocalizer
from owdl_mesh.localizers.retrieval import LabelOnlyLocalizer, RetrievalLocalizer
from owdl_mesh.places import draw_classes_in_charge
from owdl_mesh.transfer.samples import SampleSet

if TYPE_CHECKING:
    from owdl_mesh.world import World

__all__ = ["Robot", "robots_of", "session_of_teacher", "train_initial", "teacher_localizer",
           "test_set", "eval_session", "own_views", "stage_groups", "lying_teacher", "lazy_teacher",
           "liar_targets"]


@dataclass(frozen=True)
class Robot:
    """One robot: its session, classes-in-charge and the rows of its own training views."""

    name: str
    session_index: int
    session: str
    classes: tuple[int, ...]
    rows: np.ndarray  # indices into world.features(session)


def session_of_teacher(student: int, i: int, n_sessions: int) -> int:
    """Training-session index of student ``student``'s teacher ``i``: ``(6i + s) mod n``."""
    return (6 * i + student) % n_sessions


def _robot(world: World, config: ExperimentConfig, session_index: int) -> Robot:
    sessions = world.training_sessions
    session = sessions[session_index]
    f = world.features(session)
    test_cls = np.unique(world.features(world.test_session).cls)
    pool = np.intersect1d(np.unique(f.cls), test_cls)
    if len(pool) < config.classes_per_robot:
        raise ConfigError(f"session {session} has only {len(pool)} classes with test views; "
                          f"classes_per_robot={config.classes_per_robot} is too many")
    ss = np.random.SeedSequence([config.seed, 1, session_index])
    classes = draw_classes_in_charge(pool, config.classes_per_robot, seed=ss)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 2, session_index]))
    rows = []
    for c in classes:
        idx = np.flatnonzero(f.cls == c)
        rows.append(idx if len(idx) <= config.samples_per_class
                    else rng.choice(idx, config.samples_per_class, replace=False))
    return Robot(f"robot-{session_index:02d}", session_index, session,
                 tuple(int(c) for c in classes), np.sort(np.concatenate(rows)))


def robots_of(world: World, config: ExperimentConfig, student: int) -> list[Robot]:
    """``[student robot, teacher 1, …, teacher stages]`` for student index ``student``."""
    n = len(world.training_sessions)
    if student >= n:
        raise ConfigError(f"student {student} has no training session (the world has {n})")
    idx = [student] + [session_of_teacher(student, i, n) for i in range(1, config.stages + 1)]
    return [_robot(world, config, j) for j in idx]


def own_views(world: World, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """A robot's own labelled training views ``(x (n, N) float32, cls (n,) int64)``."""
    f = world.features(robot.session)
    return np.ascontiguousarray(f.x[robot.rows], np.float32), f.cls[robot.rows].astype(np.int64)


def train_initial(world: World, config: ExperimentConfig, robot: Robot, route: str) -> MLPLocalizer:
    """A robot's initial MLP over the global class space (see :class:`ExperimentConfig.init_route`)."""
    x, cls = own_views(world, robot)
    seed = int(np.random.SeedSequence([config.seed, 3, robot.session_index]).generate_state(1)[0])
    n_in, n_cls = x.shape[1], world.n_classes
    if route == "supervised":
        m = MLPLocalizer(n_in, n_cls, config.learning.hidden, seed=seed)
        m.train_supervised(x, cls, config.supervised, seed=seed, session=robot.session)
        m.meta = dataclasses.replace(m.meta, feature_space=world.feature_space)
        return m
    if route == "gcn":  # the paper's route: a per-robot GCN on its own scene graphs → MLP
        from owdl_mesh.perception.gcn import predict_probs, train_gcn

        graphs, gcls = world.graphs(robot.session)
        sub = [graphs[i] for i in robot.rows]
        gcn = train_gcn(sub, gcls[robot.rows], n_cls, epochs=config.world.gcn_epochs,
                        width=config.world.gcn_width, seed=seed)
        probs = predict_probs(gcn, sub)
        samples = SampleSet(x, probs, cls, np.zeros(len(cls), np.uint8), "probs", n_cls)
        soft, has = soft_targets(samples, config.learning.tau)
        data = PseudoDataset(x, cls, soft, has, np.full(len(cls), ORIGIN_TEACHER, np.uint8))
        m, _ = distil(data, config.learning.replace(epochs=config.supervised.epochs), n_inputs=n_in,
                      n_classes=n_cls, seed=seed)
        m.meta = dataclasses.replace(m.meta.evolve(session=robot.session, step="gcn-distil"),
                                     feature_space=world.feature_space)
        return m
    raise ConfigError(f"unknown init route {route!r}")


def teacher_localizer(mlp: MLPLocalizer, world: World, config: ExperimentConfig,
                      robot: Robot) -> tuple[Localizer, ReplayBuffer | None]:
    """The teacher's localizer for ``config.teacher_type`` and its replay buffer."""
    x, cls = own_views(world, robot)
    replay = ReplayBuffer.from_samples(x, cls, config.replay_per_class, seed=robot.session_index) \
        if config.replay_per_class > 0 else None
    if config.teacher_type == "mlp":
        return mlp, replay
    if config.teacher_type == "retrieval":
        return RetrievalLocalizer(x, cls, world.n_classes, feature_space=world.feature_space), replay
    return LabelOnlyLocalizer(mlp), replay


def liar_targets(robots: list[Robot], stage: int) -> list[int]:
    """The places a poisoning teacher ``stage`` relabels its answers as: the student's and
    every earlier teacher's."""
    return [c for r in robots[:stage] for c in r.classes]


def lying_teacher(loc: Localizer, config: ExperimentConfig, robots: list[Robot], stage: int,
                  student: int, mode: str) -> Localizer:
    """Teacher ``stage``'s localizer lying as ``mode`` (a :data:`LIE_MODES` of the liar module).

    ``poison`` and ``adaptive`` relabel its answers as :func:`liar_targets`; ``adaptive``
    answers honestly on questions anchored on the student's places.
    """
    from owdl_mesh.localizers.liar import LyingLocalizer

    targets = liar_targets(robots, stage)
    seed = int(np.random.SeedSequence([config.seed, 6, student, stage]).generate_state(1)[0])
    return LyingLocalizer(loc, mode, classes=robots[stage].classes, targets=targets,
                          honest_on=robots[0].classes, seed=seed)


def lazy_teacher(world: World, config: ExperimentConfig, robot: Robot) -> MLPLocalizer:
    """``lazy``: an honest teacher trained on one of its views per class."""
    one = config.replace(samples_per_class=1)
    return train_initial(world, one, _robot(world, one, robot.session_index), one.init_route)


def all_real_data(world: World, robots: list[Robot]) -> tuple[np.ndarray, np.ndarray]:
    """The upper bound's training set: every robot's own supervised views."""
    parts = [own_views(world, r) for r in robots]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _used_sessions(config: ExperimentConfig, n: int) -> set[int]:
    """Training-session indices some robot of the run (any student, any stage) trains on."""
    return {j for s in config.students
            for j in [s] + [session_of_teacher(s, i, n) for i in range(1, config.stages + 1)]}


def eval_session(world: World, config: ExperimentConfig) -> str:
    """The session named by ``config.eval_session`` (see :class:`ExperimentConfig`).

    ``validation`` is the last training session that no robot of any student of the run
    trains on, so tuning never sees the test session nor any robot's own views.
    """
    name = config.eval_session
    if name == "test":
        return world.test_session
    sessions = world.training_sessions
    used = {sessions[j] for j in _used_sessions(config, len(sessions))}
    if name == "validation":
        free = [s for s in sessions if s not in used]
        if not free:
            raise ConfigError(f"no training session is left for validation: students "
                              f"{list(config.students)} with {config.stages} stages use all {len(sessions)}")
        return free[-1]
    if name not in world.sessions:
        raise ConfigError(f"eval_session {name!r} is not a session of the world "
                          f"(known: test, validation, {', '.join(world.sessions)})")
    if name in used:
        raise ConfigError(f"eval_session {name!r} is a robot's own training session in this run")
    return name


def test_set(world: World, robots: list[Robot], session: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Views of ``session`` (default: the test session) of the union of the robots' classes-in-charge."""
    f = world.features(session or world.test_session)
    union = sorted(set().union(*[r.classes for r in robots]))
    sel = np.flatnonzero(np.isin(f.cls, union))
    return np.ascontiguousarray(f.x[sel], np.float32), f.cls[sel].astype(np.int64)


def stage_groups(robots: list[Robot]) -> dict[int, tuple[int, ...]]:
    """Classes by the stage that first brought them (0: the student's own)."""
    seen: set[int] = set()
    out = {}
    for i, r in enumerate(robots):
        new = tuple(c for c in r.classes if c not in seen)
        seen.update(new)
        out[i] = new
    return out
