"""The twin service's core: simulations side by side, each an engine plus boundary data.

Step bookkeeping, idempotent advance, input validation, forecasts and snapshots live here,
independent of HTTP and of which engine simulates the building (DESIGN §3, §7).

Decisions (documented in the API too):

* Advancing step k needs inputs written for k; without them the advance is a 409 (a gateway
  that silently held old set-points would hide a controller that stopped writing).
* Writing inputs for k twice with the same content is a no-op; different content is a 409.
* ``advance(expected_step=k)`` after k → k+1 already happened returns the simulation without
  advancing again; any other mismatch is a 409.
* The measurement at step k uses the boundary values at time k; ``delivered`` and ``p_grid_kw``
  are over the step k−1 → k.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import json
import threading
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np
import pandas as pd

from services.twin.boundary import BoundaryBlock, BoundarySource, check_frame
from services.twin.engine import EngineFactory, EngineOptions, TwinEngine
from services.twin.oracle import residuals_along
from shared.building import Building
from shared.errors import Conflict, InvalidInput, NotFound
from shared.model import DiscreteModel, discrete_model, q_other_kw
from shared.schemas.gateway import (
    DELIVERED_PREFIX,
    CompleteDelivered,
    CompleteMeasurement,
    Forecast,
    Inputs,
    Observation,
    PointQuality,
    Simulation,
    SimulationCreate,
    Snapshot,
    quality_names,
)
from shared.schemas.points import points as gateway_points
from shared.schemas.points import validate_inputs
from shared.schemas.twin import ResidualOracle, ResidualOracleRequest

PAST_STEPS = 2  # θ_air at k−2, k−1 for the estimator's lagged features (DESIGN §5)


@dataclass
class _Sim:
    info: Simulation
    engine: TwinEngine
    frame: BoundaryBlock
    frame_start_step: int
    pending: Inputs | None = None
    last_advanced_from: int | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class SimulationManager:
    """All simulations of one twin service."""

    def __init__(self, building: Building, engine_factory: EngineFactory,
                 boundary: BoundarySource, *, engine_kind: str, chunk_steps: int = 14 * 48,
                 max_simulations: int = 64, max_horizon: int = 336) -> None:
        self.building = building
        self.engine_factory = engine_factory
        self.boundary = boundary
        self.engine_kind = engine_kind
        self.chunk_steps = chunk_steps
        self.max_simulations = max_simulations
        self.max_horizon = max_horizon
        self.ts = pd.Timedelta(seconds=building.ocp.ts_s)
        names = quality_names(gateway_points(building))
        # the delivered values (delivered.*) exist from step 1 on
        self._quality_names = {True: names,
                               False: [n for n in names if not n.startswith(DELIVERED_PREFIX)]}
        self._sims: dict[str, _Sim] = {}
        self._lock = threading.Lock()

    # --- lifecycle ---------------------------------------------------------------------

    def _time(self, info: Simulation, step: int) -> pd.Timestamp:
        return pd.Timestamp(info.start_utc) + step * self.ts

    def _load(self, info: Simulation, first_step: int, last_step: int) -> tuple[BoundaryBlock, int]:
        """Boundary rows for steps first_step..last_step−1 (first_step clipped for the past)."""
        try:
            frame = self.boundary.load_span(info.dataset, self._time(info, first_step),
                                            self._time(info, last_step))
        except (NotFound, InvalidInput) as exc:
            raise InvalidInput(f"boundary data unavailable: {exc.detail}", dataset=info.dataset) from exc
        check_frame(frame, self.building, info.dataset)
        return BoundaryBlock(frame, self.building), first_step

    def _load_chunk(self, info: Simulation, first: int, last: int) -> tuple[BoundaryBlock, int]:
        """Like ``_load`` but with the lagged past before ``first`` where the data set has it."""
        try:
            return self._load(info, first - PAST_STEPS, last)
        except InvalidInput:  # the data set may begin at ``first``
            return self._load(info, first, last)

    def _rows(self, sim: _Sim, first: int, last: int) -> slice:
        """Positions in ``sim.frame`` of steps first..last−1, loading a new chunk when needed."""
        have_first, have_last = sim.frame_start_step, sim.frame_start_step + len(sim.frame)
        if first < have_first or last > have_last:
            sim.frame, sim.frame_start_step = self._load_chunk(
                sim.info, first, max(last, first + self.chunk_steps))
        i0 = first - sim.frame_start_step
        return slice(i0, min(i0 + (last - first), len(sim.frame)))

    def _new_sim(self, info: Simulation, options: EngineOptions) -> _Sim:
        first = info.step
        frame, first = self._load_chunk(info, first, first + self.chunk_steps)
        engine = self.engine_factory(self.building, options)
        return _Sim(info=info, engine=engine, frame=frame, frame_start_step=first)

    def _options(self, seed: int, sigma_k: float) -> EngineOptions:
        return EngineOptions(seed=seed, sensor_noise_sigma_k=sigma_k)

    def _register(self, sim: _Sim) -> None:
        with self._lock:
            if sim.info.id in self._sims:
                sim.engine.close()
                raise Conflict(f"simulation {sim.info.id} exists already", simulation=sim.info.id)
            if len(self._sims) >= self.max_simulations:
                sim.engine.close()
                raise Conflict(f"the twin runs {self.max_simulations} simulations already; "
                               "delete one first")
            self._sims[sim.info.id] = sim

    def create(self, request: SimulationCreate) -> Simulation:
        sigma = (self.building.twin.sensor_noise_sigma_k if request.sensor_noise_sigma_k is None
                 else request.sensor_noise_sigma_k)
        start = pd.Timestamp(request.start_utc)
        if start != start.floor(self.ts):
            raise InvalidInput(f"start_utc {request.start_utc.isoformat()} is not on a "
                               f"{self.building.ocp.ts_s} s step boundary", field="start_utc")
        info = Simulation(id=uuid.uuid4().hex[:12], dataset=request.dataset, year=request.year,
                          start_utc=request.start_utc, step=0, time_utc=request.start_utc,
                          seed=request.seed, sensor_noise_sigma_k=sigma, engine=self.engine_kind)
        sim = self._new_sim(info, self._options(request.seed, sigma))
        self._register(sim)
        return sim.info.model_copy()

    def _get(self, sim_id: str) -> _Sim:
        with self._lock:
            sim = self._sims.get(sim_id)
        if sim is None:
            raise NotFound(f"no simulation {sim_id!r}", simulation=sim_id)
        return sim

    def list_all(self) -> list[Simulation]:
        with self._lock:
            sims = list(self._sims.values())
        return [self._info(s) for s in sims]

    def _info(self, sim: _Sim) -> Simulation:
        return sim.info.model_copy(update={"inputs_set": sim.pending is not None})

    def get(self, sim_id: str) -> Simulation:
        return self._info(self._get(sim_id))

    def delete(self, sim_id: str) -> None:
        with self._lock:
            sim = self._sims.pop(sim_id, None)
        if sim is None:
            raise NotFound(f"no simulation {sim_id!r}", simulation=sim_id)
        with sim.lock:
            sim.engine.close()

    def close(self) -> None:
        with self._lock:
            sims, self._sims = list(self._sims.values()), {}
        for sim in sims:
            with sim.lock:
                sim.engine.close()

    # --- stepping ------------------------------------------------------------------------

    def measurements(self, sim_id: str) -> CompleteMeasurement:
        sim = self._get(sim_id)
        with sim.lock:
            return self._measure(sim)

    def _measure(self, sim: _Sim) -> CompleteMeasurement:
        """The measurement at the current step (``sim.lock`` held)."""
        k = sim.info.step
        i = self._rows(sim, k, k + 1).start
        row = sim.frame.row(i)
        out = sim.engine.outputs()
        servers = [float(v) for v in row.p_server_kw]
        delivered = None
        if out.delivered is not None:
            d = out.delivered
            delivered = CompleteDelivered(q_heat_kw=[float(v) for v in d.q_heat_kw],
                                  q_cool_kw=[float(v) for v in d.q_cool_kw],
                                  p_bat_kw=d.p_bat_kw, p_chp_kw=d.p_chp_kw, q_rad_kw=d.q_rad_kw,
                                  p_grid_kw=d.p_grid_kw)
        # A simulation measures every point at the step's time, all of them good.
        t = sim.info.time_utc
        good = PointQuality(source_time_utc=t, receive_time_utc=t)
        names = self._quality_names[delivered is not None]
        return CompleteMeasurement(step=k, time_utc=t,
                                   theta_degc=[float(v) for v in out.theta_degc],
                                   e_bat_kwh=out.e_bat_kwh, theta_air_degc=row.theta_air_degc,
                                   p_dem_kw=row.p_dem_kw, p_server_kw=servers,
                                   p_pv_kw=row.p_pv_kw, delivered=delivered,
                                   quality={n: good for n in names})

    def observation(self, sim_id: str, horizon: int) -> Observation:
        """The measurement and the forecast at the same step k, read under one lock."""
        self._check_horizon(horizon)
        sim = self._get(sim_id)
        with sim.lock:
            return Observation(measurement=self._measure(sim),
                               forecast=self._forecast(sim, horizon))

    def put_inputs(self, sim_id: str, inputs: Inputs) -> Simulation:
        sim = self._get(sim_id)
        validate_inputs(self.building, inputs)  # before any state is looked at: 422 first
        with sim.lock:
            k = sim.info.step
            if inputs.step != k:
                raise Conflict(f"inputs are for step {inputs.step} but the simulation is at "
                               f"step {k}", step=k)
            if sim.pending is not None:
                if sim.pending.model_dump() != inputs.model_dump():
                    raise Conflict(f"different inputs for step {k} were written already",
                                   step=k)
                return self._info(sim)
            sim.pending = inputs.model_copy()
            return self._info(sim)

    def advance(self, sim_id: str, expected_step: int) -> Simulation:
        sim = self._get(sim_id)
        with sim.lock:
            k = sim.info.step
            if expected_step == k - 1 and sim.last_advanced_from == k - 1:
                return self._info(sim)  # a retried request: already advanced
            if expected_step != k:
                raise Conflict(f"the simulation is at step {k}, not {expected_step}", step=k)
            if sim.pending is None:
                raise Conflict(f"no inputs were written for step {k}; PUT them first", step=k)
            try:
                rows = self._rows(sim, k, k + 2)  # k for the step, k+1 for the next measurement
            except InvalidInput as exc:
                raise Conflict(f"cannot advance past step {k}: {exc.detail}", step=k) from exc
            if rows.stop - rows.start < 2:
                raise Conflict(f"the data set ends before step {k + 1}", step=k)
            command = validate_inputs(self.building, sim.pending)
            sim.engine.step(sim.frame.row(rows.start), command, self.building.ocp.ts_s)
            new_time = self._time(sim.info, k + 1).to_pydatetime()
            sim.info = sim.info.model_copy(update={"step": k + 1, "time_utc": new_time})
            sim.pending = None
            sim.last_advanced_from = k
            return self._info(sim)

    def _check_horizon(self, horizon: int) -> None:
        if not 1 <= horizon <= self.max_horizon:
            raise InvalidInput(f"horizon must lie in 1..{self.max_horizon}, got {horizon}",
                               field="horizon")

    def forecast(self, sim_id: str, horizon: int) -> Forecast:
        self._check_horizon(horizon)
        sim = self._get(sim_id)
        with sim.lock:
            return self._forecast(sim, horizon)

    def _forecast(self, sim: _Sim, horizon: int) -> Forecast:
        """Boundary signals for k..k+horizon−1 (``sim.lock`` held)."""
        k = sim.info.step
        rows = self._rows(sim, k, k + horizon)
        if rows.stop - rows.start < horizon:
            raise InvalidInput(f"the data set ends before step {k + horizon - 1}",
                               field="horizon")
        past = self._past_theta(sim, k)
        block = sim.frame
        c = block.cols
        return Forecast(
            start_step=k,
            time_utc=block.times[rows],
            theta_air_degc=c["theta_air_degc"][rows].tolist(),
            p_dem_kw=c["p_dem_kw"][rows].tolist(),
            p_server_kw=block.servers[rows].tolist(),
            p_pv_kw=c["p_pv_kw"][rows].tolist(),
            tod_h=c["tod_h"][rows].tolist(),
            dow=[int(v) for v in c["dow"][rows]],
            theta_air_past_degc=past,
        )

    def _past_theta(self, sim: _Sim, k: int) -> list[float]:
        """θ_air at k−2, k−1; from the data set even before step 0 where it has them."""
        first = k - PAST_STEPS
        if first >= sim.frame_start_step:
            return sim.frame.cols["theta_air_degc"][self._rows(sim, first, k)].tolist()
        block, _ = self._load(sim.info, first, k)
        return block.cols["theta_air_degc"].tolist()

    # --- the residual oracle (twin only) -----------------------------------------------

    @functools.cached_property
    def _gray_box(self) -> tuple[DiscreteModel, np.ndarray]:
        """The controller's model and its constant Q_other (as the recorded residual uses)."""
        b = self.building
        return discrete_model(b), q_other_kw(b, b.ocp.theta_ground_mean_degc)

    def residual_oracle(self, sim_id: str, request: ResidualOracleRequest) -> ResidualOracle:
        """ε(n|k) along a plan from the current step k; the simulation is left as it was.

        422 for a plan that does not fit the building or its bounds, or runs past the data
        set; 409 when ``request.step`` is not the simulation's current step.
        """
        sim = self._get(sim_id)
        b, n = self.building, request.horizon
        if n > self.max_horizon:
            raise InvalidInput(f"the plan has {n} steps, at most {self.max_horizon} are served",
                               field="q_heat_kw")
        commands = []
        for i, (qh, qc) in enumerate(zip(request.q_heat_kw, request.q_cool_kw, strict=True)):
            try:
                commands.append(validate_inputs(b, Inputs(step=request.step, q_heat_kw=qh,
                                                          q_cool_kw=qc, p_bat_kw=0.0,
                                                          p_chp_kw=0.0)))
            except InvalidInput as exc:
                raise InvalidInput(f"plan row {i}: {exc.detail}", row=i) from exc
        model, q_other = self._gray_box
        with sim.lock:
            k = sim.info.step
            if request.step != k:
                raise Conflict(f"the oracle was asked at step {request.step} but the simulation "
                               f"is at step {k}", step=k)
            # the boundary cache is put back too: the simulation is left exactly as it was
            frame, frame_start = sim.frame, sim.frame_start_step
            try:
                rows = self._rows(sim, k, k + n)
                if rows.stop - rows.start < n:
                    raise InvalidInput(f"the data set ends before step {k + n - 1}: a plan of "
                                       f"{n} steps from step {k} runs past it", field="q_heat_kw")
                boundary = [sim.frame.row(i) for i in range(rows.start, rows.stop)]
            finally:
                sim.frame, sim.frame_start_step = frame, frame_start
            trace = residuals_along(sim.engine, model, q_other, boundary, commands,
                                    b.ocp.ts_s)
        return ResidualOracle(step=k, eps_k=trace.eps_k.tolist(),
                              theta_degc=trace.theta_degc.tolist(),
                              q_heat_delivered_kw=trace.q_heat_delivered_kw.tolist(),
                              q_cool_delivered_kw=trace.q_cool_delivered_kw.tolist())

    # --- snapshots ----------------------------------------------------------------------

    def snapshot(self, sim_id: str) -> Snapshot:
        sim = self._get(sim_id)
        with sim.lock:
            blob = sim.engine.get_state()
            info = self._info(sim)
            pending = sim.pending.model_dump_json() if sim.pending is not None else ""
            last = -1 if sim.last_advanced_from is None else sim.last_advanced_from
        return Snapshot(simulation=info, fmu_state_b64=base64.b64encode(blob).decode(), extra={
            "building_fingerprint": self.building.fingerprint(),
            "engine": self.engine_kind,
            "boundary_time_utc": info.time_utc.isoformat(),
            "pending_inputs": pending,
            "last_advanced_from": last,
            "state_sha256": hashlib.sha256(blob).hexdigest(),
            "snapshot_created_utc": datetime.now(UTC).isoformat(),
        })

    def _check_snapshot(self, snap: Snapshot) -> tuple[bytes, Inputs | None, int | None]:
        extra = snap.extra
        if extra.get("building_fingerprint") != self.building.fingerprint():
            raise InvalidInput("the snapshot was taken with another building description",
                               field="extra.building_fingerprint")
        if extra.get("engine") != self.engine_kind:
            raise InvalidInput(f"the snapshot comes from a {extra.get('engine')!r} twin, this "
                               f"one runs {self.engine_kind!r}", field="extra.engine")
        try:
            blob = base64.b64decode(snap.fmu_state_b64, validate=True)
        except ValueError as exc:
            raise InvalidInput("fmu_state_b64 is not valid base64", field="fmu_state_b64") from exc
        if hashlib.sha256(blob).hexdigest() != extra.get("state_sha256"):
            raise InvalidInput("the snapshot's state does not match its SHA-256",
                               field="fmu_state_b64")
        info = snap.simulation
        if info.step < 0:
            raise InvalidInput("a snapshot's step must be ≥ 0", field="simulation.step")
        expected_time = self._time(info, info.step)
        if pd.Timestamp(info.time_utc) != expected_time:
            raise InvalidInput("the snapshot's time_utc does not match start_utc + step·ts",
                               field="simulation.time_utc")
        pending_raw = extra.get("pending_inputs", "")
        pending = None
        if pending_raw:
            try:
                pending = Inputs.model_validate(json.loads(str(pending_raw)))
            except ValueError as exc:
                raise InvalidInput(f"the snapshot's pending inputs are invalid: {exc}",
                                   field="extra.pending_inputs") from exc
            validate_inputs(self.building, pending)
            if pending.step != info.step:
                raise InvalidInput("the snapshot's pending inputs are for another step",
                                   field="extra.pending_inputs")
        last_raw = extra.get("last_advanced_from", -1)
        if not isinstance(last_raw, int):
            raise InvalidInput("last_advanced_from must be an integer", field="extra.last_advanced_from")
        last = None if last_raw < 0 else last_raw
        return blob, pending, last

    def restore(self, sim_id: str, snap: Snapshot) -> Simulation:
        """Put a snapshot into an existing simulation (its id and dataset must match)."""
        sim = self._get(sim_id)
        blob, pending, last = self._check_snapshot(snap)
        info = snap.simulation
        if (info.dataset, info.start_utc, info.seed) != (sim.info.dataset, sim.info.start_utc,
                                                         sim.info.seed):
            raise InvalidInput("the snapshot is of a simulation with another data set, start "
                               "or seed; create a new simulation from it instead",
                               field="simulation")
        with sim.lock:
            frame, first = self._load_chunk(info, info.step, info.step + self.chunk_steps)
            previous = sim.engine.get_state()
            sim.engine.set_state(blob)
            try:
                _check_finite(sim.engine)
            except InvalidInput:
                sim.engine.set_state(previous)
                raise
            sim.frame, sim.frame_start_step = frame, first
            sim.info = info.model_copy(update={"id": sim.info.id, "inputs_set": False})
            sim.pending, sim.last_advanced_from = pending, last
            return self._info(sim)

    def create_from_snapshot(self, snap: Snapshot) -> Simulation:
        """A new simulation (with the snapshot's id) resumed from a snapshot."""
        blob, pending, last = self._check_snapshot(snap)
        info = snap.simulation.model_copy(update={"inputs_set": False, "engine": self.engine_kind})
        with self._lock:
            if info.id in self._sims:
                raise Conflict(f"simulation {info.id} exists; PUT its state instead",
                               simulation=info.id)
        sim = self._new_sim(info, self._options(info.seed, info.sensor_noise_sigma_k))
        try:
            sim.engine.set_state(blob)
            _check_finite(sim.engine)
        except Exception:
            sim.engine.close()
            raise
        sim.pending, sim.last_advanced_from = pending, last
        self._register(sim)
        return self._info(sim)


def _check_finite(engine: TwinEngine) -> None:
    """Refuse a restored state whose temperatures or battery energy are not finite numbers."""
    out = engine.outputs()
    if not (np.isfinite(out.theta_degc).all() and np.isfinite(out.e_bat_kwh)):
        raise InvalidInput("the snapshot's state holds non-finite temperatures or energy",
                           field="fmu_state_b64")
