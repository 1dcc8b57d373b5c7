"""The OCP of DESIGN §2.3 as one DPP cvxpy problem: variables, constraints, costs, and the
map from a solution back to a plan in physical units.

Pure core: numpy, cvxpy, the gray-box model (:mod:`shared.model`) and the plant and cost
equations (:mod:`shared.plant`); no solver is called here. :mod:`services.controller.ocp`
solves it through cvxpy, :mod:`services.controller.direct` on its problem data.

Scaling (it matters more than the solver): the decision variables are zone temperatures as
deviations from the set-point [K], powers in units of ``POWER_SCALE_KW`` and battery energy in
units of ``ENERGY_SCALE_KWH``; every bound sits on a variable itself, so the solvers see box
constraints instead of general rows. The cost terms are reported in physical units (€, K²).

Per cycle only parameter values change (state, forecasts, ε̃, prices, the month's peak); the
problem's matrices do not, so cvxpy reuses its cached parameter → data map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from shared.building import Building, Prices
from shared.model import (
    DiscreteModel,
    predict_horizon,
    stack_disturbances,
    stack_inputs,
)
from shared.plant import (
    battery_energy_next_kwh,
    boiler_heat_kw,
    comfort_k2,
    dumped_heat_kw,
    energy_cost_eur,
    grid_balance_kw,
    grid_power_kw,
    heat_supply_kw,
    peak_cost_eur,
    server_k,
)

POWER_SCALE_KW = 100.0
"""One unit of a power variable [kW]."""
ENERGY_SCALE_KWH = 50.0
"""One unit of the battery-energy variable [kWh]."""

Solution = dict[int, np.ndarray]
"""A solution as variable id → value (cvxpy's variable ids)."""


@dataclass(frozen=True)
class OcpInputs:
    """One cycle's data for the OCP, physical units, horizon length N (DESIGN §2.3).

    ``eps_tilde_k`` is ε̃(n|k) for n = 0..N−1 [K]; ``prices`` None means the building's;
    ``weight_monetary`` None means the building's weight of J_mon (0: comfort only).
    """

    theta_degc: np.ndarray           # (n_zones,) x(k) [°C]
    e_bat_kwh: float                 # E(k) [kWh]
    theta_air_degc: np.ndarray       # (N,) [°C]
    p_dem_kw: np.ndarray             # (N,) ≤ 0 [kW]
    p_pv_kw: np.ndarray              # (N,) ≥ 0 [kW]
    eps_tilde_k: np.ndarray | None = None  # (N, n_zones) [K]
    month_peak_kw: float = 0.0       # highest import so far this calendar month [kW]
    prices: Prices | None = None
    weight_monetary: float | None = None


def monetary_scale(building: Building, weight_monetary: float | None) -> float:
    """A run's weight of J_mon relative to the building's, by which the price parameters are
    scaled: J_mon enters J as w_building · J_mon(prices · scale) = w_run · J_mon(prices), so one
    compiled (DPP) problem serves every weight; the building's own weight gives exactly 1."""
    if weight_monetary is None:
        return 1.0
    if not (math.isfinite(weight_monetary) and weight_monetary >= 0):
        raise ValueError(f"weight_monetary must be a finite number ≥ 0, got {weight_monetary}")
    w = building.ocp.weight_monetary
    if w == 0:
        if weight_monetary != 0:
            raise ValueError("the building's J_mon weight is 0: no other weight can be set")
        return 1.0
    return float(weight_monetary) / w


@dataclass
class OcpPlan:
    """The optimal plan over n = 0..N−1, states over n = 0..N (physical units)."""

    q_heat_kw: np.ndarray    # (N, n_building)
    q_cool_kw: np.ndarray    # (N, n_zones)
    p_bat_kw: np.ndarray     # (N,)
    p_chp_kw: np.ndarray     # (N,)
    q_rad_kw: np.ndarray     # (N,)
    q_dump_kw: np.ndarray    # (N,) CHP heat the emergency cooler rejects
    p_import_kw: np.ndarray  # (N,)
    p_export_kw: np.ndarray  # (N,)
    theta_degc: np.ndarray   # (N+1, n_zones), row 0 = x(k)
    e_bat_kwh: np.ndarray    # (N+1,), entry 0 = E(k)

    @property
    def p_grid_kw(self) -> np.ndarray:
        return self.p_import_kw - self.p_export_kw

    @property
    def q_chp_kw(self) -> np.ndarray:
        """CHP heat from the heat coupling: Σ Q_heat − Q_rad + Q_dump [kW]."""
        return self.q_heat_kw.sum(axis=1) - self.q_rad_kw + self.q_dump_kw



@dataclass(frozen=True)
class PriceParameters:
    """The prices as cvxpy parameters, named as :class:`Prices` names them (shared.plant's cost
    functions take either)."""

    c_gas_eur_per_kwh: cp.Parameter
    c_buy_eur_per_kwh: cp.Parameter
    c_sell_eur_per_kwh: cp.Parameter
    c_peak_eur_per_kw: cp.Parameter


class Formulation:
    """One cvxpy problem of the OCP (cvxpy caches one solving chain per problem, so each solver
    gets its own formulation; switching solvers on one problem would recompile every time)."""

    def __init__(self, building: Building, model: DiscreteModel, horizon: int,
                 q_other: np.ndarray) -> None:
        self.building = building
        self.model = model
        self.N = horizon
        self.q_other_kw = q_other
        self._build()
        if not self.problem.is_dpp():
            raise AssertionError("the OCP must be DPP so that only parameter values change")

    # --- construction ----------------------------------------------------------------
    def _build(self) -> None:
        b, m, N = self.building, self.model, self.N
        n = b.n_zones
        bi, si = b.building_idx, b.server_idx
        nb = len(bi)
        if not np.array_equal(bi, np.arange(nb)):
            raise ValueError("the building description must list the building zones first")
        plant, ocp = b.plant, b.ocp
        ps, es = POWER_SCALE_KW, ENERGY_SCALE_KWH
        ts_h = ocp.ts_h
        theta_set = ocp.theta_set_degc

        # parameters (physical units where that keeps the problem DPP and affine)
        self.p_theta0 = cp.Parameter(n, name="theta0_dev_k")          # x(k) − θ_set [K]
        self.p_e0 = cp.Parameter(name="e_bat0_scaled")                  # E(k)/ENERGY_SCALE
        self.p_theta_air = cp.Parameter(N, name="theta_air_degc")
        self.p_dem = cp.Parameter(N, name="p_dem_scaled")               # P_dem/POWER_SCALE
        self.p_pv = cp.Parameter(N, name="p_pv_scaled")
        self.p_eps = cp.Parameter((N, n), name="eps_tilde_k")
        self.p_peak = cp.Parameter(nonneg=True, name="month_peak_scaled")
        self.p_c_gas = cp.Parameter(nonneg=True, name="c_gas_eur_per_kwh")
        self.p_c_buy = cp.Parameter(nonneg=True, name="c_buy_eur_per_kwh")
        self.p_c_sell = cp.Parameter(nonneg=True, name="c_sell_eur_per_kwh")
        self.p_c_peak = cp.Parameter(nonneg=True, name="c_peak_eur_per_kw")

        q_heat_max = b.vector("q_heat_max_kw")[bi] / ps
        q_cool_max = b.vector("q_cool_max_kw") / ps
        # variables (scaled), all bounds on the variables themselves
        # x(n|k) − θ_set for n = 1..N, building and server zones as separate variables so that
        # the comfort square acts on a variable directly (no auxiliary copy in the QP)
        self.v_dev_b = cp.Variable((N, nb), name="theta_dev_building_k")
        self.v_dev_s = cp.Variable((N, len(si)), name="theta_dev_server_k")
        self.v_dev = cp.hstack([self.v_dev_b, self.v_dev_s])   # zone order: building, server
        self.v_qh = cp.Variable((N, nb), name="q_heat", bounds=[np.zeros((N, nb)),
                                                                 np.tile(q_heat_max, (N, 1))])
        self.v_qc = cp.Variable((N, n), name="q_cool", bounds=[-np.tile(q_cool_max, (N, 1)),
                                                                np.zeros((N, n))])
        self.v_pbat = cp.Variable(N, name="p_bat", bounds=[-plant.p_bat_max_kw / ps,
                                                           plant.p_bat_max_kw / ps])
        self.v_pchp = cp.Variable(N, name="p_chp", bounds=[0.0, plant.p_chp_max_kw / ps])
        self.v_qrad = cp.Variable(N, name="q_rad", bounds=[0.0, plant.q_rad_max_kw / ps])
        self.v_qdump = cp.Variable(N, name="q_dump", bounds=[0.0, plant.heat_dump_max_kw / ps])
        self.v_imp = cp.Variable(N, name="p_import", bounds=[0.0, plant.p_grid_max_kw / ps])
        self.v_exp = cp.Variable(N, name="p_export", bounds=[0.0, -plant.p_grid_min_kw / ps])
        self.v_e = cp.Variable(N, name="e_bat", bounds=[plant.e_bat_min_kwh / es,
                                                        plant.e_bat_max_kwh / es])
        ns = len(si)
        self.v_slo = cp.Variable((N, ns), name="server_below", nonneg=True)
        self.v_shi = cp.Variable((N, ns), name="server_above", nonneg=True)
        self.v_peak = cp.Variable(name="peak_excess", nonneg=True)

        # zone dynamics in deviations: δ(n+1) = A δ(n) + B u(n) + S d(n) + ε̃(n) + (A − I)·θ_set
        A, B, S = m.A, m.B, m.S
        s_air = S[:, 0]
        const = S[:, 1:] @ self.q_other_kw + (A - np.eye(n)) @ np.full(n, theta_set)
        dev_prev = cp.vstack([cp.reshape(self.p_theta0, (1, n), order="C"), self.v_dev[:-1]])
        u = cp.hstack([self.v_qh, self.v_qc])                               # (N, n_u) scaled
        dynamics = (
            self.v_dev
            == dev_prev @ A.T
            + u @ (ps * B).T
            + cp.reshape(self.p_theta_air, (N, 1), order="C") @ s_air[None, :]
            + np.tile(const, (N, 1))
            + self.p_eps
        )
        # battery: E(n+1) = E(n) + P_bat·T_s, energy in ENERGY_SCALE units
        e_prev = cp.hstack([cp.reshape(self.p_e0, (1,), order="C"), self.v_e[:-1]])
        battery = self.v_e == battery_energy_next_kwh(e_prev, self.v_pbat * (ps / es), ts_h)
        # the balance and the heat coupling, in POWER_SCALE units (they are homogeneous)
        balance = grid_balance_kw(plant, self.v_imp - self.v_exp, self.v_pbat, self.v_pchp,
                                  cp.sum(self.v_qc, axis=1), self.p_dem, self.p_pv) == 0
        heat = cp.sum(self.v_qh, axis=1) == heat_supply_kw(plant, self.v_qrad, self.v_pchp,
                                                           self.v_qdump)
        lo, hi = ocp.server_band_degc
        dev_srv = self.v_dev_s
        server = [self.v_slo >= (lo - theta_set) - dev_srv, self.v_shi >= dev_srv - (hi - theta_set)]
        peak = [self.v_peak >= self.v_imp - self.p_peak]
        self.constraints = [dynamics, battery, balance, heat, *server, *peak]

        # costs (shared.plant: the same functions price a plan in numpy, see cost_terms)
        self.e_comf = comfort_k2(b.comfort_weights, self.v_dev_b)
        self.e_server = server_k(b.server_weights, self.v_slo, self.v_shi)
        e_per_unit = ps * ts_h   # kWh per step for one power unit
        prices = PriceParameters(self.p_c_gas, self.p_c_buy, self.p_c_sell, self.p_c_peak)
        self.e_energy = energy_cost_eur(
            prices, plant, import_kwh=e_per_unit * cp.sum(self.v_imp),
            export_kwh=e_per_unit * cp.sum(self.v_exp), q_rad_kwh=e_per_unit * cp.sum(self.v_qrad),
            p_chp_kwh=e_per_unit * cp.sum(self.v_pchp))
        self.e_peak = peak_cost_eur(prices, ps * self.v_peak)
        e_mon = self.e_energy + self.e_peak
        # A strictly convex term on every power decision: without it the optimum is not unique
        # (e.g. where CHP heat goes when neither comfort nor cost cares) and the plan returned
        # would depend on solver round-off (issue 18).
        self.e_reg = sum(cp.sum_squares(v) for v in self.power_variables())
        objective = (ocp.weight_comfort * self.e_comf + ocp.weight_server * self.e_server
                     + ocp.weight_monetary * e_mon + ocp.input_regularization * self.e_reg)
        self.problem = cp.Problem(cp.Minimize(objective), self.constraints)

    def power_variables(self) -> list[cp.Variable]:
        """The power decisions (in units of POWER_SCALE_KW) that the regularisation acts on."""
        return [self.v_qh, self.v_qc, self.v_pbat, self.v_pchp, self.v_qrad, self.v_qdump,
                self.v_imp, self.v_exp]

    # --- per cycle -------------------------------------------------------------------
    def parameter_values(self, inputs: OcpInputs) -> dict[cp.Parameter, np.ndarray | float]:
        """One cycle's parameter values (scaled as the variables are); validates shapes."""
        b, N, n = self.building, self.N, self.building.n_zones
        theta0 = _shape(inputs.theta_degc, (n,), "theta_degc")
        eps = (np.zeros((N, n)) if inputs.eps_tilde_k is None
               else _shape(inputs.eps_tilde_k, (N, n), "eps_tilde_k"))
        prices = inputs.prices or b.prices
        scale = monetary_scale(b, inputs.weight_monetary)
        return {
            self.p_theta0: theta0 - b.ocp.theta_set_degc,
            self.p_e0: float(inputs.e_bat_kwh) / ENERGY_SCALE_KWH,
            self.p_theta_air: _shape(inputs.theta_air_degc, (N,), "theta_air_degc"),
            self.p_dem: _shape(inputs.p_dem_kw, (N,), "p_dem_kw") / POWER_SCALE_KW,
            self.p_pv: _shape(inputs.p_pv_kw, (N,), "p_pv_kw") / POWER_SCALE_KW,
            self.p_eps: eps,
            self.p_peak: max(float(inputs.month_peak_kw), 0.0) / POWER_SCALE_KW,
            self.p_c_gas: prices.c_gas_eur_per_kwh * scale,
            self.p_c_buy: prices.c_buy_eur_per_kwh * scale,
            self.p_c_sell: prices.c_sell_eur_per_kwh * scale,
            self.p_c_peak: prices.c_peak_eur_per_kw * scale,
        }

    def set_parameters(self, inputs: OcpInputs) -> None:
        """Write one cycle's values into the cvxpy parameters."""
        for param, value in self.parameter_values(inputs).items():
            param.value = value

    def plan(self, inputs: OcpInputs, solution: Solution | None = None) -> tuple[OcpPlan, float]:
        """The solution in physical units, made exactly consistent (see :func:`consistent_plan`).

        ``solution``: variable id → value, as a solver outside cvxpy returns it
        (:mod:`services.controller.direct`); None reads the cvxpy variables' values.
        Returns the plan and the largest change the consistency step made [kW or K].
        """
        ps, es = POWER_SCALE_KW, ENERGY_SCALE_KWH
        b = self.building
        sol = solution

        def val(v: cp.Variable) -> np.ndarray:
            return np.asarray(v.value if sol is None else sol[v.id], float)

        dev = np.hstack([val(self.v_dev_b), val(self.v_dev_s)])
        theta = np.vstack([np.asarray(inputs.theta_degc, float)[None, :],
                           dev + b.ocp.theta_set_degc])
        e = np.concatenate([[float(inputs.e_bat_kwh)], val(self.v_e) * es])
        raw = OcpPlan(
            q_heat_kw=val(self.v_qh) * ps,
            q_cool_kw=val(self.v_qc) * ps,
            p_bat_kw=val(self.v_pbat) * ps,
            p_chp_kw=val(self.v_pchp) * ps,
            q_rad_kw=val(self.v_qrad) * ps,
            q_dump_kw=val(self.v_qdump) * ps,
            p_import_kw=val(self.v_imp) * ps,
            p_export_kw=val(self.v_exp) * ps,
            theta_degc=theta,
            e_bat_kwh=e,
        )
        plan = consistent_plan(b, self.model, self.q_other_kw, raw, inputs)
        change = max(
            float(np.max(np.abs(getattr(plan, f) - getattr(raw, f))))
            for f in ("q_heat_kw", "q_cool_kw", "p_bat_kw", "p_chp_kw", "q_rad_kw",
                      "q_dump_kw", "p_import_kw", "p_export_kw", "theta_degc", "e_bat_kwh")
        )
        return plan, change


def consistent_plan(building: Building, model: DiscreteModel, q_other: np.ndarray,
                    plan: OcpPlan, inputs: OcpInputs) -> OcpPlan:
    """Make a solver's plan satisfy the equations exactly, not only to the solver's tolerance.

    Inputs are clipped to their bounds; the boiler heat or, for CHP heat beyond the demand,
    the emergency cooler closes the heat coupling (the CHP reduced if the cooler could not
    take its surplus); the battery energy, the grid power (split into import
    and export) and the zone temperatures follow from the model's equations. For the interior
    point solvers the changes are ~1e-9; for OSQP they are up to its tolerance.
    """
    plant, ts_h = building.plant, building.ocp.ts_h
    bi = building.building_idx
    qh = np.clip(plan.q_heat_kw, 0.0, building.vector("q_heat_max_kw")[bi])
    qc = np.clip(plan.q_cool_kw, -building.vector("q_cool_max_kw"), 0.0)
    heat = qh.sum(axis=1)
    p_chp = np.clip(plan.p_chp_kw, 0.0,
                    np.minimum(plant.p_chp_max_kw, plant.c_cur * (heat + plant.heat_dump_max_kw)))
    q_rad = np.maximum(boiler_heat_kw(plant, heat, p_chp), 0.0)
    q_dump = np.maximum(dumped_heat_kw(plant, heat, p_chp, q_rad), 0.0)
    p_bat = np.clip(plan.p_bat_kw, -plant.p_bat_max_kw, plant.p_bat_max_kw)
    e = float(inputs.e_bat_kwh) + np.concatenate([[0.0], np.cumsum(p_bat * ts_h)])
    if np.any(e[1:] < plant.e_bat_min_kwh) or np.any(e[1:] > plant.e_bat_max_kwh):
        for n in range(p_bat.size):   # rare: walk the battery back inside its limits
            p_bat[n] = np.clip(p_bat[n], (plant.e_bat_min_kwh - e[n]) / ts_h,
                               (plant.e_bat_max_kwh - e[n]) / ts_h)
            e[n + 1] = battery_energy_next_kwh(e[n], p_bat[n], ts_h)
    p_grid = grid_power_kw(plant, p_bat, p_chp, qc.sum(axis=1), np.asarray(inputs.p_dem_kw),
                           np.asarray(inputs.p_pv_kw))
    u = stack_inputs(qh, qc)
    d = stack_disturbances(np.asarray(inputs.theta_air_degc), q_other)
    eps = (np.zeros((p_bat.size, building.n_zones)) if inputs.eps_tilde_k is None
           else np.asarray(inputs.eps_tilde_k))
    theta = predict_horizon(model, np.asarray(inputs.theta_degc, float), u, d, eps)
    return OcpPlan(q_heat_kw=qh, q_cool_kw=qc, p_bat_kw=p_bat, p_chp_kw=p_chp, q_rad_kw=q_rad,
                   q_dump_kw=q_dump, p_import_kw=np.maximum(p_grid, 0.0), p_export_kw=np.maximum(-p_grid, 0.0),
                   theta_degc=theta, e_bat_kwh=e)


def _shape(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds NaN or inf")
    return arr
