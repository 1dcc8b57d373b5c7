"""The plant and its prices, written once (DESIGN §2.2, §2.3; issue 19).

Every function here is written with ``+ − * /``, ``@`` and ``** 2`` only, so the same code
builds the OCP's cvxpy constraints and costs, computes a plan's cost in numpy, balances the
twin's delivered powers and fills the report's energy table. Arguments are floats, numpy
arrays or cvxpy expressions alike. Units: kW, kWh, hours, €; signs as DESIGN §2.2 (supply
positive: P_grid > 0 imports, P_bat > 0 charges, Q_cool ≤ 0, P_dem ≤ 0).

The equations are homogeneous in the powers, so the OCP may pass powers in its scaled units
(``POWER_SCALE_KW``) to the balance and coupling functions; the cost functions take energies
per step in kWh.
"""

from __future__ import annotations

from typing import Any, TypeVar

from shared.building import Plant, Prices

T = TypeVar("T")


# --- electrical and thermal balances -------------------------------------------------------


def grid_balance_kw(plant: Plant, p_grid: Any, p_bat: Any, p_chp: Any, q_cool_total: Any,
                    p_dem: Any, p_pv: Any) -> Any:
    """The residual of 0 = P_grid − P_bat + P_chp + Q_cool/ε_c + P_dem + P_pv [kW]."""
    return p_grid - p_bat + p_chp + q_cool_total / plant.eer_cooling + p_dem + p_pv


def grid_power_kw(plant: Plant, p_bat: Any, p_chp: Any, q_cool_total: Any, p_dem: Any,
                  p_pv: Any) -> Any:
    """P_grid that closes the balance: P_bat − P_chp − Q_cool/ε_c − P_dem − P_pv [kW]."""
    return p_bat - p_chp - q_cool_total / plant.eer_cooling - p_dem - p_pv


def chp_heat_kw(plant: Plant, p_chp: Any) -> Any:
    """Q_chp = P_chp / c_cur: the CHP's heat for its electrical power [kW]."""
    return p_chp / plant.c_cur


def heat_supply_kw(plant: Plant, q_rad: Any, p_chp: Any, q_dump: Any = 0.0) -> Any:
    """Q_rad + Q_chp − Q_dump: the heat boilers and CHP put into the heating circuit, less what
    the emergency cooler rejects [kW]; it equals Σ Q_heat,i (the heat coupling).

    Q_dump ≥ 0 is this project's departure from the published model (issue 17,
    docs/design.md "CHP heat rejection"): without it the CHP's heat has to go into the zones,
    and an MPC that runs the CHP for its electricity cools that heat away again.
    """
    return q_rad + chp_heat_kw(plant, p_chp) - q_dump


def boiler_heat_kw(plant: Plant, q_heat_total: Any, p_chp: Any) -> Any:
    """Q_rad = Σ Q_heat − Q_chp: the boilers' share of the heat the zones take [kW] (negative:
    CHP heat beyond the demand, which the emergency cooler rejects; see
    :func:`dumped_heat_kw`)."""
    return q_heat_total - chp_heat_kw(plant, p_chp)


def dumped_heat_kw(plant: Plant, q_heat_total: Any, p_chp: Any, q_rad: Any) -> Any:
    """Q_dump = Q_rad + Q_chp − Σ Q_heat: the heat coupling solved for the rejected heat [kW]."""
    return q_rad + chp_heat_kw(plant, p_chp) - q_heat_total


def battery_energy_next_kwh(e_kwh: Any, p_bat_kw: Any, ts_h: float) -> Any:
    """E(k+1) = E(k) + P_bat(k)·T_s [kWh] (the gray-box battery is lossless)."""
    return e_kwh + p_bat_kw * ts_h


# --- costs ---------------------------------------------------------------------------------


def boiler_gas_kwh(plant: Plant, q_rad_kwh: Any) -> Any:
    """Gas the boilers burn for their heat [kWh]: Q_rad / η_boiler."""
    return q_rad_kwh / plant.eta_boiler


def chp_gas_kwh(plant: Plant, p_chp_kwh: Any) -> Any:
    """Gas the CHP burns for its electricity [kWh]: P_chp / η_chp,el."""
    return p_chp_kwh / plant.eta_chp_el


def gas_cost_eur(prices: Any, gas_kwh: Any) -> Any:
    """c_gas · gas [€]. ``prices``: a :class:`Prices` or anything with its fields (the OCP's
    parameters)."""
    return prices.c_gas_eur_per_kwh * gas_kwh


def import_cost_eur(prices: Any, import_kwh: Any) -> Any:
    """c_buy · imported energy [€]."""
    return prices.c_buy_eur_per_kwh * import_kwh


def export_credit_eur(prices: Any, export_kwh: Any) -> Any:
    """c_sell · exported energy [€] (credited: it is subtracted from the cost)."""
    return prices.c_sell_eur_per_kwh * export_kwh


def energy_cost_eur(prices: Any, plant: Plant, *, import_kwh: Any, export_kwh: Any,
                    q_rad_kwh: Any, p_chp_kwh: Any) -> Any:
    """ℓ_mon without the peak: gas for boilers and CHP, import, minus the export credit [€]."""
    gas = gas_cost_eur(prices, boiler_gas_kwh(plant, q_rad_kwh) + chp_gas_kwh(plant, p_chp_kwh))
    return gas + import_cost_eur(prices, import_kwh) - export_credit_eur(prices, export_kwh)


def peak_cost_eur(prices: Any, peak_excess_kw: Any) -> Any:
    """c_peak · the amount the month's import peak grows by [€]."""
    return prices.c_peak_eur_per_kw * peak_excess_kw


def comfort_k2(weights: Any, deviation_k: Any) -> Any:
    """Σ_n Σ_i w_i (θ_i(n) − θ_set)² over the building zones [K²]; ``deviation_k`` is
    (steps, zones), ``weights`` (zones,)."""
    return ((deviation_k ** 2) @ weights).sum()


def server_k(weights: Any, below_k: Any, above_k: Any) -> Any:
    """Σ_n Σ_i w_i (below + above) over the server zones [K]: the hinge of J_server, with the
    amounts below and above the band given (slack variables in the OCP)."""
    return ((below_k + above_k) @ weights).sum()


__all__ = [
    "Plant", "Prices", "battery_energy_next_kwh", "boiler_gas_kwh", "boiler_heat_kw",
    "chp_gas_kwh", "chp_heat_kw", "comfort_k2", "dumped_heat_kw", "energy_cost_eur", "export_credit_eur",
    "gas_cost_eur", "grid_balance_kw", "grid_power_kw", "heat_supply_kw", "import_cost_eur",
    "peak_cost_eur", "server_k",
]
