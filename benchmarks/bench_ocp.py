"""OCP benchmark (DESIGN §10): build time and warm solve times per solver, as JSON.

A closed-loop receding-horizon run: a "true" building (the gray-box model plus a slowly
varying unmodelled heat, i.e. a residual) under a synthetic sinusoidal weather, load and PV
year-slice with noise, controlled by the default solver's first moves; at every step every
benchmarked solver solves the same parameters, so their objectives can be compared. ε̃ is a
noisy estimate of the true residual; the month's peak is carried along as the controller does.

Run on one core:  taskset -c 0 python benchmarks/bench_ocp.py --steps 500 > bench.json

``wall_*`` is the elapsed time of the solve (parameters → solver → solution), ``cpu_*`` the
thread CPU time of the whole ``OcpProblem.solve`` call (incl. building the plan and cost
terms): on a shared machine wall times include waiting for the core, CPU times do not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")       # one-core numbers (set before numpy loads)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np

from services.controller.ocp import (
    DEFAULT_SOLVER,
    OcpInputs,
    OcpProblem,
    available_solvers,
    plan_residuals_kw,
)
from shared.building import load_building
from shared.model import (
    discrete_model,
    predict_one_step,
    q_other_kw,
    stack_disturbances,
    stack_inputs,
)

STEPS_PER_DAY = 48


def boundary(step: np.ndarray, rng_noise: np.ndarray) -> tuple[np.ndarray, ...]:
    """Synthetic θ_air [°C], P_dem [kW] (≤ 0), P_pv [kW] (≥ 0) and a true residual heat [kW]."""
    day = 2 * np.pi * (step % STEPS_PER_DAY) / STEPS_PER_DAY
    season = 2 * np.pi * step / (365 * STEPS_PER_DAY)
    theta_air = 9.0 - 9.0 * np.cos(season) + 5.0 * np.sin(day - np.pi / 2) + rng_noise[0]
    office = np.clip(np.sin(day - np.pi / 2 + 0.3), 0, None)
    p_dem = -(200.0 + 120.0 * office + np.abs(rng_noise[1]))
    sun = np.clip(np.sin(day - np.pi / 2), 0, None)
    p_pv = 600.0 * sun * (0.6 + 0.4 * np.cos(season + np.pi)) * (0.7 + 0.3 * np.abs(
        np.cos(rng_noise[2])))
    return theta_air, p_dem, p_pv, office


def run(steps: int, solvers: list[str], every: dict[str, int], seed: int) -> dict:
    b = load_building()
    t0 = time.perf_counter()
    ocp = OcpProblem(b)
    build_s = time.perf_counter() - t0
    via_cvxpy = OcpProblem(b, direct_piqp=False)   # "PIQP_CVXPY": PIQP through Problem.solve
    N, n = ocp.N, b.n_zones
    model = discrete_model(b)
    q_other = q_other_kw(b, b.ocp.theta_ground_mean_degc)
    rng = np.random.default_rng(seed)
    start = 20 * STEPS_PER_DAY   # late January: heating season
    total = steps + N + 2
    noise = rng.normal(0, 1, (3, total)) * np.array([[0.5], [15.0], [1.0]])
    k_all = start + np.arange(total)
    theta_air, p_dem, p_pv, office = boundary(k_all, noise)
    # unmodelled heat per zone [kW]: occupancy-shaped gains, converted to a step residual [K]
    gains_kw = np.outer(office, 0.05 * b.vector("floor_m2") / 10.0)
    eps_true = gains_kw * b.ocp.ts_h / b.vector("c_th_kwh_per_k")

    theta = np.array(b.initial_state.theta_degc, float)
    e_bat = float(b.initial_state.e_bat_kwh)
    month_peak = 0.0
    per: dict[str, dict[str, list[float]]] = {
        s: {"wall": [], "cpu": [], "solve": [], "overhead": [], "iters": [], "obj": [],
            "balance": []}
        for s in solvers}
    failures: dict[str, list[str]] = {s: [] for s in solvers}
    rel_dev: dict[str, list[float]] = {s: [] for s in solvers}
    param_s: list[float] = []
    first_solve_s: dict[str, float] = {}
    for j in range(steps):
        sl = slice(j, j + N)
        eps_hat = eps_true[sl] + rng.normal(0, 0.01, (N, n))
        inp = OcpInputs(theta_degc=theta, e_bat_kwh=e_bat, theta_air_degc=theta_air[sl],
                        p_dem_kw=p_dem[sl], p_pv_kw=p_pv[sl], eps_tilde_k=eps_hat,
                        month_peak_kw=month_peak)
        results = {}
        for s in solvers:
            if j % every.get(s, 1):
                continue
            prob, name = (via_cvxpy, "PIQP") if s == "PIQP_CVXPY" else (ocp, s)
            if s not in first_solve_s:   # the first call compiles; time the warm ones
                first_solve_s[s] = prob.solve(inp, name).wall_time_s
            c0 = time.thread_time()
            res = prob.solve(inp, name)
            cpu_s = time.thread_time() - c0
            results[s] = res
            if not res.ok:
                failures[s].append(f"step {j}: {res.status} {res.error or ''}")
                continue
            d = per[s]
            d["wall"].append(res.wall_time_s)
            d["cpu"].append(cpu_s)
            d["solve"].append(res.solve_time_s or np.nan)
            d["overhead"].append(res.overhead_time_s or np.nan)
            d["iters"].append(res.iterations or 0)
            d["obj"].append(res.objective)
            d["balance"].append(plan_residuals_kw(b, res.plan, inp)["balance_kw"])
        if j % 10 == 0:   # cvxpy's parameter → problem-data step on its own
            via_cvxpy.set_parameters(inp)
            t1 = time.perf_counter()
            via_cvxpy.problem.get_problem_data(DEFAULT_SOLVER)
            param_s.append(time.perf_counter() - t1)
        ref = results.get("CLARABEL")
        for s, res in results.items():
            if ref is not None and res.ok and ref.ok:
                rel_dev[s].append(abs(res.objective - ref.objective) / max(abs(ref.objective),
                                                                            1e-9))
        # apply the default solver's first move to the true building
        plan = results[DEFAULT_SOLVER].plan
        u = stack_inputs(plan.q_heat_kw[0], plan.q_cool_kw[0])
        d = stack_disturbances(theta_air[j], q_other)
        theta = predict_one_step(model, theta, u, d, eps_true[j])
        e_bat = float(np.clip(e_bat + plan.p_bat_kw[0] * b.ocp.ts_h, b.plant.e_bat_min_kwh,
                              b.plant.e_bat_max_kwh))
        month_peak = max(month_peak, float(plan.p_import_kw[0]))

    def q(v: list[float], p: float) -> float | None:
        arr = np.asarray(v, float)
        arr = arr[np.isfinite(arr)]
        return None if arr.size == 0 else float(np.percentile(arr, p)) * 1e3

    table = {}
    for s in solvers:
        d = per[s]
        table[s] = {
            "solves": len(d["wall"]),
            "failures": len(failures[s]),
            "first_solve_ms": first_solve_s.get(s, np.nan) * 1e3,
            "wall_median_ms": q(d["wall"], 50), "wall_p95_ms": q(d["wall"], 95),
            "cpu_median_ms": q(d["cpu"], 50), "cpu_p95_ms": q(d["cpu"], 95),
            "solver_median_ms": q(d["solve"], 50), "solver_p95_ms": q(d["solve"], 95),
            "cvxpy_overhead_median_ms": q(d["overhead"], 50),
            "iterations_median": float(np.median(d["iters"])) if d["iters"] else None,
            "rel_objective_dev_vs_clarabel_max": float(np.max(rel_dev[s])) if rel_dev[s] else None,
            "rel_objective_dev_vs_clarabel_p95": (float(np.percentile(rel_dev[s], 95))
                                                  if rel_dev[s] else None),
            "max_balance_error_kw": float(np.max(d["balance"])) if d["balance"] else None,
            "failure_examples": failures[s][:3],
        }
    return {
        "benchmark": "ocp_receding_horizon",
        "steps": steps,
        "horizon_steps": N,
        "n_variables": ocp.problem.size_metrics.num_scalar_variables,
        "n_eq_constraints": ocp.problem.size_metrics.num_scalar_eq_constr,
        "n_ineq_constraints": ocp.problem.size_metrics.num_scalar_leq_constr,
        "build_time_ms": build_s * 1e3,
        "piqp_direct_setup_ms": ocp.direct.setup_time_s * 1e3,
        "piqp_direct_map_source": ocp.direct.map_source,
        "cvxpy_get_problem_data_median_ms": q(param_s, 50),
        "default_solver": DEFAULT_SOLVER,
        "solve_every_kth_step": every,
        "load_average_1_5_15": list(os.getloadavg()),
        "target": {"wall_median_ms": 15, "wall_p95_ms": 30, "rel_agreement": 1e-4},
        "solvers": table,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--solvers", default="PIQP,PIQP_CVXPY,CLARABEL,OSQP,HIGHS",
                    help="PIQP is the cvxpy-free fast path; PIQP_CVXPY the same through cvxpy")
    ap.add_argument("--every", default="HIGHS=50,OSQP=25",
                    help="slow solvers solve only every k-th step (HiGHS, OSQP take ~1 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="also write the JSON to this file")
    args = ap.parse_args()
    wanted = [s.strip().upper() for s in args.solvers.split(",") if s.strip()]
    have = [*available_solvers(), "PIQP_CVXPY"]
    solvers = [s for s in wanted if s in have]
    if DEFAULT_SOLVER not in solvers:
        solvers.insert(0, DEFAULT_SOLVER)
    # solvers print banners on the C-level stdout (HiGHS): send fd 1 to stderr while running
    sys.stdout.flush()
    real_stdout = os.dup(1)
    os.dup2(2, 1)
    try:
        every = {k.strip().upper(): int(v) for k, v in
                 (item.split("=") for item in args.every.split(",") if item.strip())}
        out = run(args.steps, solvers, every, args.seed)
    finally:
        sys.stdout.flush()
        os.dup2(real_stdout, 1)
        os.close(real_stdout)
    out["skipped_solvers"] = [s for s in wanted if s not in have]
    text = json.dumps(out, indent=2)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
