"""Gateway points (DESIGN §7 ``GET /points``) and input validation against the plant's bounds.

Pure functions of the building description. Point names: ``<field>`` for building-wide values,
``<field>[<zone>]`` for per-zone values, in the zone order of the description.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.building import Building
from shared.errors import InvalidInput
from shared.schemas.gateway import Inputs, Point, PointKind, Points


@dataclass(frozen=True)
class Command:
    """Set-points for one step, as :func:`validate_inputs` accepts them (the twin's engines
    take them, :class:`services.twin.engine.TwinEngine`); the engine clips them to the plant's
    limits. Here, not in the twin, because the gateway validates the same inputs."""

    q_heat_kw: np.ndarray           # per building zone, ≥ 0
    q_cool_kw: np.ndarray           # per zone, ≤ 0
    p_bat_kw: float                 # > 0 charges
    p_chp_kw: float                 # ≥ 0


def zone_point(field: str, zone: str) -> str:
    return f"{field}[{zone}]"


def input_bounds(building: Building) -> dict[str, tuple[float, float]]:
    """(lower, upper) of every input point [kW] (DESIGN §2.2 bounds and the zone table)."""
    bounds: dict[str, tuple[float, float]] = {}
    for i in building.building_idx:
        z = building.zones[i]
        bounds[zone_point("q_heat_kw", z.name)] = (0.0, z.q_heat_max_kw)
    for z in building.zones:
        bounds[zone_point("q_cool_kw", z.name)] = (-z.q_cool_max_kw, 0.0)
    p = building.plant
    bounds["p_bat_kw"] = (-p.p_bat_max_kw, p.p_bat_max_kw)
    bounds["p_chp_kw"] = (0.0, p.p_chp_max_kw)
    return bounds


def points(building: Building) -> Points:
    """Every measurement, input and boundary signal with unit, bounds and description."""
    p = building.plant
    names = building.zone_names
    servers = [names[i] for i in building.server_idx]
    out: list[Point] = []
    m, inp, bnd = PointKind.measurement, PointKind.input, PointKind.boundary
    for z in names:
        out.append(Point(name=zone_point("theta_degc", z), kind=m, unit="degC",
                         description=f"measured air temperature of zone {z}"))
    out.append(Point(name="e_bat_kwh", kind=m, unit="kWh", lower=p.e_bat_min_kwh,
                     upper=p.e_bat_max_kwh, description="battery energy held"))
    out.append(Point(name="theta_air_degc", kind=m, unit="degC", description="ambient air temperature"))
    out.append(Point(name="p_dem_kw", kind=m, unit="kW", upper=0.0,
                     description="building electrical load, servers included (consumption < 0)"))
    for z in servers:
        out.append(Point(name=zone_point("p_server_kw", z), kind=m, unit="kW", upper=0.0,
                         description=f"metered server load in {z} (consumption < 0)"))
    out.append(Point(name="p_pv_kw", kind=m, unit="kW", lower=0.0, upper=p.pv_peak_kwp,
                     description="PV power"))
    out.append(Point(name="p_grid_kw", kind=m, unit="kW", lower=p.p_grid_min_kw,
                     upper=p.p_grid_max_kw,
                     description="grid power over the last step from the balance of DESIGN §2.2 "
                                 "with the delivered values (> 0 imports)"))
    out.append(Point(name="q_rad_kw", kind=m, unit="kW", lower=0.0, upper=p.q_rad_max_kw,
                     description="boiler heat over the last step, max(Σ Q_heat − P_chp/c_cur, 0)"))
    descriptions = {
        "q_heat_kw": "heating set-point of zone {z} (delivered clipped to its limit)",
        "q_cool_kw": "cooling set-point of zone {z}, ≤ 0 (delivered clipped to its limit)",
        "p_bat_kw": "battery power set-point, > 0 charges (delivered within energy limits, "
                    "charge/discharge efficiency applies)",
        "p_chp_kw": "CHP electrical power set-point",
    }
    for name, (lo, hi) in input_bounds(building).items():
        field, _, rest = name.partition("[")
        out.append(Point(name=name, kind=inp, unit="kW", lower=lo, upper=hi,
                         description=descriptions[field].format(z=rest.rstrip("]"))))
    out.append(Point(name="forecast.theta_air_degc", kind=bnd, unit="degC",
                     description="ambient air temperature over the horizon"))
    out.append(Point(name="forecast.p_dem_kw", kind=bnd, unit="kW", upper=0.0,
                     description="building load over the horizon"))
    out.append(Point(name="forecast.p_server_kw", kind=bnd, unit="kW", upper=0.0,
                     description="server loads over the horizon, per server zone"))
    out.append(Point(name="forecast.p_pv_kw", kind=bnd, unit="kW", lower=0.0,
                     description="PV power over the horizon"))
    return Points(zones=names, building_zones=[names[i] for i in building.building_idx],
                  server_zones=servers, ts_s=building.ocp.ts_s, points=out)


def validate_inputs(building: Building, inputs: Inputs) -> Command:
    """The engine command for valid inputs; :class:`InvalidInput` naming the first bad point."""
    names = building.zone_names
    b_names = [names[i] for i in building.building_idx]
    if len(inputs.q_heat_kw) != len(b_names):
        raise InvalidInput(f"q_heat_kw needs {len(b_names)} values (one per building zone "
                           f"{b_names}), got {len(inputs.q_heat_kw)}", point="q_heat_kw")
    if len(inputs.q_cool_kw) != len(names):
        raise InvalidInput(f"q_cool_kw needs {len(names)} values (one per zone), "
                           f"got {len(inputs.q_cool_kw)}", point="q_cool_kw")
    values = {zone_point("q_heat_kw", z): v for z, v in zip(b_names, inputs.q_heat_kw, strict=True)}
    values |= {zone_point("q_cool_kw", z): v for z, v in zip(names, inputs.q_cool_kw, strict=True)}
    values |= {"p_bat_kw": inputs.p_bat_kw, "p_chp_kw": inputs.p_chp_kw}
    for name, (lo, hi) in input_bounds(building).items():
        v = values[name]
        if not math.isfinite(v):
            raise InvalidInput(f"{name} is not a finite number", point=name)
        if v < lo or v > hi:
            raise InvalidInput(f"{name} = {v} kW lies outside its bounds [{lo}, {hi}] kW",
                               point=name, value=v, lower=lo, upper=hi)
    return Command(q_heat_kw=np.asarray(inputs.q_heat_kw, float),
                   q_cool_kw=np.asarray(inputs.q_cool_kw, float),
                   p_bat_kw=float(inputs.p_bat_kw), p_chp_kw=float(inputs.p_chp_kw))
