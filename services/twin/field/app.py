"""The virtual building's control API: its state, and faults on request (loopback only).

``GET /state`` — step, simulated time, PLC mode (ems | local) and why, the fault, heartbeat,
enable and alive counter. ``POST /fault`` ``{"fault": "stop" | "hang" | "zeros" | "freeze" |
"none"}`` — inject a fault or end it; it answers at once, with ``fault_state`` ``pending``
while the field server changes (a stop or restart takes seconds) and ``applied`` after. ``GET /steps?since=k`` — what the plant applied per step
(mode and set-points). ``POST /shutdown`` — stop the virtual building.
"""

from __future__ import annotations

import asyncio
from dataclasses import asdict
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Query
from pydantic import Field, StrictFloat

from services.twin.field.plant import Mode
from services.twin.field.runner import Fault, VirtualBuilding
from shared.schemas.base import ApiModel, Integer


class FaultRequest(ApiModel):
    fault: Fault = Field(description="stop | hang | zeros | freeze | none (back to normal)")


class StateOut(ApiModel):
    step: Integer
    time_utc: datetime
    mode: Mode
    reason: str
    fault: Fault
    fault_state: Literal["pending", "applied"] = Field(
        description="pending: the field server is still changing to the fault (a stop or a "
        "restart goes on after POST /fault has answered); applied: it is in it")
    enable: bool
    heartbeat: Integer | None
    heartbeat_age_s: StrictFloat | None = Field(description="wall seconds since the heartbeat changed")
    alive_counter: Integer
    steps_ems: Integer
    steps_local: Integer
    port: Integer
    protocol: str
    speed: StrictFloat
    theta_degc: list[StrictFloat]
    field_bus: dict[str, Any] = Field(
        default_factory=dict, description="the field server's own state; BACnet/IP: "
        "writes_by_priority (present-value commands received per priority), "
        "relinquished_by_priority (NULL commands per priority), commanded_at "
        "(set-points, heartbeat and enable per priority in control), relinquished (those at "
        "their relinquish default), starts")


class StepOut(ApiModel):
    step: Integer
    time_utc: datetime
    mode: Mode
    reason: str
    applied: dict[str, StrictFloat] = Field(description="set-points held over the step [kW]")
    theta_degc: list[StrictFloat] = Field(description="measured at the step's start [°C]")


def create_control_app(vb: VirtualBuilding, stop: asyncio.Event | None = None) -> FastAPI:
    app = FastAPI(title="resEMS virtual building", version="1",
                  description=__doc__ or "")

    @app.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok", "service": "vbuilding"}

    @app.get("/state", response_model=StateOut)
    def state() -> StateOut:
        return StateOut.model_validate(asdict(vb.state()))

    @app.post("/fault", response_model=StateOut)
    async def fault(body: FaultRequest) -> StateOut:
        # answers at once: the server's stop or restart (seconds) goes on in the background
        vb.request(body.fault)
        return StateOut.model_validate(asdict(vb.state()))

    @app.get("/steps", response_model=list[StepOut])
    def steps(since: Annotated[int, Query(ge=0)] = 0) -> list[StepOut]:
        return [StepOut.model_validate(asdict(s)) for s in vb.logs if s.step >= since]

    @app.post("/shutdown", status_code=202)
    def shutdown() -> dict[str, Any]:
        vb.shutdown()
        return {"stopping": True}

    return app
