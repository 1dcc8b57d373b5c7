"""The gateway service: the building gateway API (DESIGN §7, §11) in front of field devices.

``create_app(settings)`` loads the point-mapping file (:mod:`shared.fieldmap.mapping`),
checks the security settings (:mod:`services.gateway.security`), and at start-up builds one
driver per device and the :class:`~services.gateway.runtime.FieldRuntime` (pollers, cache,
writes, leases, heartbeat) in the server's event loop. It serves one building, simulation id
``building``, on the site clock (``EMS_CLOCK_*``, :mod:`shared.clock`): step k =
⌊(now − start_utc) / ts⌋.

* ``GET measurements`` — the cached field values with per-point quality (``quality`` map);
  a value that is not good is the last good one, ``null`` (quality ``stale``, "not read yet")
  for a point never read good — right after start no 0.0 stands for a value nobody read.
* ``PUT inputs`` — validated like the twin's (422 naming the point, nothing written), for the
  current step only (409 otherwise); written clamped, rate-limited and read back; the same
  inputs again re-write what was not confirmed; different inputs for the same step: 409.
* ``POST advance`` — waits for the next step boundary (module docs of
  ``shared/schemas/gateway.py``).
* ``GET forecast`` / ``GET observation`` — from the forecast provider (``EMS_FORECAST_*``).
* ``GET /gateway/status``, ``/gateway/values``, ``/gateway/audit`` — devices, leases, every
  point's value and quality, the recent audit trail.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Query
from fastapi import Path as PathParam
from pydantic import Field, StrictFloat, StrictStr
from starlette.concurrency import run_in_threadpool

from services.gateway.audit import DatastoreAudit
from services.gateway.drivers import Driver, make_driver
from services.gateway.runtime import AuditEntry, AuditSink, FanoutAudit, FieldRuntime, MemoryAudit
from services.gateway.security import GatewaySecurityError, check_startup
from services.gateway.settings import GatewaySettings
from services.gateway.trends import start_trend_log
from shared.auth import Requires, Scope
from shared.building import Building, load_building
from shared.clock import ClockSettings, SiteClock
from shared.errors import Conflict, InvalidInput, NotFound
from shared.fieldmap.mapping import (
    GatewayMapping,
    MappingError,
    PointKind,
    load_mapping,
    measurement_names,
    with_building_cycle,
)
from shared.forecast import ForecastProvider, ForecastSettings, build_provider
from shared.schemas.base import ApiModel, AwareDatetime, Integer
from shared.schemas.gateway import (
    AdvanceRequest,
    ClockMode,
    Delivered,
    Forecast,
    Inputs,
    Measurement,
    Observation,
    PointQuality,
    Points,
    Simulation,
)
from shared.schemas.points import points as gateway_points
from shared.schemas.points import validate_inputs
from shared.service import create_service_app, problem_responses

log = logging.getLogger("resems.gateway")

BUILDING_ID = "building"
SimId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="simulation id")]

DESCRIPTION = """Building gateway API served by the resEMS field gateway (issue #12).

The API of the twin, for a real-time building behind Modbus TCP / OPC UA devices: one
simulation, id `building`, whose step k follows the site clock. `GET measurements` carries a
quality per point (`good`, `stale`, `comm_fail`, `out_of_range`); do not act on a point that is
not good. `PUT inputs` for step k writes the set-points (clamped, rate-limited, read back);
after a lease of 1.5 control cycles without a new write each set-point's fallback runs.
`POST advance` waits for the next step boundary. Every request but /health needs a bearer
token: reads scope `read`, writes (inputs, advance, simulations) scope `control`.
"""


# --- status models ---------------------------------------------------------------------------
class DeviceStatus(ApiModel):
    id: str
    protocol: str
    connected: bool
    last_error: str | None = None
    reconnect_attempts: Integer = 0
    next_retry_s: StrictFloat | None = None
    reads: Integer = 0
    requests: Integer = 0
    failures: Integer = 0
    driver: dict[str, Integer | StrictFloat | StrictStr] = Field(
        default_factory=dict, description="the driver's own figures; BACnet/IP: read_multiple "
        "(1: ReadPropertyMultiple in use), cov (1: COV subscriptions in use), "
        "cov_subscriptions, cov_pending (points still to subscribe), bbmd_registration "
        "(0: registered as a foreign device)")


class SetpointStatus(ApiModel):
    id: str
    target: StrictFloat | None = Field(default=None, description="the clamped value asked for")
    written: StrictFloat | None = Field(default=None, description="the last value written")
    confirmed: bool = Field(default=False, description="its read-back matched")
    lease_remaining_s: StrictFloat | None = Field(default=None, description="wall seconds until "
                                            "the fallback runs; None: no lease")
    fallback_done: bool = True
    fallback: str


class GatewayStatus(ApiModel):
    building: str
    step: Integer
    time_utc: AwareDatetime
    devices: list[DeviceStatus]
    setpoints: list[SetpointStatus]
    enabled: dict[str, bool | None] = Field(description="the enable points as last known")
    writes: Integer
    confirmed_writes: Integer
    failed_writes: Integer
    fallbacks: Integer
    heartbeats: Integer
    heartbeat_value: Integer
    audit_entries: Integer
    audit_pending: Integer = Field(default=0, description="audit entries not yet in the datastore")


class PointValue(ApiModel):
    id: str
    kind: str
    device: str
    value: StrictFloat | None = Field(description="null: never read good (quality stale)")
    unit: str
    quality: PointQuality


class AuditItem(ApiModel):
    time_utc: AwareDatetime
    device: str
    point: str
    action: str
    requested: StrictFloat | None = None
    written: StrictFloat | None = None
    readback: StrictFloat | None = None
    confirmed: bool | None = None
    clamped: bool = False
    rate_limited: bool = False
    reason: str = ""
    error: str | None = None


def audit_item(e: AuditEntry) -> AuditItem:
    return AuditItem(**{k: getattr(e, k) for k in AuditItem.model_fields})


# --- the building ------------------------------------------------------------------------------
@dataclass
class _InputsState:
    step: int
    inputs: Inputs


class BuildingGateway:
    """The served building: clock and step count, the inputs of the step, the runtime."""

    def __init__(self, settings: GatewaySettings, mapping: GatewayMapping, building: Building,
                 runtime: FieldRuntime, clock: SiteClock, forecast: ForecastProvider,
                 memory: MemoryAudit, pending: Callable[[], int] = lambda: 0) -> None:
        self.settings = settings
        self.mapping = mapping
        self.building = building
        self.runtime = runtime
        self.clock = clock
        self.forecast_provider = forecast
        self.memory = memory
        self.pending = pending
        self.ts = building.ocp.ts_s
        now = clock.now()
        start = settings.gateway_start_utc or now.replace(hour=0, minute=0, second=0,
                                                          microsecond=0)
        start = start.astimezone(UTC)
        # a start in the future is allowed (a run that begins when everything is up): the
        # step count is negative until then; StepIndex goes down to −100 000
        if (start - now).total_seconds() > 99_999 * self.ts:
            raise InvalidInput(f"EMS_GATEWAY_START_UTC {start.isoformat()} lies more than "
                               f"99 999 steps in the future of the site clock "
                               f"({now.isoformat()})", field="gateway_start_utc")
        self.start_utc = start
        self._inputs: _InputsState | None = None
        _, delivered = measurement_names(building)
        mapped = {p.id for p in mapping.of_kind(PointKind.measurement)}
        self.has_delivered = all(n in mapped for n in delivered)
        names = building.zone_names
        self.zones = names
        self.b_zones = [names[i] for i in building.building_idx]
        self.s_zones = [names[i] for i in building.server_idx]
        self.maps_q_rad = any(p.id == "q_rad_kw" for p in mapping.of_kind(PointKind.setpoint))

    # --- the clock ---------------------------------------------------------------------------
    def step_now(self) -> tuple[int, datetime]:
        """(k, start of step k) on the site clock."""
        elapsed = (self.clock.now() - self.start_utc).total_seconds()
        k = int(elapsed // self.ts)
        return k, self.start_utc + timedelta(seconds=k * self.ts)

    def simulation(self) -> Simulation:
        k, t = self.step_now()
        return Simulation(
            id=BUILDING_ID, dataset=f"site:{self.building.name}", year=self.start_utc.year,
            start_utc=self.start_utc, step=k, time_utc=t, engine="gateway",
            inputs_set=self._inputs is not None and self._inputs.step == k,
            clock=ClockMode.real_time, speed=self.clock.speed,
            next_step_utc=t + timedelta(seconds=self.ts),
            max_advance_wait_s=self.settings.gateway_max_advance_wait_s)

    # --- measurements -------------------------------------------------------------------------
    def measurement(self) -> Measurement:
        k, t = self.step_now()
        vals = self.runtime.values()

        def v(name: str) -> float | None:
            return vals[name].value

        delivered = None
        if self.has_delivered:
            delivered = Delivered(
                q_heat_kw=[v(f"delivered.q_heat_kw[{z}]") for z in self.b_zones],
                q_cool_kw=[v(f"delivered.q_cool_kw[{z}]") for z in self.zones],
                p_bat_kw=v("delivered.p_bat_kw"), p_chp_kw=v("delivered.p_chp_kw"),
                q_rad_kw=v("delivered.q_rad_kw"), p_grid_kw=v("delivered.p_grid_kw"))
        quality = {name: PointQuality(quality=s.quality, source_time_utc=s.source_time,
                                      receive_time_utc=s.receive_time, detail=s.detail)
                   for name, s in vals.items()}
        m = Measurement(
            step=k, time_utc=t, theta_degc=[v(f"theta_degc[{z}]") for z in self.zones],
            e_bat_kwh=v("e_bat_kwh"), theta_air_degc=v("theta_air_degc"), p_dem_kw=v("p_dem_kw"),
            p_server_kw=[v(f"p_server_kw[{z}]") for z in self.s_zones], p_pv_kw=v("p_pv_kw"),
            delivered=delivered, quality=quality)
        try:    # persistence learns from every measurement (it keeps the good points only)
            self.forecast_provider.observe(m)
        except Exception:   # a provider's learning must not break a measurement
            log.exception("forecast provider observe()")
        return m

    async def forecast(self, horizon: int) -> Forecast:
        k, t = self.step_now()
        return await run_in_threadpool(self.forecast_provider.forecast, t, k, horizon)

    # --- inputs -------------------------------------------------------------------------------
    def setpoint_values(self, inputs: Inputs) -> dict[str, float]:
        out = {f"q_heat_kw[{z}]": float(x) for z, x in zip(self.b_zones, inputs.q_heat_kw,
                                                           strict=True)}
        out |= {f"q_cool_kw[{z}]": float(x) for z, x in zip(self.zones, inputs.q_cool_kw,
                                                           strict=True)}
        out["p_bat_kw"] = float(inputs.p_bat_kw)
        out["p_chp_kw"] = float(inputs.p_chp_kw)
        if self.maps_q_rad:   # the boiler covers what the CHP's heat does not (DESIGN §2.2)
            p = self.building.plant
            q_rad = max(sum(inputs.q_heat_kw) - inputs.p_chp_kw / p.c_cur, 0.0)
            out["q_rad_kw"] = min(q_rad, p.q_rad_max_kw)
        return out

    async def put_inputs(self, inputs: Inputs) -> Simulation:
        if self.settings.gateway_read_only:
            raise Conflict("this gateway is read-only (EMS_GATEWAY_READ_ONLY): it writes no "
                           "set-points")
        validate_inputs(self.building, inputs)
        k, _ = self.step_now()
        if inputs.step != k:
            raise Conflict(f"inputs are for step {inputs.step}; the building is at step {k}",
                           expected_step=k)
        values = self.setpoint_values(inputs)
        if self._inputs is not None and self._inputs.step == k:
            if self._inputs.inputs != inputs:
                raise Conflict(f"different inputs for step {k} were written already",
                               expected_step=k)
            retry = {n: x for n, x in values.items()
                     if not self.runtime.setpoints[n].confirmed}
            if retry:
                await self.runtime.write_setpoints(retry, reason=f"step {k} (retry)")
            return self.simulation()
        self._inputs = _InputsState(k, inputs)
        results = await self.runtime.write_setpoints(values, reason=f"step {k}")
        failed = [r for r in results if not r.confirmed]
        if failed:
            log.warning("step %d: %d of %d set-points not confirmed: %s", k, len(failed),
                        len(results), "; ".join(f"{r.point}: {r.error}" for r in failed[:5]))
        return self.simulation()

    async def advance(self, expected_step: int) -> Simulation:
        k, t = self.step_now()
        if expected_step > k:
            raise Conflict(f"expected_step {expected_step} lies ahead of the building's step "
                           f"{k}", expected_step=k)
        if expected_step < k:
            return self.simulation()
        boundary = t + timedelta(seconds=self.ts)
        wait_s = (self.clock.to_wall(boundary) - datetime.now(UTC)).total_seconds()
        limit = self.settings.gateway_max_advance_wait_s
        if wait_s > limit:
            raise Conflict(f"step {k + 1} begins in {wait_s:.1f} s (wall clock), longer than "
                           f"this gateway waits in one request ({limit:g} s); ask again",
                           retry_after_s=round(wait_s - limit, 3), expected_step=k)
        while True:
            if wait_s > 0:
                await asyncio.sleep(wait_s)
            k2, _ = self.step_now()
            if k2 > k:
                return self.simulation()
            wait_s = max((self.clock.to_wall(boundary) - datetime.now(UTC)).total_seconds(),
                         0.001)

    # --- status -------------------------------------------------------------------------------
    def status(self) -> GatewayStatus:
        rt = self.runtime
        k, t = self.step_now()
        now = rt._mono()
        devices = []
        for d in self.mapping.devices:
            st, h = rt.devices[d.id], rt.drivers[d.id].health()
            devices.append(DeviceStatus(id=d.id, protocol=d.protocol.value,
                                        connected=st.connected, last_error=st.last_error,
                                        reconnect_attempts=st.attempts,
                                        next_retry_s=st.next_retry_s, reads=st.reads,
                                        requests=h.requests, failures=h.failures,
                                        driver=dict(h.extra)))
        sps = []
        for p in self.mapping.of_kind(PointKind.setpoint):
            s = rt.setpoints[p.id]
            remaining = None if s.lease_until is None or s.fallback_done else \
                max(s.lease_until - now, 0.0)
            sps.append(SetpointStatus(id=p.id, target=s.target, written=s.written,
                                      confirmed=s.confirmed, lease_remaining_s=remaining,
                                      fallback_done=s.fallback_done,
                                      fallback=str(p.fallback)))
        c = rt.counters
        return GatewayStatus(building=self.building.name, step=k, time_utc=t, devices=devices,
                             setpoints=sps, enabled=dict(rt.enabled), writes=c.writes,
                             confirmed_writes=c.confirmed_writes, failed_writes=c.failed_writes,
                             fallbacks=c.fallbacks, heartbeats=c.heartbeats,
                             heartbeat_value=rt.heartbeat_value,
                             audit_entries=self.memory.count, audit_pending=self.pending())

    def point_values(self) -> list[PointValue]:
        vals = self.runtime.values(kinds=tuple(PointKind))
        out = []
        for p in self.mapping.points:
            s = vals[p.id]
            out.append(PointValue(id=p.id, kind=p.kind.value, device=p.device, value=s.value,
                                  unit=p.api_unit_text,
                                  quality=PointQuality(quality=s.quality,
                                                       source_time_utc=s.source_time,
                                                       receive_time_utc=s.receive_time,
                                                       detail=s.detail)))
        return out


@dataclass(frozen=True)
class GatewayPorts:
    """What the gateway is wired with: the site's point mapping and building, its clock, the
    forecast provider, one field driver per device, and audit sinks beside the in-memory one
    (the datastore's is added at start-up when ``gateway_audit_to_datastore``).

    :meth:`from_settings` builds them from the settings; a test replaces any of them there.
    """

    mapping: GatewayMapping
    building: Building
    clock: SiteClock
    forecast: ForecastProvider
    drivers: dict[str, Driver]
    audit: tuple[AuditSink, ...] = ()

    @classmethod
    def from_settings(cls, settings: GatewaySettings, *, mapping: GatewayMapping | None = None,
                      building: Building | None = None, clock: SiteClock | None = None,
                      forecast: ForecastProvider | None = None,
                      drivers: dict[str, Driver] | None = None,
                      audit: AuditSink | None = None) -> GatewayPorts:
        """Raises :class:`MappingError` for a missing or invalid mapping file."""
        b = building or load_building(settings.building_file)
        if mapping is None:
            if settings.gateway_mapping_file is None:
                raise MappingError(["EMS_GATEWAY_MAPPING_FILE is not set: the gateway needs "
                                    "the point-mapping file of its site (examples: "
                                    "shared/data/gateway-points.modbus.yaml, …opcua.yaml)"],
                                   "gateway")
            mapping = load_mapping(settings.gateway_mapping_file, b, check_files=True)
        if settings.gateway_control_cycle_s is not None:
            mapping = mapping.model_copy(
                update={"control_cycle_s": settings.gateway_control_cycle_s})
        mapping = with_building_cycle(mapping, b)
        site_clock = clock or ClockSettings().clock()
        return cls(
            mapping=mapping, building=b, clock=site_clock,
            forecast=forecast or build_provider(ForecastSettings(data_dir=settings.data_dir), b),
            drivers=drivers or {d.id: make_driver(d, opcua_password=settings.gateway_opcua_password,
                                                  clock=site_clock)
                                for d in mapping.devices},
            audit=() if audit is None else (audit,))


def create_app(settings: GatewaySettings | None = None, *,
               ports: GatewayPorts | None = None) -> FastAPI:
    """The gateway app: settings in, ports built (or given), app returned.

    Raises :class:`GatewaySecurityError` or :class:`MappingError` (clear messages) when the
    gateway must not start.
    """
    settings = settings or GatewaySettings()
    check_startup(settings)
    wired = ports or GatewayPorts.from_settings(settings)
    mapping, building, site_clock = wired.mapping, wired.building, wired.clock
    holder: dict[str, BuildingGateway] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        memory = MemoryAudit()
        sinks: list[AuditSink] = [memory, *wired.audit]
        remote = None
        if settings.gateway_audit_to_datastore:
            remote = DatastoreAudit(settings.datastore_url, settings.client_token(),
                                    settings.gateway_audit_id or building.name,
                                    tls=settings.client_tls())
            remote.start()
            sinks.append(remote)
        runtime = FieldRuntime(mapping, wired.drivers, audit=FanoutAudit(sinks), seed=settings.gateway_seed,
                               tick_s=settings.gateway_tick_s)
        if settings.gateway_read_only:
            runtime.write_setpoints = _refuse_writes  # type: ignore[method-assign]
            runtime.beat = _no_beat                   # type: ignore[method-assign]
        holder["g"] = BuildingGateway(settings, mapping, building, runtime, site_clock,
                                      wired.forecast,
                                      memory, pending=(remote.pending if remote else lambda: 0))
        await runtime.start()
        trends = start_trend_log(settings, runtime, site_clock,
                                 settings.gateway_audit_id or building.name)
        app.state.trends = trends
        try:
            yield
        finally:
            if trends is not None:
                await trends.stop()
            await runtime.stop(fall_back=not settings.gateway_read_only)
            if remote is not None:
                await run_in_threadpool(remote.close)
            if trends is not None:
                await run_in_threadpool(trends.close)

    def gw() -> BuildingGateway:
        return holder["g"]

    async def ready_check(app: FastAPI) -> dict[str, bool]:
        g = holder.get("g")
        if g is None:
            return {"runtime": False}
        return {f"device:{d}": st.connected for d, st in g.runtime.devices.items()}

    app = create_service_app(service="gateway", settings=settings, description=DESCRIPTION,
                             lifespan=lifespan, ready_check=ready_check)
    app.state.gateway = gw
    r = APIRouter(tags=["gateway"])

    def _check_id(sim_id: str) -> None:
        if sim_id != BUILDING_ID:
            raise NotFound(f"this gateway serves one building, id {BUILDING_ID!r}; "
                           f"no simulation {sim_id!r}")

    def _simulation_only(what: str) -> Conflict:
        return Conflict(f"a building gateway serves one building (id {BUILDING_ID!r}) on the "
                        f"site clock; {what} is a simulation's business")

    @r.get("/points", dependencies=[Requires(Scope.READ)], response_model=Points, summary="every measurement and input")
    async def get_points() -> Points:
        return gateway_points(gw().building)

    @r.post("/simulations", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation, status_code=201,
            summary="not served: the building exists already (409)",
            responses=problem_responses(409))
    async def create_simulation(body: dict[str, Any]) -> Simulation:
        raise _simulation_only("creating a simulation")

    @r.post("/simulations/from-snapshot", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation, status_code=201,
            summary="not served (409)", responses=problem_responses(409))
    async def create_from_snapshot(body: dict[str, Any]) -> Simulation:
        raise _simulation_only("restoring a snapshot")

    @r.get("/simulations", dependencies=[Requires(Scope.READ)], response_model=list[Simulation], summary="the one building")
    async def list_simulations() -> list[Simulation]:
        return [gw().simulation()]

    @r.get("/simulations/{sim_id}", dependencies=[Requires(Scope.READ)], response_model=Simulation, summary="the building")
    async def get_simulation(sim_id: SimId) -> Simulation:
        _check_id(sim_id)
        return gw().simulation()

    @r.get("/simulations/{sim_id}/measurements", dependencies=[Requires(Scope.READ)], response_model=Measurement,
           summary="the field values at the current step k, with per-point quality")
    async def get_measurements(sim_id: SimId) -> Measurement:
        _check_id(sim_id)
        return gw().measurement()

    @r.put("/simulations/{sim_id}/inputs", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation,
           summary="write the set-points for step k",
           description="Validated against the bounds of GET /points (422 naming the point; "
                       "nothing is written). Another step than the clock's: 409. Written "
                       "clamped to the mapping's limits, rate-limited, read back; the same "
                       "inputs again re-write the unconfirmed ones; different ones: 409.",
           responses=problem_responses(409))
    async def put_inputs(sim_id: SimId, body: Inputs) -> Simulation:
        _check_id(sim_id)
        return await gw().put_inputs(body)

    @r.post("/simulations/{sim_id}/advance", dependencies=[Requires(Scope.CONTROL)], response_model=Simulation,
            summary="wait for the next step boundary",
            description="expected_step = k: returns once step k+1 has begun (409 with "
                        "retry_after_s when that is further away than max_advance_wait_s); "
                        "< k: at once; > k: 409. Inputs are not required.",
            responses=problem_responses(409))
    async def advance(sim_id: SimId, body: AdvanceRequest) -> Simulation:
        _check_id(sim_id)
        return await gw().advance(body.expected_step)

    @r.get("/simulations/{sim_id}/forecast", dependencies=[Requires(Scope.READ)], response_model=Forecast,
           summary="boundary signals for k..k+N−1 from the forecast provider",
           description="503 while the provider has nothing to forecast from (a persistence "
                       "forecast before its first good observation).",
           responses=problem_responses(503))
    async def get_forecast(sim_id: SimId,
                           horizon: Annotated[int, Query(ge=1, le=17520)] = 48) -> Forecast:
        _check_id(sim_id)
        return await gw().forecast(horizon)

    @r.get("/simulations/{sim_id}/observation", dependencies=[Requires(Scope.READ)], response_model=Observation,
           summary="measurement and forecast at step k in one answer",
           responses=problem_responses(503))
    async def get_observation(sim_id: SimId,
                              horizon: Annotated[int, Query(ge=1, le=17520)] = 48
                              ) -> Observation:
        _check_id(sim_id)
        g = gw()
        m = g.measurement()
        f = await g.forecast(horizon)
        if f.start_step != m.step:     # a step boundary passed in between: both anew
            m = g.measurement()
            f = await g.forecast(horizon)
        return Observation(measurement=m, forecast=f)

    @r.get("/simulations/{sim_id}/state", dependencies=[Requires(Scope.READ)], summary="not served (409)",
           responses=problem_responses(409))
    async def get_state(sim_id: SimId) -> None:
        _check_id(sim_id)
        raise _simulation_only("a snapshot")

    @r.put("/simulations/{sim_id}/state", dependencies=[Requires(Scope.CONTROL)], summary="not served (409)",
           responses=problem_responses(409))
    async def put_state(sim_id: SimId) -> None:
        _check_id(sim_id)
        raise _simulation_only("restoring a snapshot")

    @r.delete("/simulations/{sim_id}", dependencies=[Requires(Scope.CONTROL)], summary="not served (409)",
              responses=problem_responses(409))
    async def delete_simulation(sim_id: SimId) -> None:
        _check_id(sim_id)
        raise _simulation_only("deleting a simulation")

    g_r = APIRouter(prefix="/gateway", tags=["gateway status"])

    @g_r.get("/status", dependencies=[Requires(Scope.READ)], response_model=GatewayStatus,
             summary="devices, set-points with their leases, counters")
    async def status() -> GatewayStatus:
        return gw().status()

    @g_r.get("/values", dependencies=[Requires(Scope.READ)], response_model=list[PointValue],
             summary="every mapped point's value and quality now")
    async def values() -> list[PointValue]:
        return gw().point_values()

    @g_r.get("/audit", dependencies=[Requires(Scope.READ)], response_model=list[AuditItem],
             summary="the most recent writes and releases (newest last)")
    async def recent_audit(limit: Annotated[int, Query(ge=1, le=10_000)] = 100
                           ) -> list[AuditItem]:
        entries = list(gw().memory.entries)[-limit:]
        return [audit_item(e) for e in entries]

    app.include_router(r)
    app.include_router(g_r)
    return app


async def _refuse_writes(values: dict[str, float], *, reason: str = "") -> list[Any]:
    raise Conflict("this gateway is read-only (EMS_GATEWAY_READ_ONLY)")


async def _no_beat() -> int:
    return 0


__all__ = ["BUILDING_ID", "BuildingGateway", "GatewaySecurityError", "create_app"]
