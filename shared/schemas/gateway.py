"""The building gateway API (DESIGN §7): what a twin — or a real building — serves.

Per-zone lists follow the order of the building description's zones (``GET /points`` names
them). Signs follow DESIGN §2.2: supply positive, consumption negative.
"""

from __future__ import annotations

from enum import StrEnum

from pydantic import Field

from shared.schemas.base import ApiModel, AwareDatetime, StepIndex


class PointKind(StrEnum):
    measurement = "measurement"
    input = "input"
    boundary = "boundary"


class Point(ApiModel):
    name: str = Field(description="point name, e.g. theta_degc[office_north]")
    kind: PointKind
    unit: str
    lower: float | None = None
    upper: float | None = None
    description: str


class Points(ApiModel):
    zones: list[str] = Field(description="zone names; the order of every per-zone list")
    building_zones: list[str] = Field(description="the zones with heating, order of q_heat_kw")
    server_zones: list[str]
    ts_s: int = Field(description="step length [s]")
    points: list[Point]


class SimulationCreate(ApiModel):
    dataset: str = Field(description="data set name, e.g. synthetic-seed42")
    year: int = Field(ge=1990, le=2100, description="calendar year of the data set")
    start_utc: AwareDatetime = Field(description="simulated time of step 0")
    seed: int = Field(default=0, ge=0, description="sensor-noise seed")
    sensor_noise_sigma_k: float | None = Field(
        default=None, ge=0, le=5, description="temperature sensor noise σ [K]; None: description's"
    )


class Simulation(ApiModel):
    id: str
    dataset: str
    year: int
    start_utc: AwareDatetime
    step: StepIndex = Field(description="current step k: the measurement available now")
    time_utc: AwareDatetime = Field(description="simulated time of step k")
    seed: int = Field(default=0, ge=0, description="sensor-noise seed")
    sensor_noise_sigma_k: float = Field(default=0.0, ge=0, description="sensor noise σ [K]")
    engine: str = Field(default="fmu", description="what simulates the building: fmu, mapped-fmu, fake")
    inputs_set: bool = Field(default=False, description="inputs for step k have been written")


class Delivered(ApiModel):
    """What the plant really delivered over step k−1 → k (clipped to its limits)."""

    q_heat_kw: list[float] = Field(description="heating per building zone [kW], ≥ 0")
    q_cool_kw: list[float] = Field(description="cooling per zone [kW], ≤ 0")
    p_bat_kw: float = Field(description="battery power [kW], > 0 charges")
    p_chp_kw: float = Field(description="CHP electrical power [kW], ≥ 0")
    q_rad_kw: float = Field(description="boiler heat [kW], ≥ 0")
    p_grid_kw: float = Field(description="grid power [kW], > 0 imports")


class Measurement(ApiModel):
    """The measurements at step k (and what was delivered over the step before)."""

    step: StepIndex
    time_utc: AwareDatetime
    theta_degc: list[float] = Field(description="measured zone air temperatures [°C]")
    e_bat_kwh: float = Field(description="battery energy [kWh]")
    theta_air_degc: float = Field(description="ambient air temperature [°C]")
    p_dem_kw: float = Field(description="building electrical load [kW], ≤ 0, servers included")
    p_server_kw: list[float] = Field(description="metered server loads [kW], ≤ 0, per server zone")
    p_pv_kw: float = Field(description="PV power [kW], ≥ 0")
    delivered: Delivered | None = Field(
        default=None, description="inputs delivered over step k−1 (None at the first step)"
    )


class Inputs(ApiModel):
    """The set-points for step k (validated against the plant's bounds)."""

    step: StepIndex = Field(description="the step these inputs are for")
    q_heat_kw: list[float] = Field(description="heating per building zone [kW], ≥ 0")
    q_cool_kw: list[float] = Field(description="cooling per zone [kW], ≤ 0")
    p_bat_kw: float = Field(description="battery power [kW], > 0 charges")
    p_chp_kw: float = Field(description="CHP electrical power [kW], ≥ 0")


class AdvanceRequest(ApiModel):
    expected_step: StepIndex = Field(description="the step the caller believes is current")


class Forecast(ApiModel):
    """Boundary signals for steps k..k+N−1 (perfect by default) and the recent past."""

    start_step: StepIndex
    time_utc: list[AwareDatetime]
    theta_air_degc: list[float]
    p_dem_kw: list[float] = Field(description="≤ 0")
    p_server_kw: list[list[float]] = Field(description="per step, per server zone [kW], ≤ 0")
    p_pv_kw: list[float] = Field(description="≥ 0")
    tod_h: list[float] = Field(description="local time of day [h], 0–24")
    dow: list[int] = Field(description="local day of week, Monday = 0")
    theta_air_past_degc: list[float] = Field(
        description="θ_air at k−2 and k−1 [°C] (the estimator's lagged features)"
    )


class Snapshot(ApiModel):
    """A restorable simulation state (FMU state plus step and boundary position).

    ``extra`` carries what the twin needs to resume exactly: the building fingerprint, the
    boundary time of step k, the inputs already written for k, the last advanced step and a
    SHA-256 of the state bytes.
    """

    simulation: Simulation
    fmu_state_b64: str = Field(description="serialized FMU state, base64")
    extra: dict[str, float | int | str | list[float]] = Field(default_factory=dict)
