"""The study on a Ray cluster (issue 15): ``ems study --executor ray [--address …]``.

Each run is a Ray task (one CPU). The task brings up the run's own stack on the node it was
placed on — datastore, estimator, twin and controller on free loopback ports, dying with the
task — whose datastore writes to the study's shared database (a PostgreSQL URL every node
reaches), and drives the run with the same :class:`~services.orchestrator.run.runner.RunDriver`
as the local executor. The driver (``ems study``) keeps the study's order: a run is
submitted once the runs it needs have finished, exactly as ``study.run_all`` does.

What a node keeps, under ``<node_dir>`` (default ``<tmp>/resems-ray``): the boundary data
sets (``datasets/``, built once per machine, under the store's lock) and one data directory
per run and Ray node (``nodes/<node id>/runs/<run_id>/``: its estimator's registry and
models, the twin's snapshot, the services' logs).

**A node that dies** takes its tasks with it; Ray runs each again elsewhere (``max_retries``).
The run resumes from its last snapshot: every state a task saves (the twin snapshot and the
trainings done, every ``snapshot_every`` steps) is also sent to a :class:`SnapshotKeeper`
actor beside the driver, and a retried task starts from the keeper's copy. Steps recorded
after that snapshot are replayed from the datastore's records (the controller answers a
recorded step from its record), so no step is lost or recorded twice; the estimator of the
new node trains the run's latest model again from the same data, as-of time and seed, which
gives the same model (``RunDriver._restore_model``). An error of the run itself (a bad
building, a service that never comes up) is not retried: it stops the study, as locally.

Ray is an optional dependency (``pip install -e ".[ray]"``); nothing here imports it at
module level.
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.orchestrator.run.runner import RunOptions, RunState
from services.orchestrator.run.scenarios import RunSpec
from services.orchestrator.study.study import StudyOutcome
from shared.errors import InvalidInput
from shared.schemas.datastore import Run, RunStatus

log = logging.getLogger("resems.orchestrator")

KEEPER_NAME = "resems-snapshot-keeper"
DEFAULT_MAX_RETRIES = 3
START_ATTEMPTS = 3


def ray_module() -> Any:
    """``ray``, or a clear error naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise InvalidInput('the Ray executor needs Ray: pip install -e ".[ray]"',
                           field="executor") from None
    return ray


def check_shared_database(url: str | None) -> str:
    """The study's database URL, which every node must reach: not SQLite."""
    if not url or url.startswith("sqlite"):
        raise InvalidInput("the Ray executor writes every run to one shared database: set "
                           "EMS_DATABASE_URL to a PostgreSQL URL that every node reaches "
                           "(e.g. postgresql+psycopg://user@head:5432/resems)",
                           field="database_url")
    return url


@dataclass(frozen=True)
class TaskConfig:
    """What every task needs to bring up its stack (plain values: Ray ships it to nodes)."""

    database_url: str
    building_file: str | None = None
    node_dir: str | None = None          # None: <tmp>/resems-ray on each node
    snapshot_every: int = 48
    retry_timeout_s: float = 120.0
    ready_timeout_s: float = 180.0
    allow_degraded: bool = False          # a study's runs: strict cycles, no degraded step
    controller_workers: int = 1


@dataclass(frozen=True)
class TaskResult:
    run: dict[str, Any]
    seconds: float
    steps: int
    node_id: str
    attempt_resumed_from: int | None      # the snapshot step a retried task started from
    startup_s: float = 0.0                # bringing the run's stack up on its node


class SnapshotKeeper:
    """The latest saved state of every run (a Ray actor beside the driver)."""

    def __init__(self) -> None:
        self.states: dict[str, dict[str, Any]] = {}

    def put(self, run_id: str, state: dict[str, Any]) -> None:
        self.states[run_id] = state

    def get(self, run_id: str) -> dict[str, Any] | None:
        return self.states.get(run_id)


def _snapshot_step(state: dict[str, Any] | None) -> int:
    """The step a saved run state resumes at (−1: no snapshot yet)."""
    snap = (state or {}).get("snapshot") or {}
    return int(snap.get("simulation", {}).get("step", -1))


