"""Driving one run of the study over REST (DESIGN §1, §6): the SiL loop.

For each step k, from the run's warm-up start to its end:

1. retrain when the scenario says so (``scenarios.retrain_due``), and move the run's
   ``active`` alias to the new version;
2. one control cycle at the controller (it reads the twin, asks the estimator, solves, writes
   the first move and records the step in the datastore);
3. advance the twin by one step (it takes the expected step, so a retry never advances twice);
4. every ``snapshot_every`` steps, keep a snapshot of the twin
   (``<data_dir>/runs/<run_id>/state.json``, with the trainings done so far).

Resuming after any interruption restores the twin from its last snapshot s and continues at
s. The datastore already has the records up to some L ≥ s−1: the controller answers an
already recorded step from its record (``replayed``) and the runner writes those inputs to the
restored twin again, so steps s..L are replayed exactly, none is lost or recorded twice. A service that goes away mid-run is
waited for (up to ``retry_timeout_s``); a twin that lost the simulation gets it back from the
snapshot.

A study never degrades silently (issue 26): its cycles are *strict*, so an estimator (or
oracle) that cannot give ε̃ makes the controller answer 503 instead of recording a step with
ε̃ = 0; the runner waits and sends the same step again (bounded by ``retry_timeout_s``, with a
progress note), so the run's records do not depend on the outage. Any step still recorded
degraded (a failed solve, a measurement not good) stops the run with
:class:`DegradedStepError`, unless ``allow_degraded`` (``--allow-degraded``): then cycles
degrade as a building's do, and every degraded step is listed. Each training carries an
idempotency key derived from the run and the request (:func:`training_key`), so a training
whose answer was lost is answered, not repeated, when the step is retried.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

from services.orchestrator.run.scenarios import (
    Period,
    RunSpec,
    retrain_due,
    scenario,
    training_selections,
)
from services.orchestrator.settings import OrchestratorSettings
from shared.building import Building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.errors import EmsError, NotFound, Unavailable
from shared.schemas.controller import MODEL_BUILDING_KEY, CycleRequest, CycleResult, EpsSource
from shared.schemas.datastore import Run, RunCreate, RunStatus, RunUpdate
from shared.schemas.estimator import ModelVersion, TrainRequest
from shared.schemas.gateway import Simulation, SimulationCreate, Snapshot
from shared.version import code_version

log = logging.getLogger("resems.orchestrator")

ACTIVE_ALIAS = "active"
STATE_FILE = "state.json"
MODEL_SOURCE_KEY = "model_source_run_id"
"""``Run.config`` key: the run the controller model (``model_building``) was identified from."""
T = TypeVar("T")
WAIT_LOG_EVERY_S = 10.0
"""While a step waits for a service, a log line at the start and then at most this often [s]."""


class DegradedStep(NamedTuple):
    """A step recorded degraded: the run, the step k and the flags of its record."""

    run_id: str
    step: int
    reasons: tuple[str, ...]


class DegradedStepError(EmsError):
    """A study's run recorded a degraded step and degraded steps were not allowed."""

    def __init__(self, degraded: DegradedStep) -> None:
        super().__init__(
            f"run {degraded.run_id} step {degraded.step} was recorded degraded "
            f"({'; '.join(degraded.reasons)}): a study does not take degraded steps, its "
            "result would differ from an undisturbed run's. Resume with --allow-degraded to "
            "accept it (the report then lists every degraded step)")
        self.degraded = degraded

    def __reduce__(self) -> tuple[Any, ...]:   # picklable (a Ray task's error)
        return DegradedStepError, (self.degraded,)


class GaveUpWaiting(Unavailable):
    """A step waited ``retry_timeout_s`` for a service in vain (not retried further)."""


def training_key(run_id: str, request: TrainRequest) -> str:
    """The ``Idempotency-Key`` of a run's training: a hash of the run and the whole request —
    its selections, as-of time, seed, regressors and note (the step) — so every retry of the
    same training sends the same key, and any other training another."""
    body = json.dumps({"run_id": run_id, "request": request.model_dump(mode="json")},
                      sort_keys=True, separators=(",", ":"))
    return "resems-train-" + hashlib.sha256(body.encode()).hexdigest()


