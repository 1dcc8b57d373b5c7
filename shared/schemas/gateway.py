"""The building gateway API (DESIGN §7, §11): what a twin — or a real building — serves.

Per-zone lists follow the order of the building description's zones (``GET /points`` names
them). Signs follow DESIGN §2.2: supply positive, consumption negative.

One API for a simulation and a building:

* **Quality.** Every measurement carries ``quality``: per point name its :class:`Quality`,
  source time and receive time — the measurements at step k under their ``GET /points`` names,
  the delivered values as ``delivered.<field>``, e.g. ``delivered.q_heat_kw[office_north]``,
  ``delivered.p_grid_kw`` (:func:`quality_names`; the gateway's mapping file uses the same ids). A point missing from the map is
  ``good`` (the twin, and gateways older than the map, report nothing else). A value whose
  quality is not ``good`` is the last one received and must not be acted on; a point never
  read is ``null`` (with a quality that is not good: a null value is never good, and a
  measurement that says otherwise is refused).
* **Observation.** ``GET /simulations/{id}/observation?horizon=N`` returns the measurement
  and the forecast at the same step k in one answer (:class:`Observation`).
* **Clock.** ``Simulation.clock`` says who moves time. ``simulated`` (the twin): step k moves
  only by ``POST advance``. ``real_time`` (a building gateway, or a virtual building on an
  accelerated clock): time comes from the gateway's clock, step k = ⌊(now − start_utc) / ts⌋
  on it (``speed`` simulated seconds per wall-clock second, 1 for a real site), and
  ``POST advance {expected_step: k}`` is a *wait*: it returns once step k+1 has begun
  (at once if it has; inputs for k are not required, the site's fallback covers a missing
  write), and answers 409 with ``retry_after_s`` when that boundary is further away than the
  gateway waits in one request (``Simulation.max_advance_wait_s``). ``next_step_utc`` is when
  k+1 begins. A building gateway serves one simulation (id ``building`` by default), which it
  creates itself; ``POST /simulations`` and snapshots are a simulation's business only.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Self

from pydantic import Field, StrictFloat, model_validator

from shared.schemas.base import ApiModel, AwareDatetime, Integer, StepIndex


class Quality(StrEnum):
    """How far a field value can be trusted (DESIGN §11)."""

    good = "good"
    stale = "stale"                # not updated within the point's stale_after_s, or frozen
    comm_fail = "comm_fail"        # the device did not answer (timeout, refused, bad frame)
    out_of_range = "out_of_range"  # read, but outside the point's valid range


class ClockMode(StrEnum):
    simulated = "simulated"   # steps move by POST advance only (the twin)
    real_time = "real_time"   # steps move with the gateway's clock (a building)


class PointQuality(ApiModel):
    """Quality and times of one point's value in a measurement."""

    quality: Quality = Quality.good
    source_time_utc: AwareDatetime | None = Field(
        default=None, description="when the value was measured at its source (the device's "
                                  "timestamp, else the time of the read that returned it)")
    receive_time_utc: AwareDatetime | None = Field(
        default=None, description="when the gateway received the value")
    detail: str | None = Field(default=None, description="why the quality is not good")


class PointKind(StrEnum):
    measurement = "measurement"
    input = "input"
    boundary = "boundary"


class Point(ApiModel):
    name: str = Field(description="point name, e.g. theta_degc[office_north]")
    kind: PointKind
    unit: str
    lower: StrictFloat | None = None
    upper: StrictFloat | None = None
    description: str


class Points(ApiModel):
    zones: list[str] = Field(description="zone names; the order of every per-zone list")
    building_zones: list[str] = Field(description="the zones with heating, order of q_heat_kw")
    server_zones: list[str]
    ts_s: Integer = Field(description="step length [s]")
    points: list[Point]


DELIVERED_PREFIX = "delivered."
OVER_LAST_STEP = ("q_rad_kw", "p_grid_kw")
"""Measurement points of GET /points that are delivered values (``Delivered`` fields)."""


def quality_names(points: Points) -> list[str]:
    """The point names a measurement's ``quality`` map uses, in the order of ``points``.

    The measurements at step k under their point names, then every ``Delivered`` field as
    ``delivered.<field>`` (``delivered.q_heat_kw[<zone>]``, …, ``delivered.p_grid_kw``).
    """
    meas = [p.name for p in points.points if p.kind is PointKind.measurement]
    out = [n for n in meas if n not in OVER_LAST_STEP]
    out += [DELIVERED_PREFIX + p.name for p in points.points if p.kind is PointKind.input]
    out += [DELIVERED_PREFIX + n for n in OVER_LAST_STEP if n in meas]
    return out


