"""The OCP (DESIGN §2.3) against independent references: closed form, SciPy, second solvers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from services.controller.ocp import (
    OcpInputs,
    OcpProblem,
    available_solvers,
    plan_residuals_kw,
)
from shared.building import Building, Prices
from shared.model import discrete_model, q_other_kw

ZERO_PRICES = Prices(c_gas_eur_per_kwh=0, c_buy_eur_per_kwh=0, c_sell_eur_per_kwh=0,
                     c_peak_eur_per_kw=0)
REL_AGREEMENT = 1e-4
OSQP_REL_AGREEMENT = 2e-3   # first-order: ~1e-6..1e-4 when polishing succeeds, 1.1e-3 not
# (seed 1 with building 1.2.0; eps 1e-6 reaches 6e-6 there but runs out of iterations on seed 2)
BALANCE_TOL_KW = 1e-6


@pytest.fixture(scope="module")
def full_ocp(building: Building) -> OcpProblem:
    return OcpProblem(building)


def tiny_building(base: Building) -> Building:
    """One heated zone and one server room, uncoupled: the tracking heat has a closed form (for
    DESIGN's J, so without the uniqueness term, which would trade 1e-5 of comfort for it)."""
    data = base.model_dump()
    data["ocp"]["input_regularization"] = 0.0
    office = dict(data["zones"][0])
    server = dict(data["zones"][7])
    data["zones"] = [office, server]
    data["couplings"] = []
    data["plant"]["server_loads_mean_kw"] = [data["plant"]["server_loads_mean_kw"][0]]
    data["initial_state"]["theta_degc"] = [22.0, 18.0]
    return Building.model_validate(data)


def realistic_inputs(building: Building, n_steps: int, rng: np.random.Generator,
                     **kw: object) -> OcpInputs:
    k = np.arange(n_steps) + rng.integers(0, 48)
    day = np.sin(2 * np.pi * (k - 12) / 48)
    return OcpInputs(
        theta_degc=rng.uniform(19, 24, building.n_zones),
        e_bat_kwh=float(rng.uniform(12, 86)),
        theta_air_degc=rng.uniform(-5, 15) + 5 * day,
        p_dem_kw=-250 - 60 * np.maximum(day, 0) - rng.uniform(0, 30, n_steps),
        p_pv_kw=np.maximum(0, rng.uniform(100, 600) * day),
        eps_tilde_k=rng.normal(0, 0.05, (n_steps, building.n_zones)),
        month_peak_kw=float(rng.uniform(0, 300)),
        **kw,  # type: ignore[arg-type]
    )


def test_tiny_case_tracks_the_closed_form_heat(building: Building) -> None:
    """Prices zero, ε̃ = 0, start at 22 °C under constant θ_air: the zone must stay at 22 °C,
    and the only net heat that does so is the steady loss H_air(22 − θ_air) + H_ground(22 − θ̄_g)."""
    tiny = tiny_building(building)
    ocp = OcpProblem(tiny, horizon_steps=12)
    theta_air = 3.0
    res = ocp.solve(OcpInputs(
        theta_degc=np.array([22.0, 18.0]), e_bat_kwh=50.0, theta_air_degc=np.full(12, theta_air),
        p_dem_kw=np.full(12, -200.0), p_pv_kw=np.zeros(12), prices=ZERO_PRICES), "CLARABEL")
    assert res.ok
    z = tiny.zones[0]
    q_hand_kw = (z.h_air_kw_per_k * (22 - theta_air)
                 + z.h_ground_kw_per_k * (22 - tiny.ocp.theta_ground_mean_degc))
    # without prices heating and cooling at once cost nothing: the *net* heat is what is unique
    net_kw = res.plan.q_heat_kw[:, 0] + res.plan.q_cool_kw[:, 0]
    np.testing.assert_allclose(net_kw, q_hand_kw, atol=1e-4)
    np.testing.assert_allclose(res.plan.theta_degc[:, 0], 22.0, atol=1e-6)
    server = res.plan.theta_degc[1:, 1]
    assert np.all((server > 15 - 1e-6) & (server < 21 + 1e-6))
    assert res.cost_terms["comfort_k2"] < 1e-10


def test_full_building_without_prices_tracks_22(building: Building, full_ocp: OcpProblem) -> None:
    """All seven heated zones reach and hold 22 °C from step 1 (the heating limits allow it)."""
    n = full_ocp.N
    theta0 = np.array([21.5, 22.3, 21.8, 22.0, 22.4, 21.7, 22.1, 18.0, 19.0])
    res = full_ocp.solve(OcpInputs(
        theta_degc=theta0, e_bat_kwh=50.0, theta_air_degc=np.full(n, 4.0),
        p_dem_kw=np.full(n, -250.0), p_pv_kw=np.zeros(n), prices=ZERO_PRICES), "PIQP")
    assert res.ok
    np.testing.assert_allclose(res.plan.theta_degc[1:, building.building_idx], 22.0, atol=1e-4)
    # hand check of one step: the heat that moves zone 1 (office_north) from x(0) to 22 °C
    model = discrete_model(building)
    q_other = q_other_kw(building, building.ocp.theta_ground_mean_degc)
    d0 = np.concatenate([[4.0], q_other])
    u0 = np.concatenate([res.plan.q_heat_kw[0], res.plan.q_cool_kw[0]])
    x1 = model.A @ theta0 + model.B @ u0 + model.S @ d0
    np.testing.assert_allclose(x1[building.building_idx], 22.0, atol=1e-4)


def _dense_qp_reference(building: Building, inp: OcpInputs, n_steps: int) -> float:
    """The §2.3 OCP (with the uniqueness term of ``OcpConfig.input_regularization``) written out
    densely in physical units and solved by SciPy's SLSQP."""
    b, plant, ocp = building, building.plant, building.ocp
    prices = inp.prices or b.prices
    m = discrete_model(b)
    q_other = q_other_kw(b, ocp.theta_ground_mean_degc)
    n, nb, ns = b.n_zones, len(b.building_idx), len(b.server_idx)
    N, ts = n_steps, ocp.ts_h
    sizes = {"theta": N * n, "qh": N * nb, "qc": N * n, "pbat": N, "pchp": N, "qrad": N,
             "qdump": N, "imp": N, "exp": N, "e": N, "slo": N * ns, "shi": N * ns, "peak": 1}
    offs, o = {}, 0
    for key, size in sizes.items():
        offs[key] = o
        o += size
    nz = o

    def sl(key: str) -> slice:
        return slice(offs[key], offs[key] + sizes[key])

    def idx(key: str, t: int, j: int = 0, width: int = 1) -> int:
        return offs[key] + t * width + j

    bounds = [(None, None)] * nz
    for t in range(N):
        for j in range(nb):
            bounds[idx("qh", t, j, nb)] = (0, b.zones[j].q_heat_max_kw)
        for j in range(n):
            bounds[idx("qc", t, j, n)] = (-b.zones[j].q_cool_max_kw, 0)
        bounds[idx("pbat", t)] = (-plant.p_bat_max_kw, plant.p_bat_max_kw)
        bounds[idx("pchp", t)] = (0, plant.p_chp_max_kw)
        bounds[idx("qrad", t)] = (0, plant.q_rad_max_kw)
        bounds[idx("qdump", t)] = (0, plant.heat_dump_max_kw)
        bounds[idx("imp", t)] = (0, plant.p_grid_max_kw)
        bounds[idx("exp", t)] = (0, -plant.p_grid_min_kw)
        bounds[idx("e", t)] = (plant.e_bat_min_kwh, plant.e_bat_max_kwh)
        for j in range(ns):
            bounds[idx("slo", t, j, ns)] = (0, None)
            bounds[idx("shi", t, j, ns)] = (0, None)
    bounds[offs["peak"]] = (0, None)

    eq_rows, eq_rhs = [], []
    for t in range(N):
        for i in range(n):   # θ(t+1) − A θ(t) − B u(t) = S d(t) + ε̃(t)
            row = np.zeros(nz)
            row[idx("theta", t, i, n)] = 1.0
            rhs = m.S[i] @ np.concatenate([[inp.theta_air_degc[t]], q_other]) + inp.eps_tilde_k[t, i]
            if t == 0:
                rhs += m.A[i] @ inp.theta_degc
            else:
                for j in range(n):
                    row[idx("theta", t - 1, j, n)] -= m.A[i, j]
            for j in range(nb):
                row[idx("qh", t, j, nb)] -= m.B[i, j]
            for j in range(n):
                row[idx("qc", t, j, n)] -= m.B[i, nb + j]
            eq_rows.append(row)
            eq_rhs.append(rhs)
        row = np.zeros(nz)   # E(t+1) − E(t) − P_bat·T_s = 0
        row[idx("e", t)] = 1.0
        row[idx("pbat", t)] = -ts
        if t > 0:
            row[idx("e", t - 1)] = -1.0
        eq_rows.append(row)
        eq_rhs.append(inp.e_bat_kwh if t == 0 else 0.0)
        row = np.zeros(nz)   # P_grid − P_bat + P_chp + Q_cool/ε_c = −P_dem − P_pv
        row[idx("imp", t)], row[idx("exp", t)] = 1.0, -1.0
        row[idx("pbat", t)], row[idx("pchp", t)] = -1.0, 1.0
        for j in range(n):
            row[idx("qc", t, j, n)] = 1.0 / plant.eer_cooling
        eq_rows.append(row)
        eq_rhs.append(-inp.p_dem_kw[t] - inp.p_pv_kw[t])
        row = np.zeros(nz)   # Σ Q_heat − Q_rad − P_chp/c_cur + Q_dump = 0
        row[idx("qh", t, 0, nb):idx("qh", t, 0, nb) + nb] = 1.0
        row[idx("qrad", t)] = -1.0
        row[idx("qdump", t)] = 1.0
        row[idx("pchp", t)] = -1.0 / plant.c_cur
        eq_rows.append(row)
        eq_rhs.append(0.0)
    a_eq, b_eq = np.array(eq_rows), np.array(eq_rhs)

    lo, hi = ocp.server_band_degc
    in_rows, in_rhs = [], []   # rows r with r·z ≥ rhs
    for t in range(N):
        for jj, i in enumerate(b.server_idx):
            row = np.zeros(nz)
            row[idx("slo", t, jj, ns)] = 1.0
            row[idx("theta", t, i, n)] = 1.0
            in_rows.append(row)
            in_rhs.append(lo)
            row = np.zeros(nz)
            row[idx("shi", t, jj, ns)] = 1.0
            row[idx("theta", t, i, n)] = -1.0
            in_rows.append(row)
            in_rhs.append(-hi)
        row = np.zeros(nz)
        row[offs["peak"]] = 1.0
        row[idx("imp", t)] = -1.0
        in_rows.append(row)
        in_rhs.append(-inp.month_peak_kw)
    a_in, b_in = np.array(in_rows), np.array(in_rhs)

    lin = np.zeros(nz)
    wm = ocp.weight_monetary
    lin[sl("qrad")] = wm * prices.c_gas_eur_per_kwh * ts / plant.eta_boiler
    lin[sl("pchp")] = wm * prices.c_gas_eur_per_kwh * ts / plant.eta_chp_el
    lin[sl("imp")] = wm * prices.c_buy_eur_per_kwh * ts
    lin[sl("exp")] = -wm * prices.c_sell_eur_per_kwh * ts
    lin[offs["peak"]] = wm * prices.c_peak_eur_per_kw
    ws = np.tile(b.server_weights, N) * ocp.weight_server
    lin[sl("slo")] = ws
    lin[sl("shi")] = ws
    quad = np.zeros(nz)   # ½ zᵀ diag(2·q) z on the building-zone temperatures
    target = np.zeros(nz)
    for t in range(N):
        for i in b.building_idx:
            quad[idx("theta", t, i, n)] = ocp.weight_comfort * b.comfort_weights[i]
            target[idx("theta", t, i, n)] = ocp.theta_set_degc
    # the uniqueness term: λ·Σ (P / 100 kW)² over every power decision
    for key in ("qh", "qc", "pbat", "pchp", "qrad", "qdump", "imp", "exp"):
        quad[sl(key)] = ocp.input_regularization / 100.0**2

    def f(z: np.ndarray) -> float:
        return float(np.sum(quad * (z - target) ** 2) + lin @ z)

    def grad(z: np.ndarray) -> np.ndarray:
        return 2 * quad * (z - target) + lin

    z0 = np.zeros(nz)
    for j, (lo_b, hi_b) in enumerate(bounds):
        z0[j] = np.clip(0.0, -1e9 if lo_b is None else lo_b, 1e9 if hi_b is None else hi_b)
    res = minimize(
        f, z0, jac=grad, method="SLSQP", bounds=bounds,
        constraints=[{"type": "eq", "fun": lambda z: a_eq @ z - b_eq, "jac": lambda z: a_eq},
                     {"type": "ineq", "fun": lambda z: a_in @ z - b_in, "jac": lambda z: a_in}],
        options={"ftol": 1e-13, "maxiter": 3000},
    )
    assert res.success, res.message
    assert np.max(np.abs(a_eq @ res.x - b_eq)) < 1e-6
    return float(res.fun)


def test_against_an_independent_scipy_dense_qp(building: Building) -> None:
    rng = np.random.default_rng(7)
    n_steps = 3   # SLSQP is dense and O(n³): ~100 variables keep it to seconds
    ocp = OcpProblem(building, horizon_steps=n_steps)
    inp = realistic_inputs(building, n_steps, rng)
    res = ocp.solve(inp, "CLARABEL")
    assert res.ok
    ref = _dense_qp_reference(building, inp, n_steps)
    assert res.objective == pytest.approx(ref, rel=1e-6)
    assert res.cost_terms["objective"] == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_solvers_agree_on_the_objective(building: Building, full_ocp: OcpProblem,
                                        seed: int) -> None:
    """The interior-point solvers (HiGHS too: slow, but it must agree) to 1e-4 relative; OSQP
    only to 2e-3, which is why it is not the default."""
    inp = realistic_inputs(building, full_ocp.N, np.random.default_rng(seed))
    objectives = {}
    for solver in available_solvers():
        if solver == "HIGHS" and seed != 1:
            continue   # ~1 s per solve: one case is enough
        res = full_ocp.solve(inp, solver)
        assert res.ok, (solver, res.status, res.error)
        objectives[solver] = res.objective
        assert plan_residuals_kw(building, res.plan, inp)["balance_kw"] < BALANCE_TOL_KW
    ref = objectives["CLARABEL"]
    for solver, obj in objectives.items():
        tol = OSQP_REL_AGREEMENT if solver == "OSQP" else REL_AGREEMENT
        assert obj == pytest.approx(ref, rel=tol), solver


def test_cost_terms_add_up_and_match_the_solver_objective(building: Building,
                                                          full_ocp: OcpProblem) -> None:
    inp = realistic_inputs(building, full_ocp.N, np.random.default_rng(11))
    res = full_ocp.solve(inp, "PIQP")
    terms = res.cost_terms
    assert terms["objective"] == pytest.approx(res.objective, rel=1e-7)
    mon = (terms["gas_boiler_eur"] + terms["gas_chp_eur"] + terms["import_eur"]
           - terms["export_credit_eur"] + terms["peak_eur"])
    assert terms["monetary_eur"] == pytest.approx(mon)
    assert terms["peak_eur"] == pytest.approx(
        building.prices.c_peak_eur_per_kw * max(res.plan.p_import_kw.max() - inp.month_peak_kw, 0),
        abs=1e-6)
    # import and export are never both used in a step (c_sell < c_buy)
    assert np.all(np.minimum(res.plan.p_import_kw, res.plan.p_export_kw) < 1e-5)


def test_the_peak_parameter_changes_the_plan(building: Building, full_ocp: OcpProblem) -> None:
    """A high running peak makes extra import free of peak cost; a zero peak charges all of it."""
    base = realistic_inputs(building, full_ocp.N, np.random.default_rng(5))
    low = full_ocp.solve(OcpInputs(**{**base.__dict__, "month_peak_kw": 0.0}), "PIQP")
    high = full_ocp.solve(OcpInputs(**{**base.__dict__, "month_peak_kw": 5000.0}), "PIQP")
    assert high.cost_terms["peak_eur"] == pytest.approx(0.0, abs=1e-6)
    assert low.plan.p_import_kw.max() <= high.plan.p_import_kw.max() + 1e-6
    assert low.objective >= high.objective - 1e-9


def test_dpp_and_parameters_only(full_ocp: OcpProblem) -> None:
    assert full_ocp.problem.is_dpp()
    assert full_ocp.problem.is_qp()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1))
