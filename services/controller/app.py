"""The controller service (DESIGN §7): ``POST /solve`` (pure) and ``POST /cycles``.

``create_app(settings)`` is the one place where the OCP, the clients and the scheduler are
wired; nothing is built at import time. Tests pass their own ports (fakes) instead.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from services.controller.adapters import (
    EstimatorAdapter,
    GatewayAdapter,
    OracleAdapter,
    RecorderAdapter,
)
from services.controller.cycle import Controller
from services.controller.ocp import SOLVER_OPTIONS, available_solvers
from services.controller.ports import Estimator, Gateway, Recorder, ResidualOracle
from services.controller.scheduler import CycleScheduler
from services.controller.settings import ControllerSettings
from services.controller.solving import OcpPool, solve_request
from shared.auth import Requires, Scope
from shared.building import Building, load_building
from shared.clients.base import ServiceClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.clock import ClockSettings
from shared.schemas.controller import CycleRequest, CycleResult, SolveRequest, SolveResult
from shared.service import COMPUTES, create_service_app, json_response, problem_responses

DESCRIPTION = """Model predictive controller of resEMS.

* `POST /solve` — the OCP of DESIGN §2.3 for given state, forecasts, ε̃, prices and month's
  peak: plan, predicted states, every cost term and the solver's diagnostics. Pure.
* `POST /cycles` — one control cycle of a run at step k: measure, ask the estimator for ε̃,
  solve, write the first move to the gateway, record everything in the datastore. Degrades
  (ε̃ = 0, fallback moves) instead of failing, and says so in the record. Against the twin,
  `eps_source: oracle` takes ε̃ from the twin's residual oracle instead (a diagnostic; a
  controller on a real building refuses it with 422).
