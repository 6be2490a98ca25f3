"""The experiment's work units as Ray tasks (``owdl experiment --executor ray[=ADDRESS]``).

The units are the local pool's own :func:`~owdl_mesh.experiment.units.prepare` and
:func:`~owdl_mesh.experiment.units.chain`, each wrapped in a Ray task; Ray schedules them,
moves their inputs and retries a task whose worker process died (``max_retries``). There is
no scheduling here beyond handing Ray the dependency graph: every chain task takes the
object of its student's prepare task, so it starts as soon as that one is done.

What reaches a worker, and how (the object store; no shared file system is assumed):

* **The world cache**: the driver loads (or builds) the world once and puts its cache
  directory's files into the object store as one object. A task unpacks it into a
  node-local cache (``$TMPDIR/owdl-ray-worlds/world-<key>``) the first time a worker on
  that node needs it (atomically; later tasks there find it and never fetch the object).
  A world is written once and read lazily by :class:`~owdl_mesh.world.World`, so a plain
  directory per node is what its reader wants, and the object moves once per node.
* **The per-student models**: a prepare task returns its saved model files as a second
  object (``num_returns=2``); the student's chain tasks take that object, write the files
  into a scratch directory of their own and run the chain there. The driver also writes
  them into the run's work directory, as the local pool does.
* **The ledgers** of a chain live in its scratch directory, are audited inside the task
  (as in the local pool) and are removed with it.

Results are identical to the local pool's for the same config: every unit seeds itself
from (seed, student, T), and the rows are put in config order by the driver.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from owdl_mesh.errors import ConfigError, OwdlError
from owdl_mesh.experiment.config import ExperimentConfig

__all__ = ["run_units_on_ray", "pack_world", "unpack_world", "RETRIES"]

#: Times Ray re-runs a unit whose worker process died (a killed worker, a lost node).
#: Exceptions raised by the unit itself are not retried: they fail the same way again.
RETRIES = 3

_NODE_WORLDS = "owdl-ray-worlds"


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError("executor ray needs Ray: pip install 'owdl_mesh[cluster]' "
                          "(the same version on every node)") from None
    return ray


def pack_world(path: Path) -> dict[str, bytes]:
    """Every file of the world cache directory ``path``, by path relative to it."""
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def unpack_world(config: ExperimentConfig, fetch: Callable[[], dict[str, bytes]],
                 root: Path | None = None) -> Path:
    """The node-local copy of ``config``'s world cache, written from ``fetch()`` if missing.

    ``root`` defaults to ``$TMPDIR/owdl-ray-worlds``. ``fetch`` is called only when this
    node has no copy yet; the copy is written beside its final place and renamed there, so
    tasks racing on one node never read a half-written world (the loser's copy is dropped).
    """
    from owdl_mesh.world.cache import publish_dir

    root = Path(root) if root is not None else Path(tempfile.gettempdir()) / _NODE_WORLDS
    final = root / f"world-{config.world.cache_key()}"
    if not (final / "meta.json").exists():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=root))
        try:
            for rel, data in fetch().items():
                f = tmp / rel
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_bytes(data)
            publish_dir(tmp, final)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def _attach_world(config: ExperimentConfig, world_box: list[Any]) -> None:
    """Make ``units.world_of(config)`` answer this node's copy of the world."""
    from owdl_mesh.experiment import units
    from owdl_mesh.world import World

    key = config.world.cache_key() + str(config.cache_dir)
    if key in units.WORLDS:
        return
    ray = _ray()
    path = unpack_world(config, lambda: ray.get(world_box[0]))
    units.WORLDS.clear()
    units.WORLDS[key] = World(path, config.world)
    units.init_worker()


def experiment_prepare(config: ExperimentConfig, student: int,
                       world_box: list[Any]) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Ray task: the prepare unit; returns its result and the student's model files."""
    from owdl_mesh.experiment import units

    _attach_world(config, world_box)
    with tempfile.TemporaryDirectory(prefix="owdl-ray-prepare-") as scratch:
        out = units.prepare(config, student, scratch)
        models = pack_world(Path(scratch))  # student-<s>/<name>.pt, as _chain reads them
    return out, models


# a Ray task: .remote() hands its arguments on positionally
def experiment_chain(config: ExperimentConfig, student: int, scheme: str, t: int, lie: str,  # noqa: PLR0917
                     world_box: list[Any], models: dict[str, bytes]) -> list[dict[str, Any]]:
    """Ray task: one chain, run in a scratch directory holding the student's models."""
    from owdl_mesh.experiment import units

    _attach_world(config, world_box)
    with tempfile.TemporaryDirectory(prefix="owdl-ray-chain-") as scratch:
        for rel, data in models.items():
            f = Path(scratch) / rel
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_bytes(data)
        return units.chain(config, student, scheme, t, scratch, lie)


def _connect(config: ExperimentConfig, address: str | None) -> bool:
    """Start or join Ray; True when this call started the connection (and must end it)."""
    ray = _ray()
    if ray.is_initialized():
        return False  # the caller's own instance (a test's, a notebook's): used as it is
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
    if address is None and not os.environ.get("RAY_ADDRESS"):
        kwargs["num_cpus"] = config.workers  # a local instance, sized like the local pool
    ray.init(address=address, **kwargs)
    return True


def run_units_on_ray(config: ExperimentConfig, address: str | None, world_path: Path, workdir: str,
                     *, chains: list[tuple[int, str, int, str]], prepared: dict[int, dict[str, Any]],
                     rows: dict[tuple[int, str, int, str], list[dict[str, Any]]],
                     tick: Callable[[], None]) -> None:
    """Run every unit of ``config`` as a Ray task; fill ``prepared`` and ``rows`` as they finish.

    ``tick`` is called once per finished unit (progress). A unit that raised re-raises its
    own :class:`~owdl_mesh.errors.OwdlError` here; one whose worker died more than
    :data:`RETRIES` times raises Ray's error. Remaining tasks are cancelled on the way out.
    """
    ray = _ray()
    started = _connect(config, address)
    pending: dict[Any, tuple[str, Any]] = {}
    try:
        world_box = [ray.put(pack_world(world_path))]  # in a list: tasks fetch it only if needed
        prepare = ray.remote(num_cpus=1, max_retries=RETRIES, num_returns=2)(experiment_prepare)
        chain = ray.remote(num_cpus=1, max_retries=RETRIES)(experiment_chain)
        models: dict[int, Any] = {}
        for s in config.students:
            out_ref, models[s] = prepare.remote(config, s, world_box)
            pending[out_ref] = ("prepare", s)
        for key in chains:
            s, sc, t, lie = key
            pending[chain.remote(config, s, sc, t, lie, world_box, models[s])] = ("chain", key)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            what, key = pending.pop(ready[0])
            try:
                value = ray.get(ready[0])
            except ray.exceptions.RayTaskError as exc:
                if isinstance(exc.cause, OwdlError):
                    raise exc.cause from None
                raise
            if what == "prepare":
                prepared[key] = value
                for rel, data in ray.get(models[key]).items():  # keep them in workdir, as the pool does
                    f = Path(workdir) / rel
                    f.parent.mkdir(parents=True, exist_ok=True)
                    f.write_bytes(data)
            else:
                rows[key] = value
            tick()
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()