def test_balance_and_couplings_hold_in_every_plan(building: Building, full_ocp: OcpProblem,
                                                  seed: int) -> None:
    inp = realistic_inputs(building, full_ocp.N, np.random.default_rng(seed))
    res = full_ocp.solve(inp, "PIQP")
    assert res.ok
    r = plan_residuals_kw(building, res.plan, inp)
    assert r["balance_kw"] < BALANCE_TOL_KW
    assert r["heat_kw"] < BALANCE_TOL_KW
    assert r["battery_kwh"] < BALANCE_TOL_KW
    p = res.plan
    plant = building.plant
    assert np.all(p.e_bat_kwh >= plant.e_bat_min_kwh - 1e-6)
    assert np.all(p.e_bat_kwh <= plant.e_bat_max_kwh + 1e-6)
    assert np.all(p.p_chp_kw <= plant.p_chp_max_kw + 1e-6)
    assert np.all(p.q_chp_kw >= -1e-6) and np.all(p.q_rad_kw >= -1e-6)
    assert np.all(p.q_heat_kw <= building.vector("q_heat_max_kw")[building.building_idx] + 1e-6)
    assert np.all(p.q_cool_kw >= -building.vector("q_cool_max_kw") - 1e-6)


def test_direct_piqp_path_equals_cvxpy_path(building: Building) -> None:
    """The cvxpy-free PIQP loop solves the very same problem: same objective and plan."""
    direct = OcpProblem(building, horizon_steps=12)
    via_cvxpy = OcpProblem(building, horizon_steps=12, direct_piqp=False)
    rng = np.random.default_rng(3)
    for _ in range(3):
        inp = realistic_inputs(building, 12, rng)
        a, b = direct.solve(inp, "PIQP"), via_cvxpy.solve(inp, "PIQP")
        assert a.ok and b.ok
        assert a.objective == pytest.approx(b.objective, rel=1e-9)
        np.testing.assert_allclose(a.plan.q_heat_kw, b.plan.q_heat_kw, atol=1e-5)
    assert direct.direct is not None and direct.direct.map_source == "cvxpy tensors"


