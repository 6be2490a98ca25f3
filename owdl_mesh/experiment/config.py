"""Settings of the paper's experiment (docs/design.md §5), loadable from TOML."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from owdl_mesh.config import known_fields, read_toml
from owdl_mesh.errors import ConfigError
from owdl_mesh.learning.config import LearningConfig
from owdl_mesh.learning.trust import TrustConfig
from owdl_mesh.localizers.mlp import SupervisedConfig
from owdl_mesh.transfer.budget import DEFAULT_QUESTIONS
from owdl_mesh.world.config import WorldConfig

__all__ = ["ExperimentConfig", "TEACHER_TYPES", "INIT_ROUTES", "PAPER_SCHEMES", "DEFAULT_SCHEMES",
           "LIAR_MODES"]

TEACHER_TYPES = ("mlp", "retrieval", "label")
INIT_ROUTES = ("supervised", "gcn")
PAPER_SCHEMES = ("random", "rr", "entropy", "mixup", "replay")
#: The default sweep: the paper's five schemes and the project's data-free ``lookalike``.
DEFAULT_SCHEMES = PAPER_SCHEMES + ("lookalike",)
#: ``ExperimentConfig.liar`` modes: the lying teachers, ``lazy`` and the ``absent`` reference.
LIAR_MODES = ("honest", "absent", "shuffle", "noise", "poison", "partial", "adaptive", "lazy")


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """The recursive teacher-to-student scenario.

    Parameters
    ----------
    world:
        The synthetic world (default :meth:`WorldConfig.default`).
    cache_dir:
        World cache directory (None: ``$OWDL_CACHE`` or ``~/.cache/owdl_mesh``).
    students:
        Training-session indices s of the students (paper: 0..5).
    stages:
        Teachers met per student; teacher i trains on session ``(6i + s) mod 25``.
    classes_per_robot:
        Classes-in-charge of every robot (drawn seeded from its session's populated classes).
    samples_per_class:
        Supervised views per class of a robot's own training data (paper: 100).
    schemes:
        Questioner references (built-in names, files, ``module:attr``, entry points).
    t_values:
        The KT-cost sweep: T samples per class bought from each teacher.
    questions:
        T′, the questions a questioner may ask per transfer.
    teacher_type:
        ``mlp`` (probs), ``retrieval`` (ranks only) or ``label`` (an MLP answering labels only).
    codec:
        Sample-set codec of the replies (bytes are recorded per transfer with it).
    replay_per_class:
        Real samples per class each teacher keeps in its replay buffer.
    init_route:
        How every robot's initial MLP is made: ``supervised`` on its RRF features, or
        ``gcn`` — a per-robot GCN trained on its session's scene graphs, distilled into the MLP.
    compare_routes:
        Also train the other route's stage-0 students and report both accuracies.
    upper_bound:
        Train the supervised upper bound (all four robots' real data) per student.
    forgetting_t:
        T of the forgetting plot (nearest value of the sweep).
    eval_session:
        Which views every stage is scored on: ``test`` (the test session 2012-08-04, for
        reported results), ``validation`` (the last training session that no robot of the
        run uses — 2012-03-17 with the default 6 students and 3 stages — for tuning and
        ablations), or a session name. Tune on ``validation`` or other world seeds, never
        on ``test``.
    seed:
        Seed of every draw (classes-in-charge, subsets, inits, questioners).
    workers:
        Processes (spawn) over the work units; 1 runs in this process. With a local Ray
        instance (``executor = "ray"`` and no cluster to join) the CPUs it is started with.
    executor:
        Where the work units run: ``local`` (the spawn process pool of ``workers``), ``ray``
        (a Ray instance on this machine, or the cluster ``$RAY_ADDRESS`` names), ``ray=ADDRESS``
        (join that cluster: ``HOST:PORT`` of its head, ``auto``, or a ``ray://HOST:PORT``
        client address, which may also be given alone). Needs the ``cluster`` extra. Rows do
        not depend on it (every unit seeds itself), so it is not written into the results.
    learning / supervised:
        KD and supervised training settings.
    trust:
        The students' trust checks (:class:`~owdl_mesh.learning.trust.TrustConfig`).
    liar:
        ``MODE[,MODE…]@STAGE``: teacher ``STAGE`` of every student lies as ``MODE`` does,
        each mode a chain of its own (:data:`LIAR_MODES`: ``shuffle``, ``noise``,
        ``poison``, ``partial``, ``adaptive`` of
        :class:`~owdl_mesh.localizers.liar.LyingLocalizer`, where ``adaptive`` also claims
        its targets on its card; ``lazy``: an honest teacher trained on one view per class;
        ``absent``: the student never meets that teacher, the reference a liar's damage is
        measured against; ``honest``: no lie, for the same table). Empty: every teacher is
        honest. Rows then carry ``liar`` (the mode) and ``acc_honest``, the top-1 on the
        classes of the student and of the other teachers.
    """

    world: WorldConfig = field(default_factory=WorldConfig.default)
    cache_dir: str | None = None
    students: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    stages: int = 3
    classes_per_robot: int = 10
    samples_per_class: int = 100
    schemes: tuple[str, ...] = DEFAULT_SCHEMES
    t_values: tuple[int, ...] = (1, 2, 5, 10, 20, 50, 100)
    questions: int = DEFAULT_QUESTIONS
    teacher_type: str = "mlp"
    codec: str = "plain"
    replay_per_class: int = 100
    init_route: str = "supervised"
    compare_routes: bool = False
    upper_bound: bool = True
    forgetting_t: int = 10
    eval_session: str = "test"
    seed: int = 0
    workers: int = 2
    executor: str = "local"
    learning: LearningConfig = field(default_factory=LearningConfig)
    supervised: SupervisedConfig = field(default_factory=SupervisedConfig)
    trust: TrustConfig = field(default_factory=TrustConfig)
    liar: str = ""

    def __post_init__(self) -> None:
        def ints(name: str, lo: int) -> tuple[int, ...]:
            v = tuple(getattr(self, name))
            if not v or any(isinstance(a, bool) or not isinstance(a, int) or a < lo for a in v):
                raise ConfigError(f"{name} must be a non-empty list of integers >= {lo} (got {v!r})")
            if len(set(v)) != len(v):
                raise ConfigError(f"{name} has duplicates (got {v!r})")
            object.__setattr__(self, name, v)
            return v

        ints("students", 0)
        ints("t_values", 1)
        for name, lo in (("stages", 1), ("classes_per_robot", 1), ("samples_per_class", 1),
                         ("questions", 1), ("replay_per_class", 0), ("forgetting_t", 1),
                         ("seed", 0), ("workers", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo} (got {v!r})")
        schemes = tuple(self.schemes)
        if not schemes or not all(isinstance(s, str) and s for s in schemes) or len(set(schemes)) != len(schemes):
            raise ConfigError(f"schemes must be distinct questioner references (got {self.schemes!r})")
        object.__setattr__(self, "schemes", schemes)
        self.executor_spec()  # raises ConfigError on a malformed value
        if self.teacher_type not in TEACHER_TYPES:
            raise ConfigError(f"teacher_type must be one of {', '.join(TEACHER_TYPES)} (got {self.teacher_type!r})")
        if not isinstance(self.eval_session, str) or not self.eval_session:
            raise ConfigError(f"eval_session must be 'test', 'validation' or a session name "
                              f"(got {self.eval_session!r})")
        if self.init_route not in INIT_ROUTES:
            raise ConfigError(f"init_route must be one of {', '.join(INIT_ROUTES)} (got {self.init_route!r})")
        if self.liar:
            modes, stage = self.liar_spec()
            if not modes or any(m not in LIAR_MODES for m in modes) or len(set(modes)) != len(modes) \
                    or not 1 <= stage <= self.stages:
                raise ConfigError(f"liar must be MODE[,MODE…]@STAGE with distinct modes from "
                                  f"{', '.join(LIAR_MODES)} and STAGE in 1..{self.stages} "
                                  f"(got {self.liar!r})")
        for name, typ in (("world", WorldConfig), ("learning", LearningConfig),
                          ("supervised", SupervisedConfig), ("trust", TrustConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ConfigError(f"{name} must be a {typ.__name__} (got {type(getattr(self, name)).__name__})")

    @classmethod
    def quick(cls, **changes: Any) -> ExperimentConfig:
        """``owdl experiment --quick``: a smoke run of the whole pipeline.

        Measured: 81 s on the 2-core development box with the quick world cached (other jobs
        running, load ≈ 4); building the quick world first adds ≈ 50 s.

        The quick world (20 views per class), students 0 and 1, T in {2, 20}, T′ = 5,000, and
        a narrower student/teacher MLP (hidden 1024 instead of the paper's 4096) with 20
        supervised epochs — a smoke test of the pipeline, not the paper's numbers.
        """
        base = cls(world=WorldConfig.quick(), students=(0, 1), t_values=(2, 20), questions=5_000,
                   forgetting_t=20, learning=LearningConfig(hidden=1024),
                   supervised=SupervisedConfig(epochs=20))
        return dataclasses.replace(base, **changes)

    def replace(self, **changes: Any) -> ExperimentConfig:
        """A copy with ``changes`` applied, validated again as a new config.

        Raises
        ------
        ConfigError
            A changed value is out of range or of the wrong type.
        TypeError
            ``changes`` names a field the config does not have.
        """
        return dataclasses.replace(self, **changes)

    def liar_spec(self) -> tuple[tuple[str, ...], int]:
        """``(modes, stage)`` of :attr:`liar` (``((), 0)`` when every teacher is honest)."""
        if not self.liar:
            return (), 0
        modes, sep, stage = str(self.liar).partition("@")
        if not sep or not stage.isdigit():
            raise ConfigError(f"liar must be MODE[,MODE…]@STAGE, e.g. noise@2 (got {self.liar!r})")
        return tuple(m.strip() for m in modes.split(",") if m.strip()), int(stage)

    def executor_spec(self) -> tuple[str, str | None]:
        """``(engine, address)`` of :attr:`executor`: ``("local", None)``, ``("ray", None)``
        (start one here, or join ``$RAY_ADDRESS``) or ``("ray", ADDRESS)``."""
        v = self.executor
        if not isinstance(v, str):
            raise ConfigError(f"executor must be a string (got {type(v).__name__})")
        if v == "local":
            return "local", None
        if v.startswith("ray://"):
            return "ray", v
        engine, sep, address = v.partition("=")
        if engine != "ray" or (sep and not address.strip()):
            raise ConfigError(f"executor must be local, ray, ray=ADDRESS or ray://HOST:PORT (got {v!r})")
        return "ray", address.strip() or None

    def to_dict(self) -> dict[str, Any]:
        """Every setting by name, JSON/TOML-ready: the nested configs as their own dicts,
        tuples as lists; ``from_dict`` of it gives an equal config, except ``executor``, which
        is left out: where the units ran changes no row (and a cluster address is no part of
        a result)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "executor"}
        d["world"] = self.world.to_dict()
        d["learning"] = self.learning.to_dict()
        d["supervised"] = dataclasses.asdict(self.supervised)
        d["trust"] = self.trust.to_dict()
        for k in ("students", "schemes", "t_values"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: Any) -> ExperimentConfig:
        """Build from a map (TOML tables ``world``, ``learning``, ``supervised`` nest); unknown keys rejected."""
        fields = known_fields(cls, d, "experiment setting")
        if "world" in fields and isinstance(fields["world"], dict):
            fields["world"] = WorldConfig.from_dict(fields["world"])
        if "learning" in fields and isinstance(fields["learning"], dict):
            fields["learning"] = LearningConfig.from_dict(fields["learning"])
        if "supervised" in fields and isinstance(fields["supervised"], dict):
            fields["supervised"] = SupervisedConfig(
                **known_fields(SupervisedConfig, fields["supervised"], "supervised setting"))
        if "trust" in fields and isinstance(fields["trust"], dict):
            fields["trust"] = TrustConfig.from_dict(fields["trust"])
        for k in ("students", "schemes", "t_values"):
            if k in fields:
                if not isinstance(fields[k], (list, tuple)):
                    raise ConfigError(f"{k} must be a list (got {type(fields[k]).__name__})")
                fields[k] = tuple(fields[k])
        return cls(**fields)

    @classmethod
    def from_toml(cls, path: str | Path) -> ExperimentConfig:
        """Read an ``[experiment]`` table (or the whole file if it has none)."""
        data = read_toml(path, "experiment config")
        return cls.from_dict(data.get("experiment", data))
