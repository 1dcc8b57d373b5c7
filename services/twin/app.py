"""The twin service: the building gateway API (DESIGN §7) in front of a simulated building.

``create_app(settings, ports=None)`` wires its :class:`TwinPorts` — the engine (the C twin
FMU, a user FMU through a mapping file, or the fake twin) and the boundary source (the
data-set store) — into a :class:`~services.twin.simulations.SimulationManager`. Nothing is
built at import time; the manager is built at start-up and closed at shutdown.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, FastAPI, Query, Request, Response
from fastapi import Path as PathParam

from services.twin.boundary import BoundarySource, StoreBoundarySource
from services.twin.engine import EngineFactory
from services.twin.fake import fake_engine_factory
from services.twin.fmu_model import FmuEngineFactory
from services.twin.mapped_fmu import MappedFmuFactory
from services.twin.settings import TwinSettings
from services.twin.simulations import SimulationManager
from shared.audit_trail import name_resource
from shared.auth import Requires, Scope
from shared.building import Building, load_building
from shared.schemas.gateway import (
    AdvanceRequest,
    Forecast,
    Inputs,
    Measurement,
    Observation,
    Points,
    Simulation,
    SimulationCreate,
    Snapshot,
)
from shared.schemas.points import points as gateway_points
from shared.schemas.twin import ResidualOracle, ResidualOracleRequest
from shared.service import COMPUTES, create_service_app, json_response, problem_responses

SimId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="simulation id")]

DESCRIPTION = """Building gateway API served by the resEMS digital twin (DESIGN.md §3, §7).

