"""The gray-box building model the controller believes (DESIGN.md §2.2, §5).

States x = θ_1..θ_n [°C]; inputs u = [Q_heat of the building zones, Q_cool of all zones] [kW];
disturbances d = [θ_air, Q_other,1..n] [°C, kW]. Time is in hours inside the model.
Plain functions on numpy arrays; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from shared.building import Building


@dataclass(frozen=True)
class ContinuousModel:
    """dx/dt = Ac x + Bc u + Sc d, t in hours."""

    Ac: np.ndarray
    Bc: np.ndarray
    Sc: np.ndarray


@dataclass(frozen=True)
class DiscreteModel:
    """x(k+1) = A x(k) + B u(k) + S d(k) (+ ε(k)), sampled every ``ts_h`` hours."""

    A: np.ndarray
    B: np.ndarray
    S: np.ndarray
    ts_h: float

    @property
    def n_x(self) -> int:
        return self.A.shape[0]

    @property
    def n_u(self) -> int:
        return self.B.shape[1]

    @property
    def n_d(self) -> int:
        return self.S.shape[1]


def continuous_model(building: Building) -> ContinuousModel:
    """The zone heat balances of DESIGN §2.2 as continuous-time matrices.

    C_i dθ_i/dt = Q_heat,i + Q_cool,i + Q_other,i − Σ_j β_ij (θ_i − θ_j) − H_air,i (θ_i − θ_air)
    """
    c = building.vector("c_th_kwh_per_k")
    h_air = building.vector("h_air_kw_per_k")
    beta = building.beta_matrix_kw_per_k
    n = building.n_zones
    c_inv = np.diag(1.0 / c)
    conductance = beta - np.diag(beta.sum(axis=1) + h_air)
    heat_select = np.eye(n)[:, building.building_idx]
    Ac = c_inv @ conductance
    Bc = c_inv @ np.hstack([heat_select, np.eye(n)])
    Sc = c_inv @ np.hstack([h_air[:, None], np.eye(n)])
    return ContinuousModel(Ac=Ac, Bc=Bc, Sc=Sc)


def discretize_zoh(model: ContinuousModel, ts_h: float) -> DiscreteModel:
    """Exact zero-order-hold discretization via the matrix exponential of the augmented matrix."""
    n = model.Ac.shape[0]
    inputs = np.hstack([model.Bc, model.Sc])
    m = inputs.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = model.Ac
    aug[:n, n:] = inputs
    phi = expm(aug * ts_h)
    A = phi[:n, :n]
    gamma = phi[:n, n:]
    n_u = model.Bc.shape[1]
    return DiscreteModel(A=A, B=gamma[:, :n_u], S=gamma[:, n_u:], ts_h=ts_h)


def discrete_model(building: Building) -> DiscreteModel:
    """The building's gray-box model sampled at the OCP step (DESIGN §2.2, T_s = 0.5 h)."""
    return discretize_zoh(continuous_model(building), building.ocp.ts_h)


def q_other_kw(building: Building, theta_ground_mean_degc: float) -> np.ndarray:
    """The gray-box model's constant heat flows Q_other,i [kW] (DESIGN §2.2).

    Building zones lose −H_ground,i·(θ_set − θ̄_ground) to the ground; server zones get their
    mean server heat.
    """
    h_ground = building.vector("h_ground_kw_per_k")
    q = -h_ground * (building.ocp.theta_set_degc - theta_ground_mean_degc)
    q[building.server_idx] = building.vector("server_mean_kw")[building.server_idx]
    return q


def stack_inputs(q_heat_kw: np.ndarray, q_cool_kw: np.ndarray) -> np.ndarray:
    """u = [Q_heat of the building zones, Q_cool of every zone]; leading axes are kept."""
    return np.concatenate([np.asarray(q_heat_kw, float), np.asarray(q_cool_kw, float)], axis=-1)


def stack_disturbances(theta_air_degc: np.ndarray | float, q_other: np.ndarray) -> np.ndarray:
    """d = [θ_air, Q_other,1..n]; ``theta_air_degc`` may be a scalar or a (T,) series."""
    theta = np.atleast_1d(np.asarray(theta_air_degc, float))
    q = np.asarray(q_other, float)
    if theta.size == 1 and q.ndim == 1:
        return np.concatenate([theta, q])
    q2 = np.broadcast_to(q, (theta.size, q.shape[-1]))
    return np.column_stack([theta, q2])


def predict_one_step(
    model: DiscreteModel,
    x: np.ndarray,
    u: np.ndarray,
    d: np.ndarray,
    eps: np.ndarray | None = None,
) -> np.ndarray:
    """x(k+1) = A x + B u + S d (+ ε̃) for one step, or row-wise for stacked (T, ·) arrays."""
    x_next = x @ model.A.T + u @ model.B.T + d @ model.S.T
    return x_next if eps is None else x_next + eps


def predict_horizon(
    model: DiscreteModel,
    x0: np.ndarray,
    u: np.ndarray,
    d: np.ndarray,
    eps: np.ndarray | None = None,
) -> np.ndarray:
    """States x(0..N) for inputs u (N, n_u), disturbances d (N, n_d), residual estimates (N, n_x).

    Everything but A x is summed for all steps at once, then x(n+1) = A x(n) + drive(n).
    """
    drive = u @ model.B.T + d @ model.S.T
    if eps is not None:
        drive = drive + eps
    xs = np.empty((u.shape[0] + 1, model.n_x))
    xs[0] = x0
    for n in range(u.shape[0]):
        xs[n + 1] = model.A @ xs[n] + drive[n]
    return xs


def residual(
    model: DiscreteModel, x: np.ndarray, x_next: np.ndarray, u: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """ε(k) = x(k+1) − (A x(k) + B u(k) + S d(k)) from measured states and applied inputs (§5).

    Works on one step or row-wise on (T, ·) arrays.
    """
    return x_next - predict_one_step(model, x, u, d)


def steady_state(cmodel: ContinuousModel, u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The zone temperatures where dx/dt = 0 for constant u and d [°C]."""
    return np.linalg.solve(cmodel.Ac, -(cmodel.Bc @ u + cmodel.Sc @ d))
