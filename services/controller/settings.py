"""Controller settings (DESIGN §8): pydantic-settings, ``EMS_`` prefix."""

from __future__ import annotations

from datetime import datetime

from pydantic import Field

from services.controller.ocp import DEFAULT_SOLVER
from shared.settings import ClientUrls, ServiceSettings


class ControllerSettings(ServiceSettings, ClientUrls):
    """``EMS_SOLVER``, ``EMS_SOLVER_TIME_LIMIT_S``, the other services' URLs, the
    deployment scheduler (``EMS_GATEWAY_URL`` + ``EMS_SCHEDULE_*``, on the site clock of
    ``EMS_CLOCK_*``, see ``shared/clock.py``) and ``EMS_HOLD_LEASE_CYCLES``."""

    solver: str = Field(default=DEFAULT_SOLVER, description="default OCP solver")
    solver_time_limit_s: float = Field(default=10.0, gt=0, le=600,
                                       description="solver wall-time limit where supported [s]")
    horizon_steps: int | None = Field(default=None, ge=1, le=336,
                                      description="OCP horizon; None: the building's")
    gateway_url: str | None = Field(
        default=None, description="a real building gateway; set: it replaces the twin URL")
    schedule_enabled: bool = Field(default=False,
                                   description="run cycles on the wall clock (deployment mode)")
    schedule_run_id: str | None = None
    schedule_simulation_id: str = Field(default="building",
                                        description="the gateway's id for the building")
    schedule_start_utc: datetime | None = Field(
        default=None, description="wall-clock time of step 0 of the scheduled run")
    schedule_model_name: str | None = None
    schedule_model_alias: str | None = "active"
    schedule_retry_s: float = Field(default=60.0, gt=0,
                                    description="wait after a failed scheduled cycle [s]")
    schedule_offset_s: float = Field(
        default=0.0, ge=0,
        description="a scheduled cycle runs this long after its step boundary [s, site clock]: "
                    "time for the gateway to read the field after the boundary; less than the "
                    "building's step")
    hold_lease_cycles: float = Field(
        default=1.5, gt=0, le=48,
        description="a cycle whose state points (θ, E) are not good holds the plan of the "
                    "last good step j while k − j < this many cycles, else releases to local "
                    "control")