@dataclass
class StackClients:
    """One typed client per service."""

    twin: TwinClient
    controller: ControllerClient
    estimator: EstimatorClient
    datastore: DatastoreClient
    train_timeout_s: float | None = None   # a training's read timeout (None: the client's)

    @classmethod
    def from_settings(cls, settings: OrchestratorSettings) -> StackClients:
        # the token file's current token when there is one: a run follows `ems token rotate`
        kw: dict[str, Any] = {"token": settings.client_token(), "timeout_s": settings.http_timeout_s,
                              "tls": settings.client_tls()}
        # One kept-alive connection to the controller per run (each run drives its own
        # clients): the run's cycles all reach the same controller worker, whose cache holds
        # the record it wrote at k−1, so it never reads it back (issue 13). Parallel runs open
        # their own connections, which the kernel spreads over the workers.
        return cls(
            twin=TwinClient(settings.twin_url, **kw),
            controller=ControllerClient(settings.controller_url, connections=1, **kw),
            estimator=EstimatorClient(settings.estimator_url, **kw),
            datastore=DatastoreClient(settings.datastore_url, **kw),
            train_timeout_s=settings.train_timeout_s,
        )

    def close(self) -> None:
        for c in (self.twin, self.controller, self.estimator, self.datastore):
            c.close()


@dataclass(frozen=True)
class RunOptions:
    """What a run is made of besides its scenario and year (all of it lands in the run config)."""

    seed: int = 42
    sensor_noise_sigma_k: float | None = None   # None: the building description's
    tag: str = "full"                           # distinguishes quick / short runs in the run id

    def run_id(self, spec: RunSpec) -> str:
        return f"{spec.scenario}-{spec.year}-{self.tag}-{spec.dataset}"


@dataclass
class RunState:
    """What the runner keeps on disk between steps: the twin snapshot and trainings done."""

    snapshot: dict[str, Any] | None = None
    trained: dict[str, int] = field(default_factory=dict)   # step → model version

    @classmethod
    def load(cls, path: Path) -> RunState:
        if not path.exists():
            return cls()
        body = json.loads(path.read_text())
        return cls(snapshot=body.get("snapshot"), trained=body.get("trained", {}))

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"snapshot": self.snapshot, "trained": self.trained}))
        os.replace(tmp, path)


@dataclass
class StepProgress:
    run_id: str
    step: int
    n_steps: int
    time_utc: datetime
    steps_per_s: float
    note: str | None = None   # e.g. what the step waits for; None: the step was done


ProgressFn = Callable[[StepProgress], None]