class SimulationCreate(ApiModel):
    dataset: str = Field(description="data set name, e.g. synthetic-seed42")
    year: Integer = Field(ge=1990, le=2100, description="calendar year of the data set")
    start_utc: AwareDatetime = Field(description="simulated time of step 0")
    seed: Integer = Field(default=0, ge=0, description="sensor-noise seed")
    sensor_noise_sigma_k: StrictFloat | None = Field(
        default=None, ge=0, le=5, description="temperature sensor noise σ [K]; None: description's"
    )


class Simulation(ApiModel):
    id: str
    dataset: str
    year: Integer
    start_utc: AwareDatetime
    step: StepIndex = Field(description="current step k: the measurement available now")
    time_utc: AwareDatetime = Field(description="simulated time of step k")
    seed: Integer = Field(default=0, ge=0, description="sensor-noise seed")
    sensor_noise_sigma_k: StrictFloat = Field(default=0.0, ge=0, description="sensor noise σ [K]")
    engine: str = Field(default="fmu", description="what simulates the building: fmu, mapped-fmu, "
                                                  "fake; a gateway: gateway")
    inputs_set: bool = Field(default=False, description="inputs for step k have been written")
    clock: ClockMode = Field(default=ClockMode.simulated,
                             description="simulated: advance moves time; real_time: the "
                                         "gateway's clock does (see the module docs)")
    speed: StrictFloat = Field(default=1.0, gt=0, le=1e6,
                         description="real_time: simulated seconds per wall-clock second (1 for "
                                     "a real site, e.g. 1800 for a virtual building stepping "
                                     "30 min per second); simulated: 1, meaningless")
    next_step_utc: AwareDatetime | None = Field(
        default=None, description="real_time: when step k+1 begins on the gateway's clock "
                                  "(simulated time); simulated: None")
    max_advance_wait_s: StrictFloat | None = Field(
        default=None, ge=0, description="real_time: longest wall-clock wait of one "
                                        "POST advance [s]; simulated: None")


class Delivered(ApiModel):
    """What the plant really delivered over step k−1 → k (clipped to its limits)."""

    q_heat_kw: list[StrictFloat | None] = Field(description="heating per building zone [kW], "
                                                "≥ 0; null: never read (see quality)")
    q_cool_kw: list[StrictFloat | None] = Field(description="cooling per zone [kW], ≤ 0")
    p_bat_kw: StrictFloat | None = Field(description="battery power [kW], > 0 charges")
    p_chp_kw: StrictFloat | None = Field(description="CHP electrical power [kW], ≥ 0")
    q_rad_kw: StrictFloat | None = Field(description="boiler heat [kW], ≥ 0")
    p_grid_kw: StrictFloat | None = Field(description="grid power [kW], > 0 imports")


class Measurement(ApiModel):
    """The measurements at step k (and what was delivered over the step before)."""

    step: StepIndex
    time_utc: AwareDatetime
    theta_degc: list[StrictFloat | None] = Field(
        description="measured zone air temperatures [°C]; null: a point never read (its "
                    "quality is not good), the same for every value below")
    e_bat_kwh: StrictFloat | None = Field(description="battery energy [kWh]")
    theta_air_degc: StrictFloat | None = Field(description="ambient air temperature [°C]")
    p_dem_kw: StrictFloat | None = Field(description="building electrical load [kW], ≤ 0, "
                                                     "servers included")
    p_server_kw: list[StrictFloat | None] = Field(description="metered server loads [kW], ≤ 0, "
                                                              "per server zone")
    p_pv_kw: StrictFloat | None = Field(description="PV power [kW], ≥ 0")
    delivered: Delivered | None = Field(
        default=None, description="inputs delivered over step k−1 (None at the first step)"
    )
    quality: dict[str, PointQuality] = Field(
        default_factory=dict,
        description="per point name (the measurements' GET /points names; delivered.<field> "
                    "for delivered values, e.g. delivered.q_heat_kw[hall_a]): quality, source "
                    "and receive time; a point not listed is good")

    @model_validator(mode="after")
    def _null_is_not_good(self) -> Self:
        """A null value (a point never read) must come with a quality that says so: a scalar
        point's own entry, and for a per-zone list at least as many entries of that field
        (``theta_degc[<zone>]``, …) not good as the list has nulls."""
        fields: list[tuple[str, StrictFloat | list[StrictFloat | None] | None]] = [
            (n, getattr(self, n)) for n in ("theta_degc", "e_bat_kwh", "theta_air_degc",
                                            "p_dem_kw", "p_server_kw", "p_pv_kw")]
        if self.delivered is not None:
            fields += [(DELIVERED_PREFIX + n, getattr(self.delivered, n))
                       for n in ("q_heat_kw", "q_cool_kw", "p_bat_kw", "p_chp_kw", "q_rad_kw",
                                 "p_grid_kw")]
        for name, value in fields:
            if isinstance(value, list):
                nulls = sum(v is None for v in value)
                bad = sum(1 for k, q in self.quality.items()
                          if k.startswith(name + "[") and q.quality is not Quality.good)
                if nulls > bad:
                    raise ValueError(f"{name}: {nulls} null value(s) and {bad} point(s) whose "
                                     f"quality is not good (a point never read is stale)")
            elif value is None and self.quality_of(name) is Quality.good:
                raise ValueError(f"{name}: a null value needs a quality that is not good (a "
                                 f"point never read is stale)")
        return self

    def quality_of(self, name: str) -> Quality:
        """The quality of point ``name`` (good when the measurement does not list it)."""
        q = self.quality.get(name)
        return Quality.good if q is None else q.quality

    def not_good(self) -> dict[str, Quality]:
        """Every listed point whose quality is not good, by name."""
        return {n: q.quality for n, q in self.quality.items() if q.quality is not Quality.good}