def test_direct_piqp_maps_by_probing_match_the_tensors(building: Building) -> None:
    """The version-proof fallback (probing cvxpy at unit parameters) finds the same maps."""
    ocp = OcpProblem(building, horizon_steps=3)
    ocp.solve(realistic_inputs(building, 3, np.random.default_rng(0)), "PIQP")
    direct = ocp.direct
    assert direct is not None
    base = direct._data([np.zeros(p.shape) for p in direct.params])
    vec0, maps = direct._maps_by_probing(base)
    for key in ("q", "b", "G"):
        np.testing.assert_allclose(vec0[key], direct.vec0[key], atol=1e-12)
        np.testing.assert_allclose(maps[key].toarray(), direct.maps[key].toarray(), atol=1e-12)


def _summer_inputs(building: Building, n_steps: int) -> OcpInputs:
    """A hot afternoon with every zone 2 K above its set-point and import dear enough that the
    CHP pays for its electricity alone (c_buy 0.40 > c_gas/η_chp,el = 0.24 €/kWh)."""
    prices = building.prices.model_copy(update={"c_buy_eur_per_kwh": 0.40})
    return OcpInputs(
        theta_degc=np.full(building.n_zones, 24.0), e_bat_kwh=50.0,
        theta_air_degc=np.full(n_steps, 30.0), p_dem_kw=np.full(n_steps, -300.0),
        p_pv_kw=np.zeros(n_steps), eps_tilde_k=np.full((n_steps, building.n_zones), 0.05),
        prices=prices)


