"""An independent reference of the twin's physics (DESIGN §3), solved with SciPy solve_ivp.

Written from DESIGN.md §3 in matrix form, separately from the C code: state
z = [θ_air,1..n, θ_mass,1..n] [°C], time in hours, dz/dt = M z + w with M and w rebuilt for every
30-minute step (boundary signals and set-points are held over a step). Used by the integration
tests only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from shared.building import Building


@dataclass
class StepInputs:
    theta_air_degc: float
    theta_ground_degc: float
    p_dem_kw: float
    occupancy: float
    p_server_kw: np.ndarray       # per server zone, ≤ 0
    irr_facade_w_m2: np.ndarray   # per zone
    q_heat_kw: np.ndarray         # per building zone (delivered, already clipped)
    q_cool_kw: np.ndarray         # per zone (delivered)


class ReferenceTwin:
    def __init__(self, building: Building) -> None:
        b = building
        self.b = b
        n = b.n_zones
        c = b.vector("c_th_kwh_per_k")
        alpha = b.vector("air_fraction")
        self.c_air = alpha * c
        self.c_mass = (1 - alpha) * c
        # two capacities in series relax with τ = C_a C_m / (H_am (C_a + C_m))
        self.h_am = self.c_air * self.c_mass / (c * b.twin.air_mass_time_constant_h)
        self.h_air = b.vector("h_air_kw_per_k")
        self.h_ground = b.vector("h_ground_kw_per_k")
        self.beta = b.beta_matrix_kw_per_k
        self.is_server = np.zeros(n, bool)
        self.is_server[b.server_idx] = True
        floor = b.vector("floor_m2")
        self.floor_share = np.where(self.is_server, 0.0, floor) / floor[~self.is_server].sum()
        self.persons = b.vector("persons_per_m2") * floor
        self.windows = b.vector("windows_m2")
        theta0 = np.asarray(b.initial_state.theta_degc, float)
        self.z = np.concatenate([theta0, theta0])

    def system(self, s: StepInputs) -> tuple[np.ndarray, np.ndarray]:
        b, tw, n = self.b, self.b.twin, self.b.n_zones
        share = tw.h_air_share_on_air_node
        vent = np.where(self.is_server, 0.0, tw.ventilation_factor * self.h_air * s.occupancy)
        # conductances [kW/K]: air node to ambient, mass node to ambient, mass to ground
        g_air_amb = share * self.h_air + vent
        g_mass_amb = (1 - share) * self.h_air
        lap = self.beta - np.diag(self.beta.sum(axis=1))
        K = np.zeros((2 * n, 2 * n))
        K[:n, :n] = lap - np.diag(g_air_amb + self.h_am)
        K[:n, n:] = np.diag(self.h_am)
        K[n:, :n] = np.diag(self.h_am)
        K[n:, n:] = -np.diag(g_mass_amb + self.h_am + self.h_ground)
        # heat sources [kW]
        servers_kw = -np.asarray(s.p_server_kw, float)
        non_server = max(-s.p_dem_kw - servers_kw.sum(), 0.0)
        q_plug = tw.plug_heat_fraction * non_server * self.floor_share
        q_occ = np.where(self.is_server, 0.0, tw.person_sensible_kw * self.persons * s.occupancy)
        q_srv = np.zeros(n)
        q_srv[b.server_idx] = np.maximum(servers_kw, 0.0)
        sun = self.windows * tw.window_g_value * np.maximum(s.irr_facade_w_m2, 0.0) / 1000.0
        q_heat = np.zeros(n)
        q_heat[b.building_idx] = s.q_heat_kw
        hvac = q_heat + np.asarray(s.q_cool_kw, float) + q_srv
        src_air = (tw.hvac_share_on_air_node * hvac + q_plug + q_occ
                   + tw.sun_share_on_air_node * sun + g_air_amb * s.theta_air_degc)
        src_mass = ((1 - tw.hvac_share_on_air_node) * hvac
                    + (1 - tw.sun_share_on_air_node) * sun + g_mass_amb * s.theta_air_degc
                    + self.h_ground * s.theta_ground_degc)
        cap = np.concatenate([self.c_air, self.c_mass])
        return K / cap[:, None], np.concatenate([src_air, src_mass]) / cap

    def step(self, s: StepInputs, dt_h: float = 0.5) -> np.ndarray:
        M, w = self.system(s)
        sol = solve_ivp(lambda t, z: M @ z + w, (0.0, dt_h), self.z, method="DOP853",
                        rtol=1e-11, atol=1e-11)
        self.z = sol.y[:, -1]
        return self.z.copy()