def run_on_node(spec: RunSpec, options: RunOptions, cfg: TaskConfig, keeper: Any) -> TaskResult:
    """The body of one run's Ray task: bring up a stack on this node, drive the run, stop it."""
    import ray

    from services.orchestrator.run.runner import STATE_FILE, RunDriver, StackClients
    from services.orchestrator.settings import OrchestratorSettings
    from services.orchestrator.stack.processes import (
        SERVICE_ORDER,
        AlreadyRunning,
        ServiceSpec,
        free_ports,
        start_services,
        stop_services,
    )
    from shared.boundary.store import DATASETS_DIR
    from shared.building import load_building

    t0 = time.monotonic()
    run_id = options.run_id(spec)
    node_id = ray.get_runtime_context().get_node_id()
    node_dir = Path(cfg.node_dir or Path(tempfile.gettempdir()) / "resems-ray")
    run_dir = node_dir / "nodes" / node_id[:16] / "runs" / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    (node_dir / DATASETS_DIR).mkdir(parents=True, exist_ok=True)
    link = run_dir / DATASETS_DIR
    if not link.exists():
        link.symlink_to(node_dir / DATASETS_DIR, target_is_directory=True)
    resumed = _adopt_kept_state(keeper, run_id, run_dir / "runs" / run_id / STATE_FILE)

    settings = OrchestratorSettings(
        data_dir=run_dir, database_url=cfg.database_url, ready_timeout_s=cfg.ready_timeout_s,
        controller_workers=cfg.controller_workers)
    if cfg.building_file:
        settings = settings.model_copy(update={"building_file": Path(cfg.building_file)})
    handles = None
    for attempt in range(START_ATTEMPTS):
        specs = [ServiceSpec.default(n, p)
                 for n, p in zip(SERVICE_ORDER, free_ports(len(SERVICE_ORDER)), strict=True)]
        try:
            handles = start_services(settings, specs=specs, write_state=False)
            break
        except AlreadyRunning:
            if attempt == START_ATTEMPTS - 1:
                raise
    assert handles is not None
    startup_s = time.monotonic() - t0
    try:
        live = settings.model_copy(update={"api_token": handles.api_token,
                                           "api_token_file": handles.token_file,
                                           **handles.client_urls().model_dump()})
        clients = StackClients.from_settings(live)
        building = load_building(settings.building_file)

        def keep(rid: str, state: RunState) -> None:
            keeper.put.remote(rid, {"snapshot": state.snapshot, "trained": state.trained})

        driver = RunDriver(clients, building, run_dir, options=options,
                           snapshot_every=cfg.snapshot_every,
                           retry_timeout_s=cfg.retry_timeout_s, on_state=keep,
                           allow_degraded=cfg.allow_degraded)
        try:
            run = driver.run(spec)
        finally:
            clients.close()
    finally:
        stop_services(handles)
    return TaskResult(run=run.model_dump(mode="json"), seconds=time.monotonic() - t0,
                      steps=driver.steps_run, node_id=node_id, attempt_resumed_from=resumed,
                      startup_s=startup_s)


def _adopt_kept_state(keeper: Any, run_id: str, path: Path) -> int | None:
    """Start from the keeper's state when it is newer than this node's (a retried task on
    another node has none); returns its snapshot step, or None when the local one is used."""
    import ray

    kept = ray.get(keeper.get.remote(run_id))
    if kept is None:
        return None
    local = json.loads(path.read_text()) if path.exists() else None
    if local is not None and _snapshot_step(local) >= _snapshot_step(kept):
        return None
    RunState(snapshot=kept.get("snapshot"), trained=dict(kept.get("trained", {}))).save(path)
    log.info("run %s resumes from the kept snapshot at step %d", run_id, _snapshot_step(kept))
    return _snapshot_step(kept)


def run_all_ray(
    specs: Sequence[RunSpec],
    options_of: Callable[[RunSpec], RunOptions],
    cfg: TaskConfig,
    *,
    address: str | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
    progress: Callable[[str], None] | None = None,
) -> StudyOutcome:
    """Run every spec as a Ray task once its needs have finished (``study.run_all``'s order).

    ``address``: ``auto`` (a running cluster), ``ray://HOST:PORT`` (Ray Client) or None (a
    local Ray started for this study). Every ready run is submitted; Ray's CPU accounting
    (one CPU a run) decides how many run at once on each node. An interrupt cancels the
    runs in flight; ``ems study`` again continues (finished runs are reused, the others
    resume from their node's snapshot or replay their recorded steps).
    """
    ray = ray_module()
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, log_to_driver=False,
                 **({} if address else {"include_dashboard": False}))
    t0 = time.monotonic()
    running: dict[Any, RunSpec] = {}
    try:
        here = ray.get_runtime_context().get_node_id()
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        keeper = ray.remote(num_cpus=0)(SnapshotKeeper).options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)).remote()
        task = ray.remote(num_cpus=1)(run_on_node).options(
            max_retries=max_retries, retry_exceptions=False)
        done: dict[tuple[str, str, int], Run] = {}
        results: dict[str, TaskResult] = {}
        pending = list(specs)
        while pending or running:
            ready = [s for s in pending if all(n in done for n in s.need_uids)]
            for spec in ready:
                pending.remove(spec)
                running[task.remote(spec, options_of(spec), cfg, keeper)] = spec
            if not running:
                stuck = ", ".join(f"{s.scenario} {s.year}" for s in pending)
                raise RuntimeError(f"runs wait for runs that cannot finish: {stuck}")
            finished, _ = ray.wait(list(running), num_returns=1, timeout=5.0)
            for ref in finished:
                spec = running.pop(ref)
                result: TaskResult = ray.get(ref)   # a failed run stops the study
                run = Run.model_validate(result.run)
                if run.status is not RunStatus.finished:
                    raise RuntimeError(f"run {run.run_id} stopped at step {run.last_step}")
                done[spec.uid] = run
                results[run.run_id] = result
                if progress is not None:
                    progress(f"{run.run_id}: finished on node {result.node_id[:8]} in "
                             f"{result.seconds:.0f} s ({result.startup_s:.1f} s to start its "
                             f"stack), {result.steps} steps"
                             + (f" (resumed from step {result.attempt_resumed_from})"
                                if result.attempt_resumed_from is not None else ""))
    except BaseException:
        for ref in running:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()
    return StudyOutcome(runs=done, wall_time_s=time.monotonic() - t0,
                        run_wall_time_s={r: x.seconds for r, x in results.items()},
                        run_steps={r: x.steps for r, x in results.items()})