A real building gateway serves the same API. Signs: supply positive, consumption negative.
Steps are the building's `ts_s` (1800 s for the shipped building); step k counts from a simulation's start. Per step: read
`measurements` (step k), `PUT inputs` for step k, `POST advance` with `expected_step = k`.
Advancing without inputs for k is a 409; a retried advance does not advance twice.
`GET observation` returns the measurement and the forecast of step k together. Every
measurement carries a per-point `quality` (the twin's are all `good`, measured at the step's
time); simulations run on the `simulated` clock (see `shared/schemas/gateway.py` for the
`real_time` clock a building gateway serves).
"""


@dataclass(frozen=True)
class TwinPorts:
    """What the twin is wired with: the building, the engine behind it and the boundary data.

    :meth:`from_settings` builds them from the settings (``twin_engine``, ``twin_fmu_path``,
    the data directory); a test replaces any of them there.
    """

    building: Building
    engine_factory: EngineFactory
    engine_kind: str   # "fmu", "mapped-fmu", "fake" or a test's own
    boundary_source: BoundarySource

    @classmethod
    def from_settings(cls, settings: TwinSettings, *, building: Building | None = None,
                      engine_factory: EngineFactory | None = None, engine_kind: str = "custom",
                      boundary_source: BoundarySource | None = None) -> TwinPorts:
        b = building or load_building(settings.building_file)
        if engine_factory is None:
            engine_factory, engine_kind = _engine_factory(settings, b)
        return cls(building=b, engine_factory=engine_factory, engine_kind=engine_kind,
                   boundary_source=boundary_source or StoreBoundarySource(
                       Path(settings.data_dir).resolve(), b))


def _engine_factory(settings: TwinSettings, building: Building) -> tuple[EngineFactory, str]:
    if settings.twin_engine == "fake":
        return fake_engine_factory, "fake"
    if settings.twin_fmu_path is not None:
        return MappedFmuFactory.from_files(settings.twin_fmu_path, settings.twin_fmu_mapping_file,
                                           building, settings.data_dir), "mapped-fmu"
    return FmuEngineFactory(settings.fmu_cache_dir), "fmu"


def create_app(settings: TwinSettings | None = None, *, ports: TwinPorts | None = None) -> FastAPI:
    """The twin app: settings in, ports built (or given), app returned."""
    settings = settings or TwinSettings()
    # absolute paths: fmpy briefly changes the working directory while it loads an FMU library,
    # and a relative data_dir read by another thread at that moment would point elsewhere
    settings = settings.model_copy(update={"data_dir": Path(settings.data_dir).resolve()})
    wired = ports or TwinPorts.from_settings(settings)
    lock = threading.Lock()
    holder: dict[str, SimulationManager] = {}

    def manager() -> SimulationManager:
        with lock:
            if "m" not in holder:
                holder["m"] = SimulationManager(
                    wired.building, wired.engine_factory, wired.boundary_source,
                    engine_kind=wired.engine_kind,
                    chunk_steps=settings.twin_boundary_chunk_steps,
                    max_simulations=settings.twin_max_simulations,
                    max_horizon=settings.twin_max_horizon_steps)
            return holder["m"]

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        manager()  # fail at start-up, not on the first request, if the engine cannot be built
        yield
        with lock:
            m = holder.pop("m", None)
        if m is not None:
            m.close()

    async def ready_check(app: FastAPI) -> dict[str, bool]:
        try:
            manager()
            return {"engine": True}
        except Exception:
            return {"engine": False}

    app = create_service_app(service="twin", settings=settings, description=DESCRIPTION,
                             lifespan=lifespan, ready_check=ready_check)
    app.state.twin_manager = manager
    r = APIRouter(tags=["gateway"])
    # The per-step endpoints (measurements, forecast, observation, inputs, advance) are
    # ``async def``: they run on the event loop, because their work (an FMU step, slicing the
    # data set) takes well under a millisecond and a hop to the thread pool cost more CPU
    # than that (issue 13); their answers are serialized once (``json_response``). The rest
    # stay in the pool (data-set loading, snapshots).

    @r.get("/points", dependencies=[Requires(Scope.READ)], response_model=Points, summary="every measurement and input",
           description="Name, kind, unit, bounds and description of every point; the zone order "
                       "of every per-zone list.")
    def get_points() -> Points:
        return gateway_points(manager().building)

    @r.post("/simulations", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation, status_code=201,
            summary="start a simulation",
            description="A new twin instance for a data set from start_utc (step 0). Several "
                        "simulations run side by side, each with its own FMU instance.")
    def create_simulation(body: SimulationCreate, request: Request) -> Simulation:
        sim = manager().create(body)
        name_resource(request, sim_id=sim.id)
        return sim

    @r.post("/simulations/from-snapshot", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation, status_code=201,
            summary="resume a simulation from a snapshot",
            description="Creates the snapshot's simulation (same id) in this twin and restores "
                        "its state, step and boundary position; 409 if the id exists.")
    def create_from_snapshot(body: Snapshot, request: Request) -> Simulation:
        sim = manager().create_from_snapshot(body)
        name_resource(request, sim_id=sim.id)
        return sim

    @r.get("/simulations", dependencies=[Requires(Scope.READ)], response_model=list[Simulation], summary="all simulations")
    def list_simulations() -> list[Simulation]:
        return manager().list_all()

    @r.get("/simulations/{sim_id}", dependencies=[Requires(Scope.READ)], response_model=Simulation, summary="one simulation")
    def get_simulation(sim_id: SimId) -> Simulation:
        return manager().get(sim_id)

    @r.delete("/simulations/{sim_id}", dependencies=[Requires(Scope.CONTROL)], status_code=204, summary="stop and forget a simulation")
    def delete_simulation(sim_id: SimId) -> Response:
        manager().delete(sim_id)
        return Response(status_code=204)

    @r.get("/simulations/{sim_id}/measurements", dependencies=[Requires(Scope.READ)], response_model=Measurement,
           summary="the measurement at the current step k",
           description="Zone temperatures and battery energy at k, boundary values at time k, "
                       "and what the plant delivered over k−1 → k (None at step 0).")
    async def get_measurements(sim_id: SimId) -> Response:
        return json_response(manager().measurements(sim_id))

    @r.put("/simulations/{sim_id}/inputs", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation,
           summary="write the set-points for step k",
           description="Validated against the bounds of GET /points (422 naming the point; "
                       "nothing changes). Inputs for another step: 409. The same inputs twice: "
                       "no-op; different inputs for the same step: 409.")
    async def put_inputs(sim_id: SimId, body: Inputs) -> Response:
        return json_response(manager().put_inputs(sim_id, body))

    @r.post("/simulations/{sim_id}/advance", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation,
            summary="advance by one step (the building's ts_s)",
            description="Steps the building with the inputs written for k. expected_step must "
                        "be k; repeating a request whose advance already happened returns the "
                        "simulation unchanged; any other step, or no inputs for k: 409.")
    async def advance(sim_id: SimId, body: AdvanceRequest) -> Response:
        return json_response(manager().advance(sim_id, body.expected_step))

    @r.get("/simulations/{sim_id}/forecast", dependencies=[Requires(Scope.READ)], response_model=Forecast,
           summary="boundary signals for k..k+N−1",
           description="Perfect forecasts from the data set, plus θ_air at k−2 and k−1; "
                       "a horizon past the data set's end → 422.")
    async def forecast(sim_id: SimId,
                 horizon: int = Query(48, ge=1, le=settings.twin_max_horizon_steps)) -> Response:
        return json_response(manager().forecast(sim_id, horizon))

    @r.get("/simulations/{sim_id}/observation", dependencies=[Requires(Scope.READ)], response_model=Observation,
           summary="measurement and forecast at step k in one answer",
           description="The measurement at the current step k (as GET measurements) and the "
                       "forecast for k..k+N−1 (as GET forecast), read together: one request "
                       "per cycle instead of two, and both certainly of the same step.")
    async def observation(sim_id: SimId,
                    horizon: int = Query(48, ge=1, le=settings.twin_max_horizon_steps)
                    ) -> Response:
        return json_response(manager().observation(sim_id, horizon))

    @r.get("/simulations/{sim_id}/state", dependencies=[Requires(Scope.READ)], response_model=Snapshot, summary="snapshot",
           description="Serialized engine (FMU) state, step, boundary position and the inputs "
                       "written for k.")
    def get_state(sim_id: SimId) -> Snapshot:
        return manager().snapshot(sim_id)

    @r.put("/simulations/{sim_id}/state", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation, summary="restore",
           description="Restores a snapshot of this simulation (same data set, start and seed).")
    def put_state(sim_id: SimId, body: Snapshot) -> Simulation:
        return manager().restore(sim_id, body)

    app.include_router(r)
    app.include_router(_twin_only_router(manager))
    return app


TWIN_ONLY_TAG = "twin-only"
"""OpenAPI tag of the endpoints a real building gateway does not serve."""


def _twin_only_router(manager: Callable[[], SimulationManager]) -> APIRouter:
    """What only a simulated building can answer (not part of the building gateway API)."""
    r = APIRouter(tags=[TWIN_ONLY_TAG])

    @r.post("/simulations/{sim_id}/residual-oracle", dependencies=[Requires(Scope.READ)], response_model=ResidualOracle,
            summary="twin only: the true residual ε(n|k) along a plan",
            description="**Twin only — not part of the building gateway API; a real building "
                        "cannot answer it.** For the simulation at step k (`step` must be k, "
                        "else 409) and a plan of zone heating/cooling for n = 0..N−1 (the "
                        "controller's plan shapes, units and signs), steps a saved copy of the "
                        "building's state N steps with the data set's boundary signals (no "
                        "sensor noise) and returns ε(n|k) = x(n+1) − (A x(n) + B u(n) + S d(n)), "
                        "formed as the recorded residual is (delivered inputs, θ_air of the data "
                        "set, the gray-box Q_other). The simulation is left exactly as it was. "
                        "Bad shapes, bounds or NaN: 422; a plan past the data set's end: 422.",
            responses=problem_responses(409), openapi_extra={"x-twin-only": True, **COMPUTES})
    def residual_oracle(sim_id: SimId, body: ResidualOracleRequest) -> ResidualOracle:
        return manager().residual_oracle(sim_id, body)

    return r


def _manager(request: Request) -> SimulationManager:  # pragma: no cover - debugging aid
    return request.app.state.twin_manager()
