"""Between the API schemas and the OCP core: validation against the building, result building,
and the rule-based fallback move. No web imports.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from services.controller.formulation import monetary_scale
from services.controller.ocp import (
    DEFAULT_SOLVER,
    SOLVER_OPTIONS,
    OcpInputs,
    OcpPlan,
    OcpProblem,
    OcpResult,
    available_solvers,
    plan_residuals_kw,
)
from shared.building import Building, Prices
from shared.errors import InvalidInput
from shared.plant import grid_power_kw
from shared.schemas.controller import (
    Move,
    Plan,
    PriceOverride,
    SolveDiagnostics,
    SolveRequest,
    SolveResult,
)

E_BAT_TOLERANCE_KWH = 1e-6
"""Slack on the battery limits when checking a measured E(k) (rounding in transport)."""
MAX_CACHED_HORIZONS = 4


def merge_prices(building: Building, override: PriceOverride | None) -> Prices:
    """The building's prices with the fields an override gives replaced (422 if not convex)."""
    if override is None:
        return building.prices
    merged = building.prices.model_dump() | override.model_dump(exclude_none=True)
    try:
        return Prices.model_validate(merged)
    except ValueError as exc:
        raise InvalidInput(f"prices: {exc}") from exc


def check_solver(name: str | None, default: str) -> str:
    solver = (name or default).upper()
    if solver not in SOLVER_OPTIONS:
        raise InvalidInput(f"unknown solver {solver!r}; known: {sorted(SOLVER_OPTIONS)}")
    if solver not in available_solvers():
        raise InvalidInput(f"solver {solver!r} is not available here: {available_solvers()}")
    return solver


def check_battery(building: Building, e_bat_kwh: float) -> None:
    p = building.plant
    if not p.e_bat_min_kwh - E_BAT_TOLERANCE_KWH <= e_bat_kwh <= p.e_bat_max_kwh + E_BAT_TOLERANCE_KWH:
        raise InvalidInput(
            f"e_bat_kwh={e_bat_kwh} lies outside the battery limits "
            f"[{p.e_bat_min_kwh}, {p.e_bat_max_kwh}] kWh")


def inputs_from_request(building: Building, req: SolveRequest) -> OcpInputs:
    """Turn a SolveRequest into OCP inputs, 422 where it does not fit this building."""
    n = building.n_zones
    if len(req.theta_degc) != n:
        raise InvalidInput(f"theta_degc needs {n} values (one per zone), got {len(req.theta_degc)}")
    check_battery(building, req.e_bat_kwh)
    e_clipped = float(np.clip(req.e_bat_kwh, building.plant.e_bat_min_kwh,
                              building.plant.e_bat_max_kwh))
    return OcpInputs(
        theta_degc=np.array(req.theta_degc, float),
        e_bat_kwh=e_clipped,
        theta_air_degc=np.array(req.theta_air_degc, float),
        p_dem_kw=np.array(req.p_dem_kw, float),
        p_pv_kw=np.array(req.p_pv_kw, float),
        eps_tilde_k=None if req.eps_tilde_k is None else np.array(req.eps_tilde_k, float),
        month_peak_kw=req.month_peak_kw,
        prices=merge_prices(building, req.prices),
        weight_monetary=check_weight_monetary(building, req.weight_monetary),
    )


def check_weight_monetary(building: Building, weight: float | None) -> float | None:
    """A run's weight of J_mon, 422 if the building's problem cannot take it."""
    try:
        monetary_scale(building, weight)
    except ValueError as exc:
        raise InvalidInput(str(exc), field="weight_monetary") from exc
    return weight


class OcpPool:
    """One built OCP per horizon length for a building, used under a lock (cvxpy is stateful).

    ``model_building``: the description the OCP's dynamics (A, B, S, Q_other) come from, when
    it is not ``building`` (a run's identified model); everything else is ``building``'s.
    """

    def __init__(self, building: Building, *, model_building: Building | None = None) -> None:
        self.building = building
        self.model_building = model_building
        self._problems: OrderedDict[int, OcpProblem] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, horizon: int) -> OcpProblem:
        with self.lock:
            prob = self._problems.get(horizon)
            if prob is None:
                prob = OcpProblem(self.building, horizon_steps=horizon,
                                  model_building=self.model_building)
                self._problems[horizon] = prob
                while len(self._problems) > MAX_CACHED_HORIZONS:
                    self._problems.popitem(last=False)
            self._problems.move_to_end(horizon)
            return prob

    def warm(self, horizon: int, solver: str) -> OcpResult:
        """Build and compile the OCP for a horizon with one neutral solve (app start-up), so
        the first real cycle does not pay cvxpy's compilation."""
        b = self.building
        inputs = OcpInputs(
            theta_degc=np.array(b.initial_state.theta_degc, float),
            e_bat_kwh=b.initial_state.e_bat_kwh,
            theta_air_degc=np.full(horizon, b.ocp.theta_ground_mean_degc),
            p_dem_kw=np.full(horizon, -b.plant.mean_load_kw), p_pv_kw=np.zeros(horizon))
        return self.solve(inputs, solver, None)[0]

    def solve(self, inputs: OcpInputs, solver: str, time_limit_s: float | None) -> tuple[
            OcpResult, float]:
        """Solve; returns the result and the problem's build time [s]."""
        prob = self.get(len(inputs.theta_air_degc))
        with self.lock:
            return prob.solve(inputs, solver, time_limit_s=time_limit_s), prob.build_time_s


