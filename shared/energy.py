"""Energy and cost of a run's recorded steps (DESIGN §2.3): per day, per month, per run.

The report's energy KPIs (``ems report``: ``kpis.csv``, ``monthly_energy.csv``) and the
operator's page (``GET /api/energy``) both read these functions, so they give the same
numbers for the same run. Frames follow the column contract of :mod:`shared.step_frame`.
Warm-up steps never count. Days and months are local calendar ones in the building's time
zone (``site.timezone``). Signs are DESIGN §2.2's: P_grid > 0 imports, P_bat > 0
charges, P_pv ≥ 0.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pandas as pd

from shared.building import Building
from shared.errors import InvalidInput
from shared.plant import (
    boiler_gas_kwh,
    boiler_heat_kw,
    chp_gas_kwh,
    dumped_heat_kw,
    energy_cost_eur,
    peak_cost_eur,
)
from shared.step_frame import (
    DELIVERED_PREFIX,
    by_step,
    has_zone_columns,
    successor_rows,
    zone_matrix,
)

MONTH = "month"
DAY = "day"
Period = Literal["day", "month"]
"""How a summary groups the steps: local calendar days or months."""
PERIOD_FORMATS: dict[str, str] = {DAY: "%Y-%m-%d", MONTH: "%Y-%m"}

SUMMED = ("grid_import_kwh", "grid_export_kwh", "gas_boiler_kwh", "gas_chp_kwh",
          "chp_electricity_kwh", "chp_heat_dumped_kwh", "energy_cost_eur")
"""The report's monthly energy sums, in ``monthly_energy.csv``'s column order."""
EXTRA_SUMMED = ("pv_kwh", "battery_charge_kwh", "battery_discharge_kwh")
"""What the operator's summary adds: PV generation and the battery's throughput [kWh]."""
MONTHLY_COLUMNS = (*SUMMED, "peak_import_kw", "n_steps", "n_planned_fallback",
                   "gas_total_kwh", "peak_cost_eur", "total_cost_eur")


def local_period(time_utc: pd.Series, timezone: str, period: Period) -> pd.Series:
    """``YYYY-MM-DD`` (day) or ``YYYY-MM`` (month) of each timestamp's local calendar day or
    month."""
    if period not in PERIOD_FORMATS:
        raise InvalidInput(f"unknown period {period!r}; known: day, month", field="period")
    local = pd.to_datetime(time_utc, utc=True).dt.tz_convert(timezone)
    return local.dt.strftime(PERIOD_FORMATS[period])


def local_month(time_utc: pd.Series, timezone: str) -> pd.Series:
    """``YYYY-MM`` of each timestamp's local calendar month."""
    return local_period(time_utc, timezone, MONTH)






def _planned_q_rad_kw(frame: pd.DataFrame, building: Building) -> np.ndarray:
    if "q_rad_kw" in frame.columns:
        return frame["q_rad_kw"].to_numpy(dtype=float)
    n_b = len(building.building_idx)
    if not has_zone_columns(frame, "q_heat_kw", n_b) or "p_chp_kw" not in frame.columns:
        return np.full(len(frame), np.nan)
    q_heat = zone_matrix(frame, "q_heat_kw", n_b).sum(axis=1)
    # Q_heat = Q_rad + Q_chp (DESIGN §2.2); CHP heat beyond the demand is not boiler gas.
    return np.maximum(boiler_heat_kw(building.plant, q_heat,
                                     frame["p_chp_kw"].to_numpy(dtype=float)), 0.0)


