"""Study metrics and energy KPIs (DESIGN §6, §2.3): plain functions on arrays and frames.

Prediction quality, with r(k) = x(k+1) − x̂(1|k) the remaining one-step error of the
compensated prediction (for S0, where ε̃ = 0, the raw residual) and w_i = C_i / Σ_j C_j::

    WARE(k) = Σ_i w_i |r_i(k)|        WMARE = mean_k WARE(k)
    WMRE    = mean_k Σ_i w_i r_i(k)   (signed: shows bias)
    RMSE    = Σ_{i∈building} w_b,i sqrt(mean_k (θ_i(k) − θ_set)²)   (tracking)

Everything here is in kelvin [K]; the report shows 10⁻³ K. Frames follow the column
contract of :mod:`services.orchestrator.frames`. Warm-up steps never count. Months are
local calendar months in the building's time zone (Europe/Berlin by default).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pandas as pd

from services.orchestrator.frames import (
    DELIVERED_PREFIX,
    has_zone_columns,
    zone_columns,
    zone_matrix,
)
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

ErrorSource = Literal["prediction", "residual"]
"""How r(k) is formed: ``prediction`` is x(k+1) − x̂(1|k) (DESIGN §6); ``residual`` is
ε(k) − ε̃(0|k) from the recorded residual, which uses the *delivered* inputs and so
excludes the effect of the plant clipping a planned move (equal when nothing is clipped)."""

MONTH = "month"

# --- array core ----------------------------------------------------------------------


def ware(r: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """WARE(k) = Σ_i w_i |r_i(k)| for each row of r (T, n) [K]."""
    return np.abs(np.asarray(r, float)) @ np.asarray(weights, float)


def weighted_error(r: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Σ_i w_i r_i(k) for each row (signed) [K]."""
    return np.asarray(r, float) @ np.asarray(weights, float)


def wmare(r: np.ndarray, weights: np.ndarray) -> float:
    """WMARE = mean_k WARE(k) [K]; NaN for no rows."""
    values = ware(r, weights)
    return float(values.mean()) if values.size else float("nan")


def wmre(r: np.ndarray, weights: np.ndarray) -> float:
    """WMRE = mean_k Σ_i w_i r_i(k) [K] (signed); NaN for no rows."""
    values = weighted_error(r, weights)
    return float(values.mean()) if values.size else float("nan")


def tracking_rmse(theta_degc: np.ndarray, weights: np.ndarray, theta_set_degc: float) -> float:
    """RMSE = Σ_i w_i sqrt(mean_k (θ_i(k) − θ_set)²) over the columns of θ (T, n_b) [K]."""
    theta = np.asarray(theta_degc, float)
    if theta.shape[0] == 0:
        return float("nan")
    per_zone = np.sqrt(np.mean((theta - theta_set_degc) ** 2, axis=0))
    return float(per_zone @ np.asarray(weights, float))


# --- frames --------------------------------------------------------------------------


def local_month(time_utc: pd.Series, timezone: str) -> pd.Series:
    """``YYYY-MM`` of each timestamp's local calendar month."""
    local = pd.to_datetime(time_utc, utc=True).dt.tz_convert(timezone)
    return local.dt.strftime("%Y-%m")