"""


@dataclass
class ControllerPorts:
    """What the controller is wired with: its building and the three services it talks to.

    :meth:`from_settings` builds the real ones (HTTP clients); tests build fakes.
    ``clients`` are the ones the app owns: ``/ready`` probes them, shutdown closes them.
    """

    building: Building
    gateway: Gateway
    estimator: Estimator | None   # None: no estimator, ε̃ = 0 (flagged in every record)
    recorder: Recorder
    clients: list[ServiceClient] = field(default_factory=list)
    oracle: ResidualOracle | None = None   # twin only; None for a real building

    @classmethod
    def from_settings(cls, settings: ControllerSettings) -> ControllerPorts:
        token, timeout, tls = settings.client_token(), settings.http_timeout_s, settings.client_tls()
        gateway = TwinClient(settings.gateway_url or settings.twin_url, token=token,
                             timeout_s=timeout, tls=tls)
        estimator = EstimatorClient(settings.estimator_url, token=token, timeout_s=timeout,
                                    tls=tls)
        datastore = DatastoreClient(settings.datastore_url, token=token, timeout_s=timeout,
                                    tls=tls)
        # the residual oracle is the twin's alone: a controller on a building gateway has none
        oracle = OracleAdapter(gateway) if settings.gateway_url is None else None
        return cls(building=load_building(settings.building_file),
                   gateway=GatewayAdapter(gateway), estimator=EstimatorAdapter(estimator),
                   recorder=RecorderAdapter(datastore), clients=[gateway, estimator, datastore],
                   oracle=oracle)


def create_app(settings: ControllerSettings | None = None, *,
               ports: ControllerPorts | None = None) -> FastAPI:
    """The controller app: settings in, ports built (or given), app returned."""
    settings = settings or ControllerSettings()
    ports = ports or ControllerPorts.from_settings(settings)
    if settings.schedule_offset_s >= ports.building.ocp.ts_s:
        raise ValueError(f"EMS_SCHEDULE_OFFSET_S = {settings.schedule_offset_s} s must be less "
                         f"than the building's step ({ports.building.ocp.ts_s} s)")
    pool = OcpPool(ports.building)
    controller = Controller(
        ports.building, ports.gateway, ports.estimator, ports.recorder, pool=pool,
        solver=settings.solver, time_limit_s=settings.solver_time_limit_s,
        horizon_steps=settings.horizon_steps, hold_lease_cycles=settings.hold_lease_cycles,
        oracle=ports.oracle,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.solver.upper() in available_solvers():
            pool.warm(controller.horizon, settings.solver.upper())
        scheduler = None
        if (settings.schedule_enabled and settings.gateway_url and settings.schedule_run_id
                and settings.schedule_start_utc is not None):
            scheduler = CycleScheduler(
                controller, run_id=settings.schedule_run_id,
                simulation_id=settings.schedule_simulation_id,
                start_utc=settings.schedule_start_utc, model_name=settings.schedule_model_name,
                model_alias=settings.schedule_model_alias, retry_s=settings.schedule_retry_s,
                clock=ClockSettings().clock(), offset_s=settings.schedule_offset_s,
            )
            scheduler.start()
        app.state.scheduler = scheduler
        try:
            yield
        finally:
            if scheduler is not None:
                scheduler.stop()
            for client in ports.clients:
                client.close()

    async def ready_check(app: FastAPI) -> dict[str, bool]:
        checks = {"default_solver": settings.solver.upper() in available_solvers()}
        for client in ports.clients:
            checks[client.service] = await run_in_threadpool(client.is_ready)
        return checks

    app = create_service_app(service="controller", settings=settings, description=DESCRIPTION,
                             lifespan=lifespan, ready_check=ready_check,
                             dependency_unavailable=True)
    app.state.building = ports.building
    app.state.pool = pool
    app.state.controller = controller
    app.include_router(_router(settings))
    return app


def _router(settings: ControllerSettings) -> APIRouter:
    router = APIRouter(tags=["controller"])

    @router.post(
        "/solve", dependencies=[Requires(Scope.READ)], openapi_extra=COMPUTES, response_model=SolveResult, summary="solve the OCP (pure)",
        description="Solves the DESIGN §2.3 OCP for the given state x(k), E(k), forecasts over "
        "N steps, ε̃(n|k) (zeros if omitted), prices and the month's import peak. Returns the "
        "plan, the predicted states θ(n|k), x̂(1|k), every cost term (€, and weighted as in "
        "J), and the solver's status, iterations and times. A failed solve answers 200 with "
        "`ok: false` and the solver's status; input that does not fit the building (lengths, "
        "battery energy outside its limits, unknown solver) answers 422.",
    )
    def solve(req: SolveRequest, request: Request) -> SolveResult:
        return solve_request(request.app.state.pool, req, default_solver=settings.solver,
                             time_limit_s=settings.solver_time_limit_s)

    @router.post(
        "/cycles", dependencies=[Requires(Scope.CONTROL)], response_model=CycleResult, summary="run one control cycle",
        description="One control cycle of run `run_id` at step k against gateway simulation "
        "`simulation_id`: reads the measurement (must be at step k, else 409) and forecast, "
        "gets ε̃ from the estimator (model_name/alias/version; none: ε̃ = 0), solves, records "
        "the step in the datastore and then writes the first move to the gateway. A step that "
        "is already recorded (also by another controller process meanwhile) is answered from "
        "its record (`replayed: true`) and its move is not written to the gateway: the caller "
        "applies `inputs` to a restored plant. "
        "Estimator or solver trouble degrades the cycle (flags in `degraded`); an unknown "
        "run or simulation answers 404, a gateway at another step 409, an unreachable "
        "gateway or datastore 503. A `strict` cycle (a study's) does not degrade for want "
        "of ε̃: an estimator (or oracle) that cannot serve it answers 503 with `service` "
        "naming it, and nothing is recorded or written.",
        responses=problem_responses(404, 409),
    )
    def cycles(req: CycleRequest, request: Request,
               record: Annotated[bool, Query(description=(
                   "include the step's record in the answer (false: `record` is null: an S0 "
                   "step's answer 0.5 kB instead of 5.6)"))] = True) -> Response:
        result: CycleResult = request.app.state.controller.run_cycle(req)
        return json_response(result if record else result.model_copy(update={"record": None}))

    @router.get("/solvers", dependencies=[Requires(Scope.READ)], summary="OCP solvers", response_model=dict[str, Any],
                description="The solvers this controller can use and the default.")
    def solvers() -> dict[str, Any]:
        return {"default": settings.solver.upper(), "available": available_solvers(),
                "known": sorted(SOLVER_OPTIONS)}

    return router
