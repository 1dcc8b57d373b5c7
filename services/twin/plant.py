"""The plant's actuators and battery as pure functions (DESIGN §2.2, §3).

The C twin FMU implements the same rules internally; the fake twin and user FMUs without a
battery or clipping of their own use these.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.twin.engine import Command, DeliveredValues
from shared.building import Building
from shared.plant import boiler_heat_kw, chp_heat_kw, dumped_heat_kw, grid_power_kw


@dataclass(frozen=True)
class Actuation:
    q_heat_kw: np.ndarray    # per building zone, delivered
    q_cool_kw: np.ndarray    # per zone, delivered
    p_chp_kw: float
    q_chp_kw: float
    q_rad_kw: float
    q_dump_kw: float = 0.0


def actuate(building: Building, command: Command) -> Actuation:
    """Clip heating, cooling and CHP to their limits; boilers make up the rest of the heat.

    Q_rad = max(Σ Q_heat − Q_chp, 0), Q_chp = P_chp / c_cur. When Σ Q_heat exceeds what CHP and
    boilers can give (Q_chp + Q_rad,max), heating is cut back in proportion. CHP heat beyond
    Σ Q_heat goes to the emergency cooler (Q_dump); beyond its capacity the CHP is turned down.
    """
    p = building.plant
    heat_max = building.vector("q_heat_max_kw")[building.building_idx]
    cool_max = building.vector("q_cool_max_kw")
    q_heat = np.clip(np.asarray(command.q_heat_kw, float), 0.0, heat_max)
    q_cool = np.clip(np.asarray(command.q_cool_kw, float), -cool_max, 0.0)
    p_chp = float(np.clip(command.p_chp_kw, 0.0, p.p_chp_max_kw))
    q_chp = chp_heat_kw(p, p_chp)
    available = q_chp + p.q_rad_max_kw
    total = float(q_heat.sum())
    if total > available and total > 0:
        q_heat = q_heat * (available / total)
        total = available
    if q_chp - total > p.heat_dump_max_kw:
        q_chp = total + p.heat_dump_max_kw
        p_chp = q_chp * p.c_cur
    q_rad = max(boiler_heat_kw(p, total, p_chp), 0.0)
    return Actuation(q_heat_kw=q_heat, q_cool_kw=q_cool, p_chp_kw=p_chp, q_chp_kw=q_chp,
                     q_rad_kw=q_rad, q_dump_kw=max(dumped_heat_kw(p, total, p_chp, q_rad), 0.0))


def battery_step(building: Building, e_kwh: float, p_bat_kw: float, dt_h: float,
                 eta_charge: float, eta_discharge: float) -> tuple[float, float]:
    """(delivered power [kW], energy at the end [kWh]) for a power command over ``dt_h`` hours.

    Power is clipped to ±P_bat,max and then reduced so the energy lands on its limit.
    """
    p = building.plant
    power = float(np.clip(p_bat_kw, -p.p_bat_max_kw, p.p_bat_max_kw))
    if dt_h <= 0:
        return 0.0, e_kwh
    if power > 0:
        if e_kwh + eta_charge * power * dt_h > p.e_bat_max_kwh:
            power = max((p.e_bat_max_kwh - e_kwh) / (eta_charge * dt_h), 0.0)
        return power, e_kwh + eta_charge * power * dt_h
    if power < 0:
        if e_kwh + power * dt_h / eta_discharge < p.e_bat_min_kwh:
            power = min((p.e_bat_min_kwh - e_kwh) * eta_discharge / dt_h, 0.0)
        return power, e_kwh + power * dt_h / eta_discharge
    return 0.0, e_kwh


def delivered(building: Building, act: Actuation, p_bat_kw: float, p_dem_kw: float,
              p_pv_kw: float) -> DeliveredValues:
    return DeliveredValues(
        q_heat_kw=act.q_heat_kw, q_cool_kw=act.q_cool_kw, p_bat_kw=p_bat_kw, p_chp_kw=act.p_chp_kw,
        q_rad_kw=act.q_rad_kw,
        p_grid_kw=grid_power_kw(building.plant, p_bat_kw, act.p_chp_kw,
                                float(act.q_cool_kw.sum()), p_dem_kw, p_pv_kw),
    )