class CompleteDelivered(Delivered):
    """Delivered values that are all numbers (what a simulation reports)."""

    # narrower than the base (no null); a list is invariant to mypy, not to what is stored
    q_heat_kw: list[StrictFloat]  # type: ignore[assignment]
    q_cool_kw: list[StrictFloat]  # type: ignore[assignment]
    p_bat_kw: StrictFloat
    p_chp_kw: StrictFloat
    q_rad_kw: StrictFloat
    p_grid_kw: StrictFloat


class CompleteMeasurement(Measurement):
    """A measurement whose every value is a number: what a simulation (the twin) reports,
    where every point is measured at every step. A building gateway's may hold nulls."""

    theta_degc: list[StrictFloat]  # type: ignore[assignment]
    e_bat_kwh: StrictFloat
    theta_air_degc: StrictFloat
    p_dem_kw: StrictFloat
    p_server_kw: list[StrictFloat]  # type: ignore[assignment]
    p_pv_kw: StrictFloat
    delivered: CompleteDelivered | None = None


class Inputs(ApiModel):
    """The set-points for step k (validated against the plant's bounds)."""

    step: StepIndex = Field(description="the step these inputs are for")
    q_heat_kw: list[StrictFloat] = Field(description="heating per building zone [kW], ≥ 0")
    q_cool_kw: list[StrictFloat] = Field(description="cooling per zone [kW], ≤ 0")
    p_bat_kw: StrictFloat = Field(description="battery power [kW], > 0 charges")
    p_chp_kw: StrictFloat = Field(description="CHP electrical power [kW], ≥ 0")


class AdvanceRequest(ApiModel):
    expected_step: StepIndex = Field(description="the step the caller believes is current")


class Forecast(ApiModel):
    """Boundary signals for steps k..k+N−1 (perfect by default) and the recent past."""

    start_step: StepIndex
    time_utc: list[AwareDatetime]
    theta_air_degc: list[StrictFloat]
    p_dem_kw: list[StrictFloat] = Field(description="≤ 0")
    p_server_kw: list[list[StrictFloat]] = Field(description="per step, per server zone [kW], ≤ 0")
    p_pv_kw: list[StrictFloat] = Field(description="≥ 0")
    tod_h: list[StrictFloat] = Field(description="local time of day [h], 0–24")
    dow: list[Integer] = Field(description="local day of week, Monday = 0")
    theta_air_past_degc: list[StrictFloat] = Field(
        description="θ_air at k−2 and k−1 [°C] (the estimator's lagged features)"
    )


class Observation(ApiModel):
    """The measurement at step k and the forecast from k, in one answer."""

    measurement: Measurement
    forecast: Forecast


class Snapshot(ApiModel):
    """A restorable simulation state (FMU state plus step and boundary position).

    ``extra`` carries what the twin needs to resume exactly: the building fingerprint, the
    boundary time of step k, the inputs already written for k, the last advanced step and a
    SHA-256 of the state bytes.
    """

    simulation: Simulation
    fmu_state_b64: str = Field(description="serialized FMU state, base64")
    extra: dict[str, Integer | StrictFloat | str | list[StrictFloat]] = Field(default_factory=dict)
