"""Synthetic identification data from an independent reference of the gray-box physics.

The zone balances of DESIGN §2.2 are written here from the text, zone by zone, and integrated
with SciPy's ``solve_ivp`` over every step with the inputs, the ambient temperature and a seeded
unmodelled heat held constant (zero-order hold): no code of ``shared.model`` is used, so a fit
that recovers the parameters checks the model's discretization too.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from shared.building import Building, ZoneKind

START_UTC = pd.Timestamp("2023-01-02 00:00", tz="UTC")
NOISE_HEAT_KW = 0.3
"""σ of the unmodelled heat per zone and step (white, seeded) [kW]."""
REFERENCE_RTOL = 1e-10
FEEDBACK_KW_PER_K = 15.0


def zone_rhs(building: Building, theta: np.ndarray, q_kw: np.ndarray,
             theta_air_degc: float) -> np.ndarray:
    """dθ_i/dt [K/h] of C_i dθ_i/dt = Q_i − Σ_j β_ij (θ_i − θ_j) − H_air,i (θ_i − θ_air)."""
    idx = {z.name: i for i, z in enumerate(building.zones)}
    flow = np.array(q_kw, float)
    for i, z in enumerate(building.zones):
        flow[i] -= z.h_air_kw_per_k * (theta[i] - theta_air_degc)
    for c in building.couplings:
        a, b = idx[c.a], idx[c.b]
        flow[a] -= c.beta_kw_per_k * (theta[a] - theta[b])
        flow[b] -= c.beta_kw_per_k * (theta[b] - theta[a])
    return flow / np.array([z.c_th_kwh_per_k for z in building.zones])


def q_other_reference(building: Building) -> np.ndarray:
    """Q_other,i [kW]: ground loss −H_ground,i·(θ_set − θ̄_ground), or the mean server heat."""
    out = []
    for z in building.zones:
        if z.kind is ZoneKind.server:
            out.append(z.server_mean_kw)
        else:
            out.append(-z.h_ground_kw_per_k
                       * (building.ocp.theta_set_degc - building.ocp.theta_ground_mean_degc))
    return np.array(out)


PUBLISHED_HEAT_MAX_KW = {"office_north": 120.0, "office_south": 120.0, "hall_a": 250.0,
                        "hall_b": 220.0, "workshop": 120.0, "emissions_lab": 100.0,
                        "canteen": 80.0, "server_1": 0.0, "server_2": 0.0}
PUBLISHED_COOL_MAX_KW = {"office_north": 80.0, "office_south": 100.0, "hall_a": 100.0,
                        "hall_b": 80.0, "workshop": 50.0, "emissions_lab": 80.0,
                        "canteen": 60.0, "server_1": 60.0, "server_2": 50.0}


def make_frame(truth: Building, n_steps: int, seed: int, *,
               noise_heat_kw: float = NOISE_HEAT_KW, feedback: bool = False) -> pd.DataFrame:
    """An identification frame (``services.orchestrator.run.identify``) of ``n_steps`` steps simulated with the
    parameters of ``truth``: ambient temperature with a daily cycle, heating and cooling random
    (piecewise constant over 2 h), seeded. ``feedback`` adds a proportional control to 22 °C,
    which makes the inputs depend on the noise (closed loop, as in a run)."""
    rng = np.random.default_rng(seed)
    n = truth.n_zones
    b_idx = truth.building_idx
    ts_h = truth.ocp.ts_h
    q_other = q_other_reference(truth)
    # the excitation's amplitudes are the published capacities (DESIGN §2.1), not the
    # description's sizing (building 1.2.0 is dimensioned from design loads), so the data and
    # the fit's tolerances do not move when the shipped capacities do
    qh_max = np.array([PUBLISHED_HEAT_MAX_KW[z.name] for z in truth.zones])[b_idx]
    qc_max = np.array([PUBLISHED_COOL_MAX_KW[z.name] for z in truth.zones])
    # server rooms are cooled about their mean heat (random ± 0.2 of their limit), so they stay
    # near their band; building zones get random cooling below 0.2 of their limit
    server = np.array([z.kind is ZoneKind.server for z in truth.zones])
    cool_base = np.where(server, q_other - 0.2 * qc_max, 0.0)
    t_h = np.arange(n_steps) * ts_h
    theta_air = 4.0 + 5.0 * np.sin(2 * np.pi * (t_h - 9.0) / 24.0) + rng.normal(0, 0.7, n_steps)
    theta = np.empty((n_steps, n))
    q_heat = np.empty((n_steps, len(b_idx)))
    q_cool = np.empty((n_steps, n))
    x = np.array(truth.initial_state.theta_degc, float)
    for k in range(n_steps):
        theta[k] = x
        if k % 4 == 0:
            r_heat, r_cool = rng.uniform(0, 1, len(b_idx)), rng.uniform(0, 1, n)
        gain = FEEDBACK_KW_PER_K if feedback else 0.0
        gap = truth.ocp.theta_set_degc - x
        q_heat[k] = np.clip(0.4 * qh_max * r_heat + gain * gap[b_idx], 0, qh_max)
        # server rooms are cooled about their mean heat, so they stay near the set point
        cool = cool_base + 0.4 * qc_max * r_cool * np.where(server, 1.0, 0.5) \
            + gain * np.maximum(-gap, 0)
        q_cool[k] = -np.clip(cool, 0, qc_max)
        q = q_other + noise_heat_kw * rng.standard_normal(n) + q_cool[k]
        q[b_idx] += q_heat[k]
        sol = solve_ivp(lambda _t, th, q=q, ta=theta_air[k]: zone_rhs(truth, th, q, ta),
                        (0.0, ts_h), x, method="DOP853", rtol=REFERENCE_RTOL,
                        atol=REFERENCE_RTOL)
        x = sol.y[:, -1]
    frame = pd.DataFrame({"time_utc": START_UTC + pd.to_timedelta(np.arange(n_steps) * ts_h,
                                                                     unit="h")})
    for i in range(n):
        frame[f"theta_degc_{i + 1}"] = theta[:, i]
    frame["theta_air_degc"] = theta_air
    for j in range(len(b_idx)):
        frame[f"q_heat_kw_{j + 1}"] = q_heat[:, j]
    for i in range(n):
        frame[f"q_cool_kw_{i + 1}"] = q_cool[:, i]
    return frame
