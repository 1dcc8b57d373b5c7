"""In-memory fakes of the controller's ports, for tests (STYLE.md: ports with fakes).

:class:`FakeGateway` simulates the building with the gray-box model itself plus a known extra
heat flow, so a cycle's residual ε(k−1) has a value the test knows.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np

from shared.building import Building
from shared.errors import Conflict, InvalidInput, NotFound, Unavailable
from shared.model import (
    discrete_model,
    predict_one_step,
    q_other_kw,
    stack_disturbances,
    stack_inputs,
)
from shared.plant import battery_energy_next_kwh, boiler_heat_kw, grid_power_kw
from shared.schemas.datastore import Run, RunCreate, StepRecord
from shared.schemas.estimator import Prediction, PredictRequest
from shared.schemas.gateway import (
    Delivered,
    Forecast,
    Inputs,
    Measurement,
    Observation,
    PointQuality,
    Quality,
)


def synthetic_boundary(step: int) -> tuple[float, float, float]:
    """θ_air [°C], P_dem [kW] (≤ 0) and P_pv [kW] (≥ 0) of a simple daily cycle at a step."""
    phase = 2 * np.pi * (step % 48) / 48
    theta_air = 5.0 + 5.0 * np.sin(phase - np.pi / 2)
    p_dem = -250.0 - 60.0 * max(np.sin(phase - np.pi / 2), 0.0)
    p_pv = max(0.0, 400.0 * np.sin(phase - np.pi / 2))
    return float(theta_air), float(p_dem), float(p_pv)


class FakeGateway:
    """A gray-box 'building' with an extra known residual, stepped explicitly by ``advance``."""

    def __init__(
        self,
        building: Building,
        *,
        start_utc: datetime = datetime(2023, 1, 1, tzinfo=UTC),
        extra_eps_k: np.ndarray | None = None,
        boundary: Callable[[int], tuple[float, float, float]] = synthetic_boundary,
        simulation_id: str = "sim-1",
    ) -> None:
        self.b = building
        self.model = discrete_model(building)
        self.q_other = q_other_kw(building, building.ocp.theta_ground_mean_degc)
        self.start_utc = start_utc
        self.extra_eps_k = (np.zeros(building.n_zones) if extra_eps_k is None
                            else np.asarray(extra_eps_k, float))
        self.boundary = boundary
        self.simulation_id = simulation_id
        self.step = 0
        self.theta = np.array(building.initial_state.theta_degc, float)
        self.e_bat = float(building.initial_state.e_bat_kwh)
        self.inputs: dict[int, Inputs] = {}
        self.delivered: Delivered | None = None
        self.put_calls = 0
        self.down = False
        self.quality: dict[str, Quality] = {}   # points to report with another quality than good
        self.theta_override: np.ndarray | None = None   # what a broken sensor reports

    def _check(self, simulation_id: str) -> None:
        if self.down:
            raise Unavailable("gateway unreachable (fake)")
        if simulation_id != self.simulation_id:
            raise NotFound(f"no simulation {simulation_id!r}")

    def time_utc(self, step: int) -> datetime:
        return self.start_utc + timedelta(seconds=self.b.ocp.ts_s * step)

    def measurements(self, simulation_id: str) -> Measurement:
        self._check(simulation_id)
        theta_air, p_dem, p_pv = self.boundary(self.step)
        n_srv = len(self.b.server_idx)
        theta = self.theta if self.theta_override is None else self.theta_override
        return Measurement(
            step=self.step, time_utc=self.time_utc(self.step), theta_degc=theta.tolist(),
            e_bat_kwh=self.e_bat, theta_air_degc=theta_air, p_dem_kw=p_dem,
            p_server_kw=[-m for m in self.b.plant.server_loads_mean_kw][:n_srv], p_pv_kw=p_pv,
            delivered=self.delivered,
            quality={n: PointQuality(quality=q, detail="fake") for n, q in self.quality.items()},
        )

    def forecast(self, simulation_id: str, horizon: int) -> Forecast:
        self._check(simulation_id)
        steps = range(self.step, self.step + horizon)
        vals = np.array([self.boundary(s) for s in steps])
        tz = ZoneInfo(self.b.site.timezone)
        local = [self.time_utc(s).astimezone(tz) for s in steps]
        return Forecast(
            start_step=self.step, time_utc=[self.time_utc(s) for s in steps],
            theta_air_degc=vals[:, 0].tolist(), p_dem_kw=vals[:, 1].tolist(),
            p_server_kw=[[-m for m in self.b.plant.server_loads_mean_kw] for _ in steps],
            p_pv_kw=vals[:, 2].tolist(),
            tod_h=[t.hour + t.minute / 60 for t in local], dow=[t.weekday() for t in local],
            theta_air_past_degc=[self.boundary(self.step - 2)[0], self.boundary(self.step - 1)[0]],
        )

    def put_inputs(self, simulation_id: str, inputs: Inputs) -> Inputs:
        self._check(simulation_id)
        if inputs.step != self.step:
            raise Conflict(f"inputs for step {inputs.step}, gateway at {self.step}")
        if len(inputs.q_heat_kw) != len(self.b.building_idx):
            raise InvalidInput("q_heat_kw has the wrong length")
        self.put_calls += 1
        self.inputs[self.step] = inputs
        return inputs

    def advance(self) -> None:
        """Apply the inputs of the current step through the gray-box model plus extra_eps."""
        inp = self.inputs.get(self.step)
        if inp is None:
            raise Conflict(f"no inputs for step {self.step}")
        theta_air, p_dem, p_pv = self.boundary(self.step)
        u = stack_inputs(np.array(inp.q_heat_kw), np.array(inp.q_cool_kw))
        d = stack_disturbances(theta_air, self.q_other)
        self.theta = predict_one_step(self.model, self.theta, u, d, self.extra_eps_k)
        plant = self.b.plant
        self.e_bat = battery_energy_next_kwh(self.e_bat, inp.p_bat_kw, self.b.ocp.ts_h)
        self.delivered = Delivered(
            q_heat_kw=inp.q_heat_kw, q_cool_kw=inp.q_cool_kw, p_bat_kw=inp.p_bat_kw,
            p_chp_kw=inp.p_chp_kw,
            q_rad_kw=max(boiler_heat_kw(plant, sum(inp.q_heat_kw), inp.p_chp_kw), 0.0),
            p_grid_kw=grid_power_kw(plant, inp.p_bat_kw, inp.p_chp_kw, sum(inp.q_cool_kw),
                                    p_dem, p_pv),
        )
        self.step += 1


class FakeOracle:
    """The residual oracle of a :class:`FakeGateway`: its building is the gray-box model plus
    ``extra_eps_k`` with nothing clipped, so the true ε(n|k) is ``extra_eps_k`` along any plan."""

    def __init__(self, gateway: FakeGateway) -> None:
        self.gateway = gateway
        self.calls: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.down = False

    def residuals(self, simulation_id: str, step: int, q_heat_kw: np.ndarray,
                  q_cool_kw: np.ndarray) -> np.ndarray:
        self.gateway._check(simulation_id)
        if self.down:
            raise Unavailable("oracle unreachable (fake)")
        if step != self.gateway.step:
            raise Conflict(f"oracle asked at step {step}, gateway at {self.gateway.step}")
        qh, qc = np.asarray(q_heat_kw, float), np.asarray(q_cool_kw, float)
        if qh.shape[1:] != (len(self.gateway.b.building_idx),) or qc.shape[0] != qh.shape[0]:
            raise InvalidInput(f"plan shapes {qh.shape}, {qc.shape} do not fit the building")
        self.calls.append((step, qh.copy(), qc.copy()))
        return np.tile(self.gateway.extra_eps_k, (qh.shape[0], 1))


class FakeObservingGateway(FakeGateway):
    """A fake gateway that also serves ``observation`` (one request per cycle)."""

    def __init__(self, building: Building, **kw: object) -> None:
        super().__init__(building, **kw)  # type: ignore[arg-type]
        self.observations = 0

    def observation(self, simulation_id: str, horizon: int) -> Observation:
        self.observations += 1
        return Observation(measurement=self.measurements(simulation_id),
                           forecast=self.forecast(simulation_id, horizon))


class FakeEstimator:
    """Answers a constant ε̃ per zone for every horizon step; can be made unreachable."""

    def __init__(self, eps_k: np.ndarray, *, version: int = 1) -> None:
        self.eps_k = np.asarray(eps_k, float)
        self.version = version
        self.down = False
        self.calls: list[PredictRequest] = []

    def predict(self, request: PredictRequest) -> Prediction:
        self.calls.append(request)
        if self.down:
            raise Unavailable("estimator unreachable (fake)")
        rows = request.features.n_rows
        return Prediction(model=request.model, version=request.version or self.version,
                          eps_k=np.tile(self.eps_k, (rows, 1)).tolist())


class FakeRecorder:
    """The datastore's step idempotence rules, in memory."""

    def __init__(self) -> None:
        self.runs: dict[str, Run] = {}
        self.steps: dict[str, dict[int, StepRecord]] = {}
        self.writes = 0
        self.run_reads = 0

    def add_run(self, run_id: str, *, scenario: str = "S0", year: int = 2023,
                config: dict[str, Any] | None = None) -> Run:
        run = Run(run_id=run_id, scenario=scenario, year=year, dataset="synthetic",
                  building_fingerprint="x", code_version="test", config=config or {},
                  created_utc=datetime(2023, 1, 1, tzinfo=UTC))
        self.runs[run_id] = run
        self.steps.setdefault(run_id, {})
        return run

    def get_run(self, run_id: str) -> Run | None:
        self.run_reads += 1
        return self.runs.get(run_id)

    def get_step(self, run_id: str, step: int) -> StepRecord | None:
        if run_id not in self.runs:
            raise NotFound(f"no run {run_id!r}")
        return self.steps[run_id].get(step)

    def write_step(self, run_id: str, record: StepRecord) -> None:
        if run_id not in self.runs:
            raise NotFound(f"no run {run_id!r}")
        old = self.steps[run_id].get(record.step)
        if old is not None:
            if old != record:
                raise Conflict(f"step {record.step} of run {run_id} holds different content")
            return
        self.writes += 1
        self.steps[run_id][record.step] = record

    def last_step(self, run_id: str) -> int | None:
        steps = self.steps.get(run_id) or {}
        return max(steps) if steps else None

    def create_run(self, body: RunCreate) -> Run:
        run = self.runs.get(body.run_id or "")
        if run is None:
            run = self.add_run(body.run_id or "run", scenario=body.scenario, year=body.year)
        return run