def step_powers(frame: pd.DataFrame, building: Building) -> pd.DataFrame:
    """Grid, CHP and boiler power over each step k → k+1 [kW], and where each value came from.

    The plant's delivered values (reported at k+1) are used where recorded; otherwise the
    plan made at k. Columns ``step``, ``time_utc``, ``warmup``, ``p_grid_kw``, ``p_chp_kw``,
    ``q_rad_kw``, ``delivered`` (bool: all three from the plant), ``q_heat_total_kw``, and
    ``p_bat_kw`` (likewise) and ``p_pv_kw`` (recorded at k) where the frame has them.
    """
    f = by_step(frame)
    steps = f["step"].to_numpy(dtype=np.int64)
    planned = {
        "p_grid_kw": f["p_grid_kw"].to_numpy(dtype=float) if "p_grid_kw" in f else None,
        "p_chp_kw": f["p_chp_kw"].to_numpy(dtype=float) if "p_chp_kw" in f else None,
        "q_rad_kw": _planned_q_rad_kw(f, building),
    }
    nxt_c, has_next = successor_rows(steps)
    out = pd.DataFrame({"step": steps, "time_utc": f["time_utc"], "warmup": f["warmup"]})
    all_delivered = np.ones(len(f), dtype=bool)
    for name, plan in planned.items():
        plan_values = np.full(len(f), np.nan) if plan is None else plan
        col = DELIVERED_PREFIX + name
        if col in f.columns:
            delivered = np.where(has_next, f[col].to_numpy(dtype=float)[nxt_c], np.nan)
        else:
            delivered = np.full(len(f), np.nan)
        use = np.isfinite(delivered)
        all_delivered &= use
        out[name] = np.where(use, delivered, plan_values)
    out["delivered"] = all_delivered
    # the battery as the plant ran it (delivered, else planned) and the PV over k → k+1 (the
    # boundary recorded at k); NaN where the frame has neither (the report reads neither)
    p_bat = f["p_bat_kw"].to_numpy(dtype=float) if "p_bat_kw" in f else np.full(len(f), np.nan)
    bat_col = DELIVERED_PREFIX + "p_bat_kw"
    if bat_col in f.columns:
        delivered_bat = np.where(has_next, f[bat_col].to_numpy(dtype=float)[nxt_c], np.nan)
        p_bat = np.where(np.isfinite(delivered_bat), delivered_bat, p_bat)
    out["p_bat_kw"] = p_bat
    out["p_pv_kw"] = (f["p_pv_kw"].to_numpy(dtype=float) if "p_pv_kw" in f
                      else np.full(len(f), np.nan))
    out["q_heat_total_kw"] = _step_heat_kw(f, building, nxt_c, has_next)
    missing = [c for c in planned if out[c].isna().all() and len(out)]
    if missing:
        raise InvalidInput(f"no power data for {', '.join(missing)} (planned or delivered)")
    return out


def _step_heat_kw(f: pd.DataFrame, building: Building, nxt_c: np.ndarray,
                  has_next: np.ndarray) -> np.ndarray:
    """Σ Q_heat,i over each step k → k+1 [kW]: delivered where recorded, else planned, else NaN."""
    n_b = len(building.building_idx)
    out = np.full(len(f), np.nan)
    if has_zone_columns(f, "q_heat_kw", n_b):
        out = zone_matrix(f, "q_heat_kw", n_b).sum(axis=1)
    if has_zone_columns(f, DELIVERED_PREFIX + "q_heat_kw", n_b):
        delivered = zone_matrix(f, DELIVERED_PREFIX + "q_heat_kw", n_b).sum(axis=1)
        delivered = np.where(has_next, delivered[nxt_c], np.nan)
        out = np.where(np.isfinite(delivered), delivered, out)
    return out