def _heated_while_cooled_kw(plan: object) -> float:
    qh = plan.q_heat_kw  # type: ignore[attr-defined]
    qc = plan.q_cool_kw[:, : qh.shape[1]]  # type: ignore[attr-defined]
    return float(np.max(np.minimum(qh, -qc)))


def test_chp_heat_is_rejected_not_cooled_away(building: Building) -> None:
    """Issue 17 item 1: with the emergency cooler the CHP runs for its electricity, its heat is
    dumped and no zone is heated and cooled in the same step; without it (Q_dump ≤ 0, the
    published model) the same problem heats the zones with CHP heat and cools it away."""
    n_steps = 6
    inp = _summer_inputs(building, n_steps)
    res = OcpProblem(building, horizon_steps=n_steps).solve(inp, "CLARABEL")
    assert res.ok
    plant = building.plant
    assert np.all(res.plan.p_chp_kw > 0.9 * plant.p_chp_max_kw)
    assert _heated_while_cooled_kw(res.plan) < 1e-3
    np.testing.assert_allclose(res.plan.q_dump_kw, res.plan.p_chp_kw / plant.c_cur, rtol=1e-6)
    assert plan_residuals_kw(building, res.plan, inp)["heat_kw"] < BALANCE_TOL_KW

    no_dump = building.model_copy(update={"plant": plant.model_copy(update={"q_dump_max_kw": 0})})
    old = OcpProblem(no_dump, horizon_steps=n_steps).solve(inp, "CLARABEL")
    assert old.ok
    assert float(old.plan.p_chp_kw.max()) > 10.0
    assert _heated_while_cooled_kw(old.plan) > 10.0   # the heat has nowhere else to go
    assert np.all(old.plan.q_dump_kw == 0.0)
