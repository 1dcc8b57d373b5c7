"""Synthetic step records for tests and the benchmark (seeded; not a simulation)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np

from shared.schemas.datastore import StepRecord

STEP_S = 1800
WARMUP_STEPS = 336  # 7 days of half-hour steps (DESIGN §6)
E_BAT_RANGE_KWH = (10.0, 88.0)  # the shipped building's battery limits (DESIGN §2.2)


def synthetic_steps(
    n: int,
    *,
    seed: int,
    first_step: int = 0,
    start_utc: datetime = datetime(2022, 12, 24, 23, 0, tzinfo=UTC),
    n_zones: int = 9,
    n_server: int = 2,
    horizon: int | None = 48,
    warmup_steps: int = WARMUP_STEPS,
) -> list[StepRecord]:
    """``n`` plausible, fully populated records from ``first_step`` on, drawn from ``seed``.

    Step k's ``residual_prev`` is None for the run's first step (step 0), as the controller
    writes it. Heating lists hold the heated zones (``n_zones − n_server``), as the controller
    writes them; every value lies within the datastore's bounds for the shipped building.
    """
    rng = np.random.default_rng(seed)
    n_heated = n_zones - n_server
    out = []
    for k in range(first_step, first_step + n):
        t = start_utc + timedelta(seconds=STEP_S * k)
        tod = (t.hour + t.minute / 60.0 + 1.0) % 24.0
        out.append(StepRecord(
            step=k, time_utc=t, warmup=k < warmup_steps,
            theta_degc=(21.0 + rng.normal(0, 0.5, n_zones)).tolist(),
            e_bat_kwh=float(rng.uniform(*E_BAT_RANGE_KWH)), theta_air_degc=float(rng.normal(5, 4)),
            p_dem_kw=float(-rng.uniform(20, 80)), p_server_kw=(-rng.uniform(5, 15, n_server)).tolist(),
            p_pv_kw=float(rng.uniform(0, 30)), tod_h=tod, dow=t.weekday(),
            q_heat_kw=rng.uniform(0, 20, n_heated).tolist(),
            q_cool_kw=(-rng.uniform(0, 5, n_zones)).tolist(),
            p_bat_kw=float(rng.normal(0, 10)), p_chp_kw=float(rng.uniform(0, 50)),
            p_grid_kw=float(rng.normal(0, 40)),
            delivered={"q_heat_kw": rng.uniform(0, 20, n_heated).tolist(), "ok": True},
            x_hat_next_degc=(21.0 + rng.normal(0, 0.5, n_zones)).tolist(),
            eps_tilde_0=rng.normal(0, 0.05, n_zones).tolist(),
            eps_tilde_horizon=(rng.normal(0, 0.05, (horizon, n_zones)).tolist()
                               if horizon else None),
            residual_prev=None if k == 0 else rng.normal(0, 0.05, n_zones).tolist(),
            model_name="run-x", model_version=1, solver="clarabel", solver_status="optimal",
            solve_time_s=float(rng.uniform(0.005, 0.02)), solver_iterations=int(rng.integers(5, 30)),
            objective=float(rng.normal(100, 10)),
            cost_terms={"import_eur": float(rng.uniform(0, 5)),
                        "comfort_k2": float(rng.uniform(0, 1))},
            degraded=[] if k % 100 else ["estimator_unavailable: test"],
        ))
    return out