def _energy_table(powers: pd.DataFrame, building: Building, period: Period = MONTH
                  ) -> pd.DataFrame:
    ts_h = building.ocp.ts_h
    plant, prices = building.plant, building.prices
    p_grid = powers["p_grid_kw"].to_numpy(dtype=float)
    import_kw = np.maximum(p_grid, 0.0)
    export_kw = np.maximum(-p_grid, 0.0)
    q_rad_kwh = powers["q_rad_kw"].to_numpy(dtype=float) * ts_h
    p_chp_kwh = powers["p_chp_kw"].to_numpy(dtype=float) * ts_h
    gas_boiler = boiler_gas_kwh(plant, q_rad_kwh)
    gas_chp = chp_gas_kwh(plant, p_chp_kwh)
    # CHP heat the emergency cooler rejected (Σ Q_heat = Q_rad + Q_chp − Q_dump); 0 where the
    # zones' heat is unknown
    dumped_kw = dumped_heat_kw(plant, powers["q_heat_total_kw"].to_numpy(dtype=float),
                               powers["p_chp_kw"].to_numpy(dtype=float),
                               powers["q_rad_kw"].to_numpy(dtype=float))
    dumped_kwh = np.nan_to_num(np.maximum(dumped_kw, 0.0)) * ts_h
    return pd.DataFrame(
        {
            period: local_period(powers["time_utc"], building.site.timezone,
                                 period).to_numpy(),
            "import_kw": import_kw,
            "grid_import_kwh": import_kw * ts_h,
            "grid_export_kwh": export_kw * ts_h,
            "gas_boiler_kwh": gas_boiler,
            "gas_chp_kwh": gas_chp,
            "chp_electricity_kwh": p_chp_kwh,
            "chp_heat_dumped_kwh": dumped_kwh,
            # ℓ_mon of DESIGN §2.3 without the peak, as the OCP prices it (shared.plant)
            "energy_cost_eur": energy_cost_eur(prices, plant, import_kwh=import_kw * ts_h,
                                               export_kwh=export_kw * ts_h, q_rad_kwh=q_rad_kwh,
                                               p_chp_kwh=p_chp_kwh),
            "delivered": powers["delivered"].to_numpy(dtype=bool),
            "pv_kwh": powers["p_pv_kw"].to_numpy(dtype=float) * ts_h,
            "battery_charge_kwh": np.maximum(powers["p_bat_kw"].to_numpy(dtype=float),
                                             0.0) * ts_h,
            "battery_discharge_kwh": np.maximum(-powers["p_bat_kw"].to_numpy(dtype=float),
                                                0.0) * ts_h,
        }
    )


def energy_summary(frame: pd.DataFrame, building: Building, period: Period = MONTH
                   ) -> pd.DataFrame:
    """Per local day or month: import/export/gas/PV/battery [kWh], ``peak_import_kw``,
    energy cost [€] and, per month, the peak and total cost [€].

    The peak cost of a month is c_peak times its highest import (what the OCP's incremental
    peak terms add up to over the month, starting from no import). A day's row has its own
    highest import but no peak or total cost (NaN): the peak is priced per month. PV and the
    battery are NaN for a frame without ``p_pv_kw`` / ``p_bat_kw``.
    """
    powers = step_powers(frame, building)
    table = _energy_table(powers.loc[~powers["warmup"].astype(bool)], building, period)
    out = table.groupby(period).agg(
        **{c: (c, "sum") for c in SUMMED},
        **{c: (c, lambda s: s.sum(min_count=1)) for c in EXTRA_SUMMED},
        peak_import_kw=("import_kw", "max"),
        n_steps=("import_kw", "size"),
        n_planned_fallback=("delivered", lambda s: int((~s).sum())),
    )
    out["gas_total_kwh"] = out["gas_boiler_kwh"] + out["gas_chp_kwh"]
    if period == MONTH:
        out["peak_cost_eur"] = peak_cost_eur(building.prices, out["peak_import_kw"])
        out["total_cost_eur"] = out["energy_cost_eur"] + out["peak_cost_eur"]
    else:
        out["peak_cost_eur"] = np.nan
        out["total_cost_eur"] = np.nan
    return out.sort_index()


def monthly_energy(frame: pd.DataFrame, building: Building) -> pd.DataFrame:
    """Per local month: import/export/gas [kWh], ``peak_import_kw``, energy, peak and total cost [€]
    (the report's ``monthly_energy.csv``; :func:`energy_summary` by month)."""
    return energy_summary(frame, building, MONTH)[list(MONTHLY_COLUMNS)]


def energy_kpis(frame: pd.DataFrame, building: Building) -> dict[str, float | int]:
    """Run totals: grid import/export, gas (boilers, CHP) [kWh], peak import [kW], cost [€]."""
    monthly = monthly_energy(frame, building)
    total = {
        c: float(monthly[c].sum())
        for c in ("grid_import_kwh", "grid_export_kwh", "gas_boiler_kwh", "gas_chp_kwh",
                  "gas_total_kwh", "chp_electricity_kwh", "chp_heat_dumped_kwh",
                  "energy_cost_eur", "peak_cost_eur",
                  "total_cost_eur")
    }
    total["peak_import_kw"] = float(monthly["peak_import_kw"].max()) if len(monthly) else 0.0
    total["n_steps"] = int(monthly["n_steps"].sum())
    total["n_planned_fallback"] = int(monthly["n_planned_fallback"].sum())
    return total
