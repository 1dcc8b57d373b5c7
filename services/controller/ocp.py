"""Solving the optimal control problem of DESIGN §2.3: the solvers, their options, one
problem per building (a formulation per solver used), the result with its cost terms.

Pure core: numpy, cvxpy and :mod:`services.controller.formulation`; no web imports. PIQP runs
on the formulation's problem data without cvxpy in the loop (:mod:`services.controller.direct`).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np

from services.controller.direct import DirectPiqp
from services.controller.formulation import (
    ENERGY_SCALE_KWH,
    POWER_SCALE_KW,
    Formulation,
    OcpInputs,
    OcpPlan,
    Solution,
    consistent_plan,
)
from shared.building import Building
from shared.model import DiscreteModel, discrete_model, q_other_kw
from shared.plant import (
    battery_energy_next_kwh,
    boiler_gas_kwh,
    chp_gas_kwh,
    comfort_k2,
    export_credit_eur,
    gas_cost_eur,
    grid_balance_kw,
    heat_supply_kw,
    import_cost_eur,
    peak_cost_eur,
    server_k,
)

__all__ = ["ENERGY_SCALE_KWH", "POWER_SCALE_KW", "OcpInputs", "OcpPlan", "OcpProblem",
           "OcpResult", "consistent_plan", "cost_terms", "plan_residuals_kw"]


# Tolerances: PIQP, Clarabel and HiGHS agree on the objective to ~1e-9 relative on the
# receding-horizon sequences of benchmarks/bench_ocp.py and in the tests. OSQP (first order)
# reaches only ~1e-4..3e-4 even with polishing and needs thousands of iterations (~1 s) on this
# problem, so it is not a candidate for the default; HiGHS's QP solver is exact but ~0.5-3 s.
SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "PIQP": {"compute_timings": True, "eps_abs": 1e-7, "eps_rel": 1e-8,
             "eps_duality_gap_abs": 1e-7, "eps_duality_gap_rel": 1e-8, "max_iter": 250},
    "CLARABEL": {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8, "max_iter": 200},
    "OSQP": {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 20_000, "polishing": True},
    "HIGHS": {},
    "GUROBI": {"BarConvTol": 1e-10, "OutputFlag": 0},
}
"""Solver name → cvxpy solve() keyword options."""

SOLVER_TIME_LIMIT_OPTION: dict[str, str] = {
    "CLARABEL": "time_limit", "OSQP": "time_limit", "HIGHS": "time_limit", "GUROBI": "TimeLimit",
}
"""The option through which a solver takes a wall-time limit [s] (PIQP has none: max_iter)."""

DEFAULT_SOLVER = "PIQP"
"""Chosen by measurement (benchmarks/bench_ocp.py): the fastest that stayed robust."""

OK_STATUSES = frozenset({cp.OPTIMAL, cp.OPTIMAL_INACCURATE})


@functools.cache
def available_solvers() -> list[str]:
    """The OCP solvers cvxpy can call here (Gurobi only if a licence allows this problem size)."""
    installed = set(cp.installed_solvers())
    out = [s for s in ("PIQP", "CLARABEL", "OSQP", "HIGHS") if s in installed]
    if "GUROBI" in installed and gurobi_licensed():
        out.append("GUROBI")
    return list(out)


def gurobi_licensed() -> bool:
    """True if Gurobi can solve a model larger than the size-limited bundled licence allows."""
    try:
        import gurobipy as gp

        with gp.Env(params={"OutputFlag": 0}) as env, gp.Model(env=env) as m:
            m.addMVar(2001, lb=0.0)
            m.optimize()
        return True
    except Exception:  # any licence or import failure means "not usable"
        return False

@dataclass
class OcpResult:
    status: str
    ok: bool
    solver: str
    plan: OcpPlan | None
    objective: float | None
    cost_terms: dict[str, float] = field(default_factory=dict)
    iterations: int | None = None
    solve_time_s: float | None = None     # the solver's own time
    overhead_time_s: float | None = None  # cvxpy: parameters → data, interface, unpacking
    wall_time_s: float = 0.0
    error: str | None = None
    solver_objective: float | None = None  # J as the solver reported it
    consistency_change: float | None = None  # largest repair by consistent_plan [kW or K]

class OcpProblem:
    """The §2.3 OCP for one building, as DPP cvxpy problems built once (one per solver used).

    ``horizon_steps`` overrides the building's N (tests use short horizons). ``direct_piqp``:
    PIQP runs on the same problem data without cvxpy in the per-solve loop
    (:mod:`services.controller.direct`); False sends it through ``cvxpy.Problem.solve``.
    """

    def __init__(self, building: Building, horizon_steps: int | None = None, *,
                 direct_piqp: bool = True, model_building: Building | None = None) -> None:
        t0 = time.perf_counter()
        self.direct_piqp = direct_piqp
        self.building = building
        # The dynamics may come from another description (an identified one, issue 17): the
        # plant, prices, limits and the comfort weights of J stay the building's.
        mb = building if model_building is None else model_building
        self.model: DiscreteModel = discrete_model(mb)
        self.N = int(horizon_steps or building.ocp.horizon_steps)
        self.q_other_kw = q_other_kw(mb, mb.ocp.theta_ground_mean_degc)
        self._forms: dict[str, Formulation] = {}
        self.direct: DirectPiqp | None = None   # PIQP on the default formulation's data
        self._current = DEFAULT_SOLVER
        self.formulation(DEFAULT_SOLVER)
        self.build_time_s = time.perf_counter() - t0

    def formulation(self, solver: str) -> Formulation:
        form = self._forms.get(solver)
        if form is None:
            form = Formulation(self.building, self.model, self.N, self.q_other_kw)
            self._forms[solver] = form
        self._current = solver
        return form

    @property
    def problem(self) -> cp.Problem:
        """The cvxpy problem of the solver used last (the default's before any solve)."""
        return self._forms[self._current].problem

    def set_parameters(self, inputs: OcpInputs) -> None:
        """Write one cycle's values into the current formulation's parameters."""
        self._forms[self._current].set_parameters(inputs)

    def solve(
        self,
        inputs: OcpInputs,
        solver: str = DEFAULT_SOLVER,
        *,
        time_limit_s: float | None = None,
        warm_start: bool = False,
    ) -> OcpResult:
        """Solve for one cycle. Never raises on solver trouble: ``ok`` is False instead."""
        solver = solver.upper()
        form = self.formulation(solver)
        if solver == "PIQP" and self.direct_piqp:
            return self._solve_direct(form, inputs)
        form.set_parameters(inputs)
        opts = dict(SOLVER_OPTIONS.get(solver, {}))
        if time_limit_s is not None and solver in SOLVER_TIME_LIMIT_OPTION:
            opts[SOLVER_TIME_LIMIT_OPTION[solver]] = float(time_limit_s)
        t0 = time.perf_counter()
        try:
            form.problem.solve(solver=solver, warm_start=warm_start, **opts)
        except (cp.error.SolverError, ValueError, ArithmeticError) as exc:
            return OcpResult(status="solver_error", ok=False, solver=solver, plan=None,
                             objective=None, wall_time_s=time.perf_counter() - t0,
                             error=f"{type(exc).__name__}: {exc}")
        wall = time.perf_counter() - t0
        stats = form.problem.solver_stats
        solve_time = stats.solve_time if stats is not None else None
        iters = stats.num_iters if stats is not None else None
        status = str(form.problem.status)
        ok = status in OK_STATUSES and form.v_dev_b.value is not None
        result = OcpResult(
            status=status, ok=ok, solver=solver, plan=None, objective=None,
            iterations=None if iters is None else int(iters),
            solve_time_s=None if solve_time is None else float(solve_time),
            overhead_time_s=None if solve_time is None else max(wall - float(solve_time), 0.0),
            wall_time_s=wall,
        )
        return self._finish(form, inputs, result, None)

    def _solve_direct(self, form: Formulation, inputs: OcpInputs) -> OcpResult:
        """PIQP without cvxpy in the loop (services.controller.direct); same problem data."""
        values = form.parameter_values(inputs)
        t0 = time.perf_counter()
        if self.direct is None:
            self.direct = DirectPiqp(form, dict(SOLVER_OPTIONS["PIQP"]))
            t0 = time.perf_counter()
        try:
            status, iters, solve_time, _, solution = self.direct.solve(values)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            return OcpResult(status="solver_error", ok=False, solver="PIQP", plan=None,
                             objective=None, wall_time_s=time.perf_counter() - t0,
                             error=f"{type(exc).__name__}: {exc}")
        wall = time.perf_counter() - t0
        result = OcpResult(status=status, ok=status in OK_STATUSES, solver="PIQP", plan=None,
                           objective=None, iterations=iters, solve_time_s=solve_time,
                           overhead_time_s=max(wall - solve_time, 0.0), wall_time_s=wall)
        return self._finish(form, inputs, result, solution)

    def _finish(self, form: Formulation, inputs: OcpInputs, result: OcpResult,
                solution: Solution | None) -> OcpResult:
        if result.ok:
            result.plan, result.consistency_change = form.plan(inputs, solution)
            result.cost_terms = cost_terms(self.building, result.plan, inputs, self.N)
            if solution is None:
                result.solver_objective = float(form.problem.value)
            result.objective = result.cost_terms["objective"]
        return result

def cost_terms(building: Building, plan: OcpPlan, inputs: OcpInputs, horizon: int) -> dict[str, float]:
    """Every term of J (DESIGN §2.3) from a plan, in € (monetary), K² (comfort), K (server).

    Keys ending in ``_weighted`` are the contributions to J_opt; they sum to ``objective``
    (``regularization_weighted`` is the uniqueness term, not part of DESIGN's J). The
    monetary terms are weighted with ``inputs.weight_monetary`` where given (a comfort-only
    run: 0); their € values always use the real prices.
    """
    ocp, plant = building.ocp, building.plant
    prices = inputs.prices or building.prices
    w_mon = ocp.weight_monetary if inputs.weight_monetary is None else inputs.weight_monetary
    ts_h = ocp.ts_h
    bi, si = building.building_idx, building.server_idx
    theta = plan.theta_degc[1:]
    comfort = float(comfort_k2(building.comfort_weights, theta[:, bi] - ocp.theta_set_degc))
    lo, hi = ocp.server_band_degc
    server = float(server_k(building.server_weights, np.maximum(lo - theta[:, si], 0.0),
                            np.maximum(theta[:, si] - hi, 0.0)))

    def kwh(power_kw: np.ndarray) -> float:
        return ts_h * float(np.sum(power_kw))

    gas_boiler = float(gas_cost_eur(prices, boiler_gas_kwh(plant, kwh(plan.q_rad_kw))))
    gas_chp = float(gas_cost_eur(prices, chp_gas_kwh(plant, kwh(plan.p_chp_kw))))
    imp = float(import_cost_eur(prices, kwh(plan.p_import_kw)))
    exp = float(export_credit_eur(prices, kwh(plan.p_export_kw)))
    peak_excess = max(float(np.max(plan.p_import_kw)) - max(inputs.month_peak_kw, 0.0), 0.0)
    peak = float(peak_cost_eur(prices, peak_excess))
    monetary = gas_boiler + gas_chp + imp - exp + peak
    reg = float(sum(np.sum((np.asarray(x) / POWER_SCALE_KW) ** 2) for x in (
        plan.q_heat_kw, plan.q_cool_kw, plan.p_bat_kw, plan.p_chp_kw, plan.q_rad_kw,
        plan.q_dump_kw, plan.p_import_kw, plan.p_export_kw)))
    terms = {
        "comfort_k2": comfort,
        "server_k": server,
        "gas_boiler_eur": gas_boiler,
        "gas_chp_eur": gas_chp,
        "import_eur": imp,
        "export_credit_eur": exp,
        "peak_eur": peak,
        "peak_excess_kw": peak_excess,
        "monetary_eur": monetary,
        "comfort_weighted": ocp.weight_comfort * comfort,
        "server_weighted": ocp.weight_server * server,
        "monetary_weighted": w_mon * monetary,
        "gas_boiler_weighted": w_mon * gas_boiler,
        "gas_chp_weighted": w_mon * gas_chp,
        "import_weighted": w_mon * imp,
        "export_credit_weighted": w_mon * exp,
        "peak_weighted": w_mon * peak,
        "regularization": reg,
        "regularization_weighted": ocp.input_regularization * reg,
    }
    terms["objective"] = (terms["comfort_weighted"] + terms["server_weighted"]
                          + terms["monetary_weighted"] + terms["regularization_weighted"])
    return terms


def plan_residuals_kw(building: Building, plan: OcpPlan, inputs: OcpInputs) -> dict[str, float]:
    """Largest violation of the balance and couplings in a plan [kW] (and battery [kWh])."""
    plant = building.plant
    balance = grid_balance_kw(plant, plan.p_grid_kw, plan.p_bat_kw, plan.p_chp_kw,
                              plan.q_cool_kw.sum(axis=1), np.asarray(inputs.p_dem_kw),
                              np.asarray(inputs.p_pv_kw))
    heat = plan.q_heat_kw.sum(axis=1) - heat_supply_kw(plant, plan.q_rad_kw, plan.p_chp_kw,
                                                        plan.q_dump_kw)
    battery = plan.e_bat_kwh[1:] - battery_energy_next_kwh(plan.e_bat_kwh[:-1], plan.p_bat_kw,
                                                           building.ocp.ts_h)
    return {"balance_kw": float(np.max(np.abs(balance))), "heat_kw": float(np.max(np.abs(heat))),
            "battery_kwh": float(np.max(np.abs(battery)))}
