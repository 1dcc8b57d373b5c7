"""Study metrics and energy KPIs (DESIGN §6, §2.3): plain functions on arrays and frames.

The energy and cost KPIs live in :mod:`shared.energy` (the operator's page computes the same
numbers); they are re-exported here for the report.

Prediction quality, with r(k) = x(k+1) − x̂(1|k) the remaining one-step error of the
compensated prediction (for S0, where ε̃ = 0, the raw residual) and w_i = C_i / Σ_j C_j::

    WARE(k) = Σ_i w_i |r_i(k)|        WMARE = mean_k WARE(k)
    WMRE    = mean_k Σ_i w_i r_i(k)   (signed: shows bias)
    RMSE    = Σ_{i∈building} w_b,i sqrt(mean_k (θ_i(k) − θ_set)²)   (tracking)

Everything here is in kelvin [K]; the report shows 10⁻³ K. Frames follow the column
contract of :mod:`shared.step_frame`. Warm-up steps never count. Months are
local calendar months in the building's time zone (``site.timezone``).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pandas as pd

from shared.building import Building
from shared.energy import MONTH, energy_kpis, local_month, monthly_energy, step_powers
from shared.errors import InvalidInput
from shared.step_frame import by_step as _sorted
from shared.step_frame import (
    has_zone_columns,
    zone_columns,
    zone_matrix,
)
from shared.step_frame import successor_rows as _successor

__all__ = ["MONTH", "energy_kpis", "local_month", "monthly_energy", "step_powers"]

ErrorSource = Literal["prediction", "residual"]
"""How r(k) is formed: ``prediction`` is x(k+1) − x̂(1|k) (DESIGN §6); ``residual`` is
ε(k) − ε̃(0|k) from the recorded residual, which uses the *delivered* inputs and so
excludes the effect of the plant clipping a planned move (equal when nothing is clipped)."""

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
