"""The virtual building's plant and PLC program (issue #12 item 7), free of any protocol.

:class:`VirtualPlant` is the twin — the same :class:`~services.twin.simulations.SimulationManager`
the twin service runs, with its engine (the C twin FMU by default) and boundary data — driven by
a PLC instead of by ``POST advance``: at each step boundary it is stepped with the set-points the
PLC holds (zero-order hold over the step, as in the SiL loop) and publishes the new measurement.

:class:`Plc` is the site's own logic: the EMS's set-points count only while the EMS is
*enabled* (the ``enable`` point is set) and its *heartbeat* is alive (the counter changed within
``watchdog_s`` wall-clock seconds); otherwise a simple local thermostat runs the building
(:func:`local_thermostat`). Values are in the gateway API's units and signs (DESIGN §2.2).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from datetime import datetime
from enum import StrEnum

import numpy as np

from services.twin.boundary import BoundarySource
from services.twin.engine import EngineFactory
from services.twin.simulations import SimulationManager
from shared.building import Building
from shared.schemas.gateway import Inputs, Measurement, SimulationCreate
from shared.schemas.points import input_bounds

LOCAL_GAIN = 0.5
"""Fraction of the dead-beat gain C_i/T_s the local thermostat uses (a gentle P controller)."""


class Mode(StrEnum):
    ems = "ems"        # the EMS's set-points are applied
    local = "local"    # the local thermostat runs the building


def setpoint_names(building: Building) -> list[str]:
    """The set-point ids the plant applies (``q_rad_kw`` is derived by the plant itself)."""
    return list(input_bounds(building))


def local_thermostat(building: Building, theta_degc: np.ndarray) -> dict[str, float]:
    """The site's fallback: P-control of each zone to its comfort target, battery and CHP off.

    Building zones are heated (or cooled) toward θ_set with ``LOCAL_GAIN`` · C_i/T_s [kW/K];
    server zones are cooled to the top of their band plus their mean heat load. All clipped to
    the zone limits. Keys are the set-point ids of :func:`setpoint_names` [kW].
    """
    ocp = building.ocp
    theta = np.asarray(theta_degc, float)
    gain = LOCAL_GAIN * building.vector("c_th_kwh_per_k") / ocp.ts_h
    names = building.zone_names
    out: dict[str, float] = {}
    for i in building.building_idx:
        z = building.zones[i]
        out[f"q_heat_kw[{names[i]}]"] = float(np.clip(gain[i] * (ocp.theta_set_degc - theta[i]),
                                                      0.0, z.q_heat_max_kw))
    hi = ocp.server_band_degc[1]
    for i, z in enumerate(building.zones):
        if i in building.server_idx:
            demand = gain[i] * (theta[i] - hi) + z.server_mean_kw
        else:
            demand = gain[i] * (theta[i] - ocp.theta_set_degc - 1.0)  # cool only above +1 K
        out[f"q_cool_kw[{names[i]}]"] = -float(np.clip(demand, 0.0, z.q_cool_max_kw))
    out["p_bat_kw"] = 0.0
    out["p_chp_kw"] = 0.0
    return out


@dataclass
class Plc:
    """The PLC's watchdog: EMS control needs ``enable`` set and a live heartbeat."""

    watchdog_s: float
    clock: object = time.monotonic   # a callable giving wall seconds
    enable: bool = False
    heartbeat: int | None = None
    heartbeat_changed_s: float | None = None
    reason: str = "the EMS has not enabled itself yet"

    def now(self) -> float:
        return float(self.clock())  # type: ignore[operator]

    def see(self, *, heartbeat: float | None, enable: float | None) -> None:
        """What the field server holds now for the heartbeat and enable points."""
        if heartbeat is not None and math.isfinite(heartbeat):
            hb = int(heartbeat)
            if self.heartbeat is not None and hb != self.heartbeat:
                self.heartbeat_changed_s = self.now()   # alive: seen *changing*
            self.heartbeat = hb
        if enable is not None:
            self.enable = bool(enable)

    def mode(self) -> Mode:
        if not self.enable:
            self.reason = "enable point cleared"
            return Mode.local
        if self.heartbeat_changed_s is None:
            self.reason = "no heartbeat seen"
            return Mode.local
        age = self.now() - self.heartbeat_changed_s
        if age > self.watchdog_s:
            self.reason = f"heartbeat stopped {age:.1f} s ago (watchdog {self.watchdog_s:g} s)"
            return Mode.local
        self.reason = ""
        return Mode.ems

    def heartbeat_age_s(self) -> float | None:
        return None if self.heartbeat_changed_s is None else self.now() - self.heartbeat_changed_s

    def reset(self) -> None:
        """A PLC restart: enable cleared, heartbeat forgotten."""
        self.enable, self.heartbeat, self.heartbeat_changed_s = False, None, None