class RunDriver:
    """Runs (and resumes) one run of the study against the services."""

    def __init__(
        self,
        clients: StackClients,
        building: Building,
        data_dir: Path,
        *,
        options: RunOptions | None = None,
        retry_timeout_s: float = 120.0,
        snapshot_every: int = 48,
        progress: ProgressFn | None = None,
        stop: threading.Event | None = None,
        on_state: Callable[[str, RunState], None] | None = None,
        allow_degraded: bool = False,
    ) -> None:
        self.c = clients
        self.building = building
        self.data_dir = Path(data_dir)
        self.options = options or RunOptions()
        self.retry_timeout_s = retry_timeout_s
        self.snapshot_every = max(1, snapshot_every)
        self.progress = progress
        self.stop = stop   # set: finish the current step, snapshot, return (resumable)
        self.on_state = on_state   # told of every state saved (the Ray executor keeps a copy)
        self.steps_run = 0   # steps the last run() drove (0: the run had finished before)
        # False (a study): strict cycles, and a degraded step stops the run; True: cycles
        # degrade as a building's, and each degraded step is kept here (by run and step).
        self.allow_degraded = allow_degraded
        self.degraded: dict[tuple[str, int], DegradedStep] = {}

    # --- public --------------------------------------------------------------------------
    def run(self, spec: RunSpec, *, max_steps: int | None = None) -> Run:
        """Run ``spec`` to its end (or ``max_steps`` more steps), resuming where it stopped."""
        run_id = self.options.run_id(spec)
        self.steps_run = 0
        model = self._model_building(spec, run_id)
        body = self._run_create(spec, run_id, self._recorded_code_version(run_id), model)
        run = self._retry(lambda: self.c.datastore.create_run(body))
        if run.status is RunStatus.finished:
            return run
        self._retry(lambda: self.c.datastore.update_run(run_id, RunUpdate(status=RunStatus.running)))
        state_path = self.data_dir / "runs" / run_id / STATE_FILE
        state = RunState.load(state_path)
        prior = self._prior_run_id(spec)
        self._restore_model(spec, run_id, state, prior, state_path)
        model_fp = None if model is None else model.fingerprint()
        sim = self._simulation(spec, state)
        period = spec.period
        k = sim.step
        stop = period.n_steps if max_steps is None else min(period.n_steps, k + max_steps)
        t0, k0 = time.monotonic(), k
        failing_since: float | None = None
        while k < stop:
            stopping = self.stop is not None and self.stop.is_set()
            try:
                self._step(spec, run_id, period, sim.id, k, state, prior, state_path, model_fp)
                if (k + 1) % self.snapshot_every == 0 or k + 1 == stop or stopping:
                    state.snapshot = self.c.twin.snapshot(sim.id).model_dump(mode="json")
                    self._save_state(run_id, state, state_path)
            except GaveUpWaiting:
                raise
            except (Unavailable, NotFound) as exc:
                now = time.monotonic()
                failing_since = failing_since or now
                if now - failing_since > self.retry_timeout_s:
                    raise
                log.warning("run %s step %d: %s; resuming from the last snapshot", run_id, k, exc)
                time.sleep(min(2.0, 0.2 + (now - failing_since) / 10))
                sim = self._recover(spec, state)
                k = sim.step
                continue
            failing_since = None
            k += 1
            self.steps_run = k - k0
            if self.progress is not None:
                rate = (k - k0) / max(time.monotonic() - t0, 1e-9)
                self.progress(StepProgress(run_id, k, period.n_steps, period.time_utc(k), rate))
            if stopping:
                break
        if k >= period.n_steps:
            run = self._retry(
                lambda: self.c.datastore.update_run(run_id, RunUpdate(status=RunStatus.finished)))
            self._retry(lambda: self.c.twin.delete_simulation(sim.id))
        else:
            run = self._retry(lambda: self.c.datastore.get_run(run_id))
        return run

    # --- one step ------------------------------------------------------------------------
    def _step(self, spec: RunSpec, run_id: str, period: Period, sim_id: str, k: int,
              state: RunState, prior: str | None, state_path: Path,
              model_fp: str | None = None) -> None:
        sc = scenario(spec.scenario)
        if retrain_due(sc, period, k) and str(k) not in state.trained:
            req = self._train_request(spec, run_id, k, prior)
            mv = self._trained_before(run_id, req) or self._train(run_id, req)
            self.c.estimator.set_alias(run_id, ACTIVE_ALIAS, mv.version)
            state.trained[str(k)] = mv.version
            self._save_state(run_id, state, state_path)   # a resume must not train it again
        has_model = bool(state.trained)
        result = self._cycle(period, CycleRequest(
            run_id=run_id, simulation_id=sim_id, step=k,
            model_name=run_id if has_model else None,
            model_alias=ACTIVE_ALIAS if has_model else None,
            warmup=period.is_warmup(k),
            eps_source=EpsSource(sc.eps_source), weight_monetary=sc.weight_monetary,
            model_building_fingerprint=model_fp, strict=not self.allow_degraded,
        ))
        if result.degraded:
            self._degraded_step(DegradedStep(run_id, k, tuple(result.degraded)))
        if result.replayed:
            # The record exists from before an interruption; the restored twin needs its inputs.
            self.c.twin.put_inputs(sim_id, result.inputs)
        self.c.twin.advance(sim_id, expected_step=k)

    def _cycle(self, period: Period, req: CycleRequest) -> CycleResult:
        """The controller's cycle at step k; while a service it needs is unavailable (a
        strict cycle's 503, or the controller itself away), the same step is sent again,
        for up to ``retry_timeout_s``, and the wait is shown (log, progress note). Nothing of
        the step was recorded or applied by a cycle that failed so, and a cycle that did
        record before its answer was lost is answered from its record (``replayed``)."""
        since: float | None = None
        logged = -WAIT_LOG_EVERY_S
        delay = 0.2
        while True:
            try:
                # the record is in the datastore; the step needs only replayed and inputs
                result = self.c.controller.cycle(req, record=False)
            except Unavailable as exc:
                now = time.monotonic()
                since = now if since is None else since
                waited = now - since
                service = str(exc.extra.get("service") or "controller")
                if waited > self.retry_timeout_s:
                    raise GaveUpWaiting(
                        f"run {req.run_id} step {req.step}: the {service} was unavailable for "
                        f"{waited:.0f} s, longer than the wait allowed ({self.retry_timeout_s:g}"
                        f" s, EMS_SERVICE_WAIT_S): {exc.detail}", service=service) from exc
                if waited - logged >= WAIT_LOG_EVERY_S:
                    logged = waited
                    log.warning("run %s step %d: waiting for the %s (%.0f of %g s): %s",
                                req.run_id, req.step, service, waited, self.retry_timeout_s,
                                exc.detail)
                if self.progress is not None:
                    self.progress(StepProgress(
                        req.run_id, req.step, period.n_steps, period.time_utc(req.step), 0.0,
                        note=f"waiting for the {service} ({waited:.0f} of "
                             f"{self.retry_timeout_s:g} s)"))
                time.sleep(delay)
                delay = min(delay * 2, 2.0)
                continue
            if since is not None:
                log.warning("run %s step %d: the step went through after %.1f s of waiting",
                            req.run_id, req.step, time.monotonic() - since)
            return result

    def _degraded_step(self, degraded: DegradedStep) -> None:
        """A study stops at a degraded step (unless they are allowed); else it is kept."""
        if not self.allow_degraded:
            raise DegradedStepError(degraded)
        if (degraded.run_id, degraded.step) not in self.degraded:
            log.warning("run %s step %d degraded: %s", degraded.run_id, degraded.step,
                        "; ".join(degraded.reasons))
        self.degraded[(degraded.run_id, degraded.step)] = degraded

    def _train(self, run_id: str, req: TrainRequest) -> ModelVersion:
        """Train with the request's idempotency key: an attempt whose answer was lost (a
        time-out while the estimator went on training) and its retry make one version."""
        return self.c.estimator.train(run_id, req, idempotency_key=training_key(run_id, req),
                                      timeout_s=self.c.train_timeout_s)

    # --- helpers -------------------------------------------------------------------------
    def _train_request(self, spec: RunSpec, run_id: str, k: int, prior: str | None
                       ) -> TrainRequest:
        """The training the scenario does before the cycle at step ``k``."""
        period = spec.period
        as_of = period.time_utc(k)
        sels = training_selections(scenario(spec.scenario), run_id=run_id, as_of_utc=as_of,
                                   prior_run_id=prior, own_has_data=k > period.warmup_steps)
        return TrainRequest(selections=sels, as_of=as_of, seed=self.options.seed,
                            note=f"{spec.scenario} {spec.year} step {k}")

    def _restore_model(self, spec: RunSpec, run_id: str, state: RunState, prior: str | None,
                       state_path: Path) -> None:
        """Make the run's latest training the active model again.

        Where the estimator kept it (a resume on the same stack), that version is found and
        nothing changes. A run resumed on another machine (the Ray executor retrying it on
        another node, with the run's state but a fresh estimator) trains it again: the same
        data, as-of time and seed give the same model (training is deterministic, issue 18).

        A study waits for an estimator that is away (up to ``retry_timeout_s``); with
        ``allow_degraded`` it is not waited for: the controller degrades to ε̃ = 0 until it is
        back with its registry, as it does mid-run.
        """
        if not state.trained:
            return
        last = max(state.trained, key=int)
        req = self._train_request(spec, run_id, int(last), prior)

        def restore() -> ModelVersion:
            mv = self._trained_before(run_id, req) or self._train(run_id, req)
            self.c.estimator.set_alias(run_id, ACTIVE_ALIAS, mv.version)
            return mv

        try:
            mv = restore() if self.allow_degraded else self._retry(restore)
        except Unavailable as exc:
            if not self.allow_degraded:
                raise
            log.warning("run %s: its model cannot be checked now (%s); continuing", run_id, exc)
            return
        if mv.version != state.trained[last]:
            log.info("run %s: the model of step %s trained again as version %d (was %d)",
                     run_id, last, mv.version, state.trained[last])
        state.trained[last] = mv.version
        self._save_state(run_id, state, state_path)

    def _save_state(self, run_id: str, state: RunState, path: Path) -> None:
        state.save(path)
        if self.on_state is not None:
            self.on_state(run_id, state)

    def _trained_before(self, run_id: str, req: TrainRequest) -> ModelVersion | None:
        """The version an earlier attempt of this training made, if any.

        A training whose answer was lost (a timeout on a loaded machine, a killed
        orchestrator) is not repeated on resume: the version it registered — same note (run,
        step), as-of time and seed — is taken, so a run's model versions are the same however
        often it was interrupted (issue 18).
        """
        try:
            versions = self.c.estimator.versions(run_id)
        except NotFound:
            return None
        same = [v for v in versions if v.note == req.note and v.as_of == req.as_of
                and v.seed == req.seed and v.selections == req.selections]
        return same[0] if same else None

    def _recorded_code_version(self, run_id: str) -> str:
        """The code version a run records: the one it was created by, if it exists (a resume
        after a code change keeps its identity, and says so), else this code's."""
        mine = code_version()
        try:
            recorded = self._retry(lambda: self.c.datastore.get_run(run_id)).code_version
        except NotFound:
            return mine
        if recorded != mine:
            log.warning("run %s was created by code %s and continues with %s", run_id,
                        recorded, mine)
        return recorded

    def _model_building(self, spec: RunSpec, run_id: str) -> Building | None:
        """The controller's model description of the run: None (the controller's own) unless
        the scenario identifies one from an S0 run. A run that exists keeps the one it was
        created with; a new one gets it identified now (``identified.identified_model``)."""
        sc = scenario(spec.scenario)
        if sc.model_offset is None:
            return None
        try:
            existing = self._retry(lambda: self.c.datastore.get_run(run_id))
        except NotFound:
            existing = None
        if existing is not None and MODEL_BUILDING_KEY in (existing.config or {}):
            return Building.model_validate(existing.config[MODEL_BUILDING_KEY])
        from services.orchestrator.run.identified import identified_model

        source = self.options.run_id(RunSpec("S0", spec.year + sc.model_offset, spec.period,
                                             spec.dataset))
        return self._retry(lambda: identified_model(
            self.c.datastore, source, self.building, self.data_dir,
            needed_by=f"{spec.scenario} {spec.year}"))

    def _run_create(self, spec: RunSpec, run_id: str, code: str,
                    model: Building | None = None) -> RunCreate:
        p = spec.period
        return RunCreate(
            run_id=run_id, scenario=spec.scenario, year=spec.year, dataset=spec.dataset,
            building_fingerprint=self.building.fingerprint(), code_version=code,
            config={
                "start_local": p.start_local.isoformat(), "end_local": p.end_local.isoformat(),
                "warmup_days": p.warmup_days, "sim_start_utc": p.sim_start_utc.isoformat(),
                "n_steps": p.n_steps, "warmup_steps": p.warmup_steps,
                "seed": self.options.seed, "tag": self.options.tag,
                "sensor_noise_sigma_k": self.options.sensor_noise_sigma_k,
                "scenario": scenario(spec.scenario).description,
                "prior_run_id": self._prior_run_id(spec),
                **self._controller_config(spec),
                **self._model_config(spec, model),
            },
        )

    def _model_config(self, spec: RunSpec, model: Building | None) -> dict[str, Any]:
        """The controller's model description, when it is not the controller's own (nothing
        for the other scenarios, so their run records stay as they were)."""
        if model is None:
            return {}
        source = (model.provenance or {}).get("source", {}).get("run_id")
        return {MODEL_SOURCE_KEY: source, MODEL_BUILDING_KEY: model.model_dump(mode="json")}

    @staticmethod
    def _controller_config(spec: RunSpec) -> dict[str, Any]:
        """How the scenario's cycles differ from the default ones (nothing for S0–S5, so their
        run records stay as they were)."""
        sc = scenario(spec.scenario)
        out: dict[str, Any] = {}
        if sc.eps_source != EpsSource.estimator.value:
            out["eps_source"] = sc.eps_source
        if sc.weight_monetary is not None:
            out["weight_monetary"] = sc.weight_monetary
        return out

    def _prior_run_id(self, spec: RunSpec) -> str | None:
        off = scenario(spec.scenario).prior_offset
        if off is None:
            return None
        prior = RunSpec("S0", spec.year + off, spec.period, spec.dataset)
        return self.options.run_id(prior)

    def _simulation(self, spec: RunSpec, state: RunState) -> Simulation:
        if state.snapshot is not None:
            return self._recover(spec, state)
        return self._retry(lambda: self.c.twin.create_simulation(SimulationCreate(
            dataset=spec.dataset, year=spec.year, start_utc=spec.period.sim_start_utc,
            seed=self.options.seed, sensor_noise_sigma_k=self.options.sensor_noise_sigma_k)))

    def _recover(self, spec: RunSpec, state: RunState) -> Simulation:
        """The twin at the last snapshot: the same simulation if it still has it, else a new one."""
        if state.snapshot is None:
            return self._simulation(spec, state)
        snap = Snapshot.model_validate(state.snapshot)

        def restore() -> Simulation:
            try:
                return self.c.twin.restore(snap.simulation.id, snap)
            except NotFound:
                return self.c.twin.create_from_snapshot(snap)

        return self._retry(restore)

    def _retry(self, fn: Callable[[], T]) -> T:
        """Call ``fn``, waiting out an unreachable service for up to ``retry_timeout_s``."""
        deadline = time.monotonic() + self.retry_timeout_s
        delay = 0.2
        while True:
            try:
                return fn()
            except Unavailable:
                if time.monotonic() > deadline:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, 2.0)
