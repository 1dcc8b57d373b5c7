"""The gray-box model against independent references (SciPy solve_ivp, hand-solved systems)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from shared.building import load_building
from shared.model import (
    continuous_model,
    discrete_model,
    predict_horizon,
    q_other_kw,
    residual,
    stack_disturbances,
    stack_inputs,
    steady_state,
)

B = load_building()
M = discrete_model(B)
CM = continuous_model(B)


def _rhs_by_hand(theta: np.ndarray, q_heat: np.ndarray, q_cool: np.ndarray,
                 theta_air: float, q_other: np.ndarray) -> np.ndarray:
    """dθ/dt of DESIGN §2.2 written zone by zone from the description, not from the matrices."""
    out = np.zeros(B.n_zones)
    names = B.zone_names
    heat = np.zeros(B.n_zones)
    heat[B.building_idx] = q_heat
    for i, z in enumerate(B.zones):
        flow = heat[i] + q_cool[i] + q_other[i] - z.h_air_kw_per_k * (theta[i] - theta_air)
        for c in B.couplings:
            if c.a == names[i]:
                flow -= c.beta_kw_per_k * (theta[i] - theta[names.index(c.b)])
            elif c.b == names[i]:
                flow -= c.beta_kw_per_k * (theta[i] - theta[names.index(c.a)])
        out[i] = flow / z.c_th_kwh_per_k
    return out


def test_shapes() -> None:
    assert M.A.shape == (9, 9) and M.B.shape == (9, 16) and M.S.shape == (9, 10)
    assert M.ts_h == 0.5


def test_discrete_matches_solve_ivp_with_piecewise_constant_inputs() -> None:
    rng = np.random.default_rng(7)
    n_steps = 24
    q_other = q_other_kw(B, 11.13)
    theta = np.array(B.initial_state.theta_degc, float)
    x_ref = theta.copy()
    x = theta.copy()
    for _ in range(n_steps):
        q_heat = rng.uniform(0, B.vector("q_heat_max_kw")[B.building_idx])
        q_cool = -rng.uniform(0, B.vector("q_cool_max_kw"))
        theta_air = float(rng.uniform(-10, 30))
        sol = solve_ivp(
            lambda _t, y, qh=q_heat, qc=q_cool, ta=theta_air: _rhs_by_hand(y, qh, qc, ta, q_other),
            (0.0, M.ts_h), x_ref, method="DOP853", rtol=1e-12, atol=1e-12,
        )
        x_ref = sol.y[:, -1]
        u = stack_inputs(q_heat, q_cool)
        d = stack_disturbances(theta_air, q_other)
        x = M.A @ x + M.B @ u + M.S @ d
        np.testing.assert_allclose(x, x_ref, atol=1e-8, rtol=0)


def test_steady_state_matches_hand_solved_system() -> None:
    # Two coupled building zones would do, but the whole building is as easy: at rest
    # 0 = Q_i − Σ_j β_ij(θ_i − θ_j) − H_air,i(θ_i − θ_air) is a linear system K θ = b.
    theta_air = 0.0
    q_other = q_other_kw(B, 11.13)
    q_heat = np.full(7, 50.0)
    q_cool = np.zeros(9)
    q_cool[7:] = [-30.0, -22.0]
    beta = B.beta_matrix_kw_per_k
    h_air = B.vector("h_air_kw_per_k")
    K = np.diag(beta.sum(1) + h_air) - beta
    heat = np.zeros(9)
    heat[:7] = q_heat
    rhs = heat + q_cool + q_other + h_air * theta_air
    theta_hand = np.linalg.solve(K, rhs)
    u = stack_inputs(q_heat, q_cool)
    d = stack_disturbances(theta_air, q_other)
    np.testing.assert_allclose(steady_state(CM, u, d), theta_hand, atol=1e-9)
    # ... and it is a fixed point of the discrete model
    np.testing.assert_allclose(M.A @ theta_hand + M.B @ u + M.S @ d, theta_hand, atol=1e-9)
    # servers at mean heat with matching cooling: a server room only exchanges with air and its
    # neighbour, so its temperature follows from its own balance (hand check of one row)
    i = 7
    j = 5  # emissions_lab
    lhs = (beta[i, j] + h_air[i]) * theta_hand[i] - beta[i, j] * theta_hand[j]
    assert lhs == pytest.approx(q_other[i] + q_cool[i] + h_air[i] * theta_air)


def test_q_other_signs() -> None:
    q = q_other_kw(B, 11.13)
    np.testing.assert_allclose(q[0], -0.4 * (22 - 11.13))
    np.testing.assert_allclose(q[7:], [30, 22])


def test_residual_is_exact_model_error() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(15, 25, (5, 9))
    u = rng.uniform(-20, 20, (5, 16))
    d = stack_disturbances(rng.uniform(-5, 5, 5), q_other_kw(B, 11.0))
    eps = rng.normal(0, 0.1, (5, 9))
    x_next = x @ M.A.T + u @ M.B.T + d @ M.S.T + eps
    np.testing.assert_allclose(residual(M, x, x_next, u, d), eps, atol=1e-12)


def test_horizon_prediction_equals_repeated_steps() -> None:
    rng = np.random.default_rng(2)
    u = rng.uniform(-20, 20, (48, 16))
    d = stack_disturbances(rng.uniform(-5, 5, 48), q_other_kw(B, 11.0))
    eps = rng.normal(0, 0.05, (48, 9))
    xs = predict_horizon(M, np.full(9, 20.0), u, d, eps)
    x = np.full(9, 20.0)
    for n in range(48):
        x = M.A @ x + M.B @ u[n] + M.S @ d[n] + eps[n]
    np.testing.assert_allclose(xs[-1], x, atol=1e-10)


def test_coupling_conserves_heat() -> None:
    # With no air exchange and no inputs, inter-zone flows only move heat: Σ C_i θ_i is constant.
    c = B.vector("c_th_kwh_per_k")
    beta = B.beta_matrix_kw_per_k
    Ac = np.diag(1 / c) @ (beta - np.diag(beta.sum(1)))
    rng = np.random.default_rng(3)
    x0 = rng.uniform(10, 30, 9)
    sol = solve_ivp(lambda _t, y: Ac @ y, (0, 10), x0, rtol=1e-10, atol=1e-10)
    assert c @ sol.y[:, -1] == pytest.approx(c @ x0, rel=1e-9)