def _sorted(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.sort_values("step", kind="stable").reset_index(drop=True)


def _successor(steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For sorted steps: the row index of step k+1 (clamped) and whether it is recorded."""
    nxt = np.searchsorted(steps, steps + 1)
    nxt_c = np.minimum(nxt, max(len(steps) - 1, 0))
    has_next = (nxt < len(steps)) & (steps[nxt_c] == steps + 1)
    return nxt_c, has_next


def remaining_error(
    frame: pd.DataFrame, building: Building, *, source: ErrorSource = "prediction"
) -> pd.DataFrame:
    """r(k) for every non-warm-up step k whose successor k+1 is recorded.

    Returns columns ``step``, ``time_utc`` (of step k) and ``r_1..n`` [K]. Steps whose r has
    a missing value (a gap, no recorded residual) are left out.
    """
    f = _sorted(frame)
    n = building.n_zones
    steps = f["step"].to_numpy(dtype=np.int64)
    nxt_c, has_next = _successor(steps)
    if source == "prediction":
        r = zone_matrix(f, "theta_degc", n)[nxt_c] - zone_matrix(f, "x_hat_next_degc", n)
    elif source == "residual":
        if not has_zone_columns(f, "residual_prev", n):
            raise InvalidInput("source='residual' needs the residual_prev_i columns")
        eps = zone_matrix(f, "eps_tilde_0", n) if has_zone_columns(f, "eps_tilde_0", n) else 0.0
        r = zone_matrix(f, "residual_prev", n)[nxt_c] - eps
    else:
        raise InvalidInput(f"unknown error source {source!r}")
    keep = has_next & ~f["warmup"].to_numpy(dtype=bool) & np.isfinite(r).all(axis=1)
    out = pd.DataFrame(r[keep], columns=zone_columns("r", n))
    out.insert(0, "time_utc", f["time_utc"].to_numpy()[keep])
    out.insert(0, "step", steps[keep])
    return out


def ware_frame(
    frame: pd.DataFrame, building: Building, *, source: ErrorSource = "prediction"
) -> pd.DataFrame:
    """Per-step ``step``, ``time_utc``, ``month``, ``ware_k`` and signed ``wre_k`` [K]."""
    r_frame = remaining_error(frame, building, source=source)
    r = r_frame[zone_columns("r", building.n_zones)].to_numpy()
    w = building.metric_weights
    return pd.DataFrame(
        {
            "step": r_frame["step"].to_numpy(),
            "time_utc": r_frame["time_utc"].to_numpy(),
            MONTH: local_month(r_frame["time_utc"], building.site.timezone).to_numpy(),
            "ware_k": ware(r, w),
            "wre_k": weighted_error(r, w),
        }
    )


def _evaluated(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.loc[~frame["warmup"].astype(bool)]


def _building_theta(frame: pd.DataFrame, building: Building) -> np.ndarray:
    theta = zone_matrix(frame, "theta_degc", building.n_zones)
    return theta[:, building.building_idx]


def run_metrics(
    frame: pd.DataFrame, building: Building, *, source: ErrorSource = "prediction"
) -> dict[str, float | int]:
    """Full-run ``wmare_k``, ``wmre_k``, ``rmse_k`` [K] and the step counts behind them."""
    wf = ware_frame(frame, building, source=source)
    evaluated = _evaluated(frame)
    theta = _building_theta(evaluated, building)
    return {
        "wmare_k": float(wf["ware_k"].mean()) if len(wf) else float("nan"),
        "wmre_k": float(wf["wre_k"].mean()) if len(wf) else float("nan"),
        "rmse_k": tracking_rmse(theta, building.comfort_weights, building.ocp.theta_set_degc),
        "n_error_steps": len(wf),
        "n_steps": len(evaluated),
    }


def monthly_metrics(
    frame: pd.DataFrame, building: Building, *, source: ErrorSource = "prediction"
) -> pd.DataFrame:
    """Per local calendar month: ``wmare_k``, ``wmre_k``, ``rmse_k`` [K] and step counts.

    Indexed by ``month`` (``YYYY-MM``), sorted. A month's RMSE uses its own steps only.
    """
    wf = ware_frame(frame, building, source=source)
    errors = wf.groupby(MONTH).agg(
        wmare_k=("ware_k", "mean"), wmre_k=("wre_k", "mean"), n_error_steps=("ware_k", "size")
    )
    evaluated = _evaluated(frame)
    months = local_month(evaluated["time_utc"], building.site.timezone)
    theta = _building_theta(evaluated, building)
    rows = {}
    for month in sorted(set(months)):
        mask = (months == month).to_numpy()
        rows[month] = {
            "rmse_k": tracking_rmse(
                theta[mask], building.comfort_weights, building.ocp.theta_set_degc
            ),
            "n_steps": int(mask.sum()),
        }
    tracking = pd.DataFrame.from_dict(rows, orient="index", columns=["rmse_k", "n_steps"])
    out = errors.join(tracking, how="outer").sort_index()
    out.index.name = MONTH
    out["n_error_steps"] = out["n_error_steps"].fillna(0).astype(int)
    out["n_steps"] = out["n_steps"].fillna(0).astype(int)
    return out[["wmare_k", "wmre_k", "rmse_k", "n_error_steps", "n_steps"]]


# --- energy and cost (DESIGN §2.3) ----------------------------------------------------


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
    ``q_rad_kw``, ``delivered`` (bool: all three from the plant).
    """
    f = _sorted(frame)
    steps = f["step"].to_numpy(dtype=np.int64)
    planned = {
        "p_grid_kw": f["p_grid_kw"].to_numpy(dtype=float) if "p_grid_kw" in f else None,
        "p_chp_kw": f["p_chp_kw"].to_numpy(dtype=float) if "p_chp_kw" in f else None,
        "q_rad_kw": _planned_q_rad_kw(f, building),
    }
    nxt_c, has_next = _successor(steps)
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


def _energy_table(powers: pd.DataFrame, building: Building) -> pd.DataFrame:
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
            MONTH: local_month(powers["time_utc"], building.site.timezone).to_numpy(),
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
        }
    )