def plan_schema(plan: OcpPlan) -> Plan:
    return Plan(
        q_heat_kw=plan.q_heat_kw.tolist(), q_cool_kw=plan.q_cool_kw.tolist(),
        p_bat_kw=plan.p_bat_kw.tolist(), p_chp_kw=plan.p_chp_kw.tolist(),
        q_chp_kw=plan.q_chp_kw.tolist(), q_rad_kw=plan.q_rad_kw.tolist(),
        q_dump_kw=plan.q_dump_kw.tolist(),
        p_grid_kw=plan.p_grid_kw.tolist(), p_import_kw=plan.p_import_kw.tolist(),
        p_export_kw=plan.p_export_kw.tolist(), e_bat_kwh=plan.e_bat_kwh.tolist(),
        theta_degc=plan.theta_degc.tolist(),
    )


def plan_move(plan: OcpPlan, n: int = 0) -> Move:
    """Step n of a plan as a move."""
    return Move(
        q_heat_kw=plan.q_heat_kw[n].tolist(), q_cool_kw=plan.q_cool_kw[n].tolist(),
        p_bat_kw=float(plan.p_bat_kw[n]), p_chp_kw=float(plan.p_chp_kw[n]),
        q_rad_kw=float(plan.q_rad_kw[n]), p_grid_kw=float(plan.p_grid_kw[n]),
    )


def solve_result(building: Building, inputs: OcpInputs, result: OcpResult,
                 build_time_s: float) -> SolveResult:
    diag = SolveDiagnostics(
        solver=result.solver, status=result.status, ok=result.ok, iterations=result.iterations,
        solve_time_s=result.solve_time_s, overhead_time_s=result.overhead_time_s,
        wall_time_s=result.wall_time_s, build_time_s=build_time_s, error=result.error,
    )
    if not result.ok or result.plan is None:
        return SolveResult(ok=False, diagnostics=diag)
    res = plan_residuals_kw(building, result.plan, inputs)
    diag.max_balance_error_kw = res["balance_kw"]
    diag.max_coupling_error_kw = res["heat_kw"]
    return SolveResult(
        ok=True, objective=result.objective, cost_terms=result.cost_terms,
        plan=plan_schema(result.plan), first_move=plan_move(result.plan, 0),
        x_hat_next_degc=result.plan.theta_degc[1].tolist(), diagnostics=diag,
    )


def solve_request(pool: OcpPool, req: SolveRequest, *, default_solver: str = DEFAULT_SOLVER,
                  time_limit_s: float | None = None) -> SolveResult:
    """The pure ``POST /solve``: validate against the building, solve, report."""
    building = pool.building
    solver = check_solver(req.solver, default_solver)
    inputs = inputs_from_request(building, req)
    result, build_time = pool.solve(inputs, solver, time_limit_s)
    return solve_result(building, inputs, result, build_time)


# --- fallback (DESIGN §7: degrade, don't stop) ---------------------------------------------


def rule_based_move(building: Building, theta_degc: np.ndarray, p_dem_kw: float,
                    p_pv_kw: float) -> Move:
    """Proportional heating/cooling toward the set-point; battery and CHP idle.

    Each building zone gets the heat that would close its gap to θ_set within one step
    (C_i·Δθ/T_s) and server zones the cooling that keeps them at the band's top, clipped to the
    zone limits. The boilers supply all heat; the grid balances the rest.
    """
    ocp, plant = building.ocp, building.plant
    theta = np.asarray(theta_degc, float)
    c = building.vector("c_th_kwh_per_k")
    bi, si = building.building_idx, building.server_idx
    gain_kw_per_k = c / ocp.ts_h
    q_heat = np.clip(gain_kw_per_k[bi] * (ocp.theta_set_degc - theta[bi]), 0.0,
                     building.vector("q_heat_max_kw")[bi])
    q_cool = np.zeros(building.n_zones)
    cool_max = building.vector("q_cool_max_kw")
    over_b = theta[bi] - ocp.theta_set_degc
    q_cool[bi] = -np.clip(gain_kw_per_k[bi] * over_b, 0.0, cool_max[bi])
    hi = ocp.server_band_degc[1]
    server_heat = building.vector("server_mean_kw")[si]
    q_cool[si] = -np.clip(gain_kw_per_k[si] * (theta[si] - hi) + server_heat, 0.0, cool_max[si])
    q_rad = float(min(q_heat.sum(), plant.q_rad_max_kw))
    if q_rad < q_heat.sum():   # boilers saturate: scale the zone heat down to what they give
        q_heat *= q_rad / q_heat.sum()
    p_grid = float(grid_power_kw(plant, 0.0, 0.0, q_cool.sum(), p_dem_kw, p_pv_kw))
    return Move(q_heat_kw=q_heat.tolist(), q_cool_kw=q_cool.tolist(), p_bat_kw=0.0, p_chp_kw=0.0,
                q_rad_kw=q_rad, p_grid_kw=p_grid)


def rebalanced_move(building: Building, move: Move, e_bat_kwh: float, p_dem_kw: float,
                    p_pv_kw: float) -> Move:
    """A stored move made consistent with today's state: battery kept within its energy limits,
    the grid re-balanced for the current load and PV."""
    plant, ts_h = building.plant, building.ocp.ts_h
    p_bat = float(np.clip(move.p_bat_kw, (plant.e_bat_min_kwh - e_bat_kwh) / ts_h,
                          (plant.e_bat_max_kwh - e_bat_kwh) / ts_h))
    p_bat = float(np.clip(p_bat, -plant.p_bat_max_kw, plant.p_bat_max_kw))
    p_grid = float(grid_power_kw(plant, p_bat, move.p_chp_kw, sum(move.q_cool_kw), p_dem_kw,
                                 p_pv_kw))
    return move.model_copy(update={"p_bat_kw": p_bat, "p_grid_kw": p_grid})