@dataclass
class StepLog:
    """What the plant did over one step k → k+1."""

    step: int
    time_utc: datetime
    mode: Mode
    reason: str
    applied: dict[str, float]
    theta_degc: list[float] = field(default_factory=list)   # measured at k


class VirtualPlant:
    """The twin's simulation of the building, stepped at the site clock's step boundaries."""

    def __init__(self, building: Building, engine_factory: EngineFactory,
                 boundary: BoundarySource, *, dataset: str, year: int, start_utc: datetime,
                 seed: int = 42, sensor_noise_sigma_k: float | None = None,
                 engine_kind: str = "fmu") -> None:
        self.building = building
        self.manager = SimulationManager(building, engine_factory, boundary,
                                         engine_kind=engine_kind, max_simulations=1)
        self.sim = self.manager.create(SimulationCreate(
            dataset=dataset, year=year, start_utc=start_utc, seed=seed,
            sensor_noise_sigma_k=sensor_noise_sigma_k))
        self.bounds = input_bounds(building)
        self.names = building.zone_names
        self.current = self.manager.measurements(self.sim.id)

    @property
    def step_index(self) -> int:
        return self.current.step

    def clip(self, setpoints: dict[str, float]) -> dict[str, float]:
        """Set-points clipped to the plant's bounds (missing or non-finite ones: 0)."""
        out = {}
        for name, (lo, hi) in self.bounds.items():
            v = setpoints.get(name, 0.0)
            out[name] = float(np.clip(v, lo, hi)) if math.isfinite(v) else 0.0
        return out

    def step(self, setpoints: dict[str, float]) -> Measurement:
        """Step k → k+1 with ``setpoints`` (clipped) held over the step; the new measurement."""
        s = self.clip(setpoints)
        b, names = self.building, self.names
        k = self.current.step
        inputs = Inputs(step=k,
                        q_heat_kw=[s[f"q_heat_kw[{names[i]}]"] for i in b.building_idx],
                        q_cool_kw=[s[f"q_cool_kw[{z}]"] for z in names],
                        p_bat_kw=s["p_bat_kw"], p_chp_kw=s["p_chp_kw"])
        self.manager.put_inputs(self.sim.id, inputs)
        self.manager.advance(self.sim.id, k)
        self.current = self.manager.measurements(self.sim.id)
        return self.current

    def values(self) -> dict[str, float]:
        """Every measurement id of the mapping files (``shared.fieldmap.mapping``) → value.

        The delivered values are 0 before the first step (nothing was delivered yet).
        """
        m, b, names = self.current, self.building, self.names
        out = {f"theta_degc[{z}]": float(v) for z, v in zip(names, m.theta_degc, strict=True)}
        out["e_bat_kwh"] = m.e_bat_kwh
        out["theta_air_degc"] = m.theta_air_degc
        out["p_dem_kw"] = m.p_dem_kw
        for i, v in zip(b.server_idx, m.p_server_kw, strict=True):
            out[f"p_server_kw[{names[i]}]"] = float(v)
        out["p_pv_kw"] = m.p_pv_kw
        d = m.delivered
        for j, i in enumerate(b.building_idx):
            out[f"delivered.q_heat_kw[{names[i]}]"] = d.q_heat_kw[j] if d else 0.0
        for i, z in enumerate(names):
            out[f"delivered.q_cool_kw[{z}]"] = d.q_cool_kw[i] if d else 0.0
        out["delivered.p_bat_kw"] = d.p_bat_kw if d else 0.0
        out["delivered.p_chp_kw"] = d.p_chp_kw if d else 0.0
        out["delivered.q_rad_kw"] = d.q_rad_kw if d else 0.0
        out["delivered.p_grid_kw"] = d.p_grid_kw if d else 0.0
        return out

    def close(self) -> None:
        self.manager.close()