def monthly_energy(frame: pd.DataFrame, building: Building) -> pd.DataFrame:
    """Per local month: import/export/gas [kWh], ``peak_import_kw``, energy, peak and total cost [€].

    The peak cost of a month is c_peak times its highest import (what the OCP's incremental
    peak terms add up to over the month, starting from no import).
    """
    powers = step_powers(frame, building)
    table = _energy_table(powers.loc[~powers["warmup"].astype(bool)], building)
    sums = ["grid_import_kwh", "grid_export_kwh", "gas_boiler_kwh", "gas_chp_kwh",
            "chp_electricity_kwh", "chp_heat_dumped_kwh", "energy_cost_eur"]
    out = table.groupby(MONTH).agg(
        **{c: (c, "sum") for c in sums},
        peak_import_kw=("import_kw", "max"),
        n_steps=("import_kw", "size"),
        n_planned_fallback=("delivered", lambda s: int((~s).sum())),
    )
    out["gas_total_kwh"] = out["gas_boiler_kwh"] + out["gas_chp_kwh"]
    out["peak_cost_eur"] = peak_cost_eur(building.prices, out["peak_import_kw"])
    out["total_cost_eur"] = out["energy_cost_eur"] + out["peak_cost_eur"]
    return out.sort_index()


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


ORACLE = "SO"
"""The scenario whose ε̃ is the true residual (no estimation error)."""
ORACLE_COMFORT = "SOc"
"""The same with J_mon weighted 0 (no cost trade-off either: what the plant cannot do)."""
FULL_PERIOD = "full"


def tracking_decomposition(rmse: pd.DataFrame) -> pd.DataFrame:
    """Where the tracking error comes from (issue 17 item 4), per year and period.

    ``rmse`` has columns ``scenario``, ``year``, ``period`` (``full`` or a ``YYYY-MM`` month)
    and ``rmse_mk``. For every (year, period) that has both SO and SOc:

    * ``plant_limits_mk`` = RMSE(SOc): the error left with a perfect ε̃ and comfort only;
    * ``cost_tradeoff_mk`` = RMSE(SO) − RMSE(SOc): what weighing euros against comfort adds;
    * ``estimation_<X>_mk`` = RMSE(X) − RMSE(SO) for every other scenario X of that year:
      what the estimation error of X's ε̃ adds.

    Empty (no rows) when no year has both oracle scenarios.
    """
    cols = ["year", "period", "plant_limits_mk", "cost_tradeoff_mk"]
    if rmse.empty:
        return pd.DataFrame(columns=cols)
    wide = rmse.pivot_table(index=["year", "period"], columns="scenario", values="rmse_mk",
                            aggfunc="first")
    if ORACLE not in wide.columns or ORACLE_COMFORT not in wide.columns:
        return pd.DataFrame(columns=cols)
    wide = wide.loc[wide[ORACLE].notna() & wide[ORACLE_COMFORT].notna()]
    out = pd.DataFrame(index=wide.index)
    out["plant_limits_mk"] = wide[ORACLE_COMFORT]
    out["cost_tradeoff_mk"] = wide[ORACLE] - wide[ORACLE_COMFORT]
    others = [c for c in wide.columns if c not in (ORACLE, ORACLE_COMFORT)]
    for name in sorted(others, key=scenario_order):
        out[f"estimation_{name}_mk"] = wide[name] - wide[ORACLE]
    out = out.reset_index()
    out["_month"] = out["period"] != FULL_PERIOD   # the full period first, then the months
    out = (out.sort_values(["year", "_month", "period"]).drop(columns="_month")
           .reset_index(drop=True))
    out.columns.name = None
    return out


def scenario_order(name: str) -> tuple[int, str]:
    """S0, S0i, S1, … SO, SOc: by the scenario's number, then its name (no number: last)."""
    digits = "".join(ch for ch in name if ch.isdigit())
    return (int(digits) if digits else 10**6, name)
