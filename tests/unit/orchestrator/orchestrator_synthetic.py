"""Synthetic per-run step frames (documented flat shape) for the orchestrator tests."""

from __future__ import annotations

import numpy as np
import pandas as pd

from shared.building import Building
from shared.step_frame import zone_columns

WARMUP_STEPS = 336


def make_run_frame(
    building: Building,
    *,
    start_local: str = "2022-12-25 00:00",
    n_steps: int = 800,
    warmup_steps: int = WARMUP_STEPS,
    seed: int = 0,
    error_scale_k: float = 0.05,
    bias_k: float = 0.0,
) -> pd.DataFrame:
    """A run's steps in the documented flat shape, with a known remaining error.

    θ wanders around the set point; x̂(1|k) = θ(k+1) − r(k) with r drawn from the seed.
    """
    rng = np.random.default_rng(seed)
    n, n_b = building.n_zones, len(building.building_idx)
    start = pd.Timestamp(start_local, tz=building.site.timezone).tz_convert("UTC")
    time_utc = pd.date_range(start, periods=n_steps, freq=f"{building.ocp.ts_s}s")
    theta = 22.0 + np.cumsum(rng.normal(0, 0.05, (n_steps, n)), axis=0)
    r = bias_k + error_scale_k * rng.standard_normal((n_steps, n))
    x_hat = np.vstack([theta[1:], theta[-1:]]) - r
    eps_tilde = 0.5 * r
    residual_prev = np.vstack([np.full((1, n), np.nan), (r + eps_tilde)[:-1]])
    frame = pd.DataFrame(
        {"step": np.arange(n_steps), "time_utc": time_utc,
         "warmup": np.arange(n_steps) < warmup_steps}
    )
    for prefix, values in (("theta_degc", theta), ("x_hat_next_degc", x_hat),
                           ("eps_tilde_0", eps_tilde), ("residual_prev", residual_prev)):
        frame[zone_columns(prefix, n)] = values
    frame["p_grid_kw"] = rng.uniform(-200, 600, n_steps)
    frame["p_chp_kw"] = rng.uniform(0, 199, n_steps)
    frame[zone_columns("q_heat_kw", n_b)] = rng.uniform(0, 80, (n_steps, n_b))
    frame["model_name"] = "residual"
    frame["model_version"] = np.where(np.arange(n_steps) < n_steps // 2, 1, 2)
    frame["degraded"] = ""
    return frame
