"""One control cycle (DESIGN §1, §5, §7): measure, estimate ε̃, solve, act, record.

Works on the ports of :mod:`services.controller.ports`; degrades instead of stopping and records
every degradation with its reason in ``StepRecord.degraded``.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np

from services.controller.ocp import DEFAULT_SOLVER, OcpInputs, OcpPlan
from services.controller.ports import Estimator, Gateway, Recorder
from services.controller.solving import (
    OcpPool,
    check_solver,
    plan_move,
    rebalanced_move,
    rule_based_move,
)
from shared.building import Building
from shared.errors import Conflict, EmsError, InvalidInput, Unavailable
from shared.features import horizon_features
from shared.model import (
    discrete_model,
    predict_one_step,
    q_other_kw,
    residual,
    stack_disturbances,
    stack_inputs,
)
from shared.schemas.controller import CycleRequest, CycleResult, Move
from shared.schemas.datastore import StepRecord
from shared.schemas.estimator import PredictRequest
from shared.schemas.gateway import Forecast, Inputs, Measurement

log = logging.getLogger("resems.controller")

DEFAULT_MODEL_ALIAS = "active"
# A measured battery energy this close outside its limits is rounding (the plant integrating
# at a bound), clipped without a flag; further out it is flagged as a measurement problem.
E_BAT_TOLERANCE_KWH = 1e-6
MONTH_PEAK_KEY = "month_peak_kw"
"""cost_terms key of a record: the month's import peak before its step [kW] (restart-safe)."""


@dataclass
class _LastPlan:
    step: int
    plan: OcpPlan


class Controller:
    """The control cycle for any number of runs against one building."""

    def __init__(
        self,
        building: Building,
        gateway: Gateway | None,
        estimator: Estimator | None,
        recorder: Recorder | None,
        *,
        pool: OcpPool | None = None,
        solver: str = DEFAULT_SOLVER,
        time_limit_s: float | None = 10.0,
        horizon_steps: int | None = None,
    ) -> None:
        self.building = building
        self.gateway = gateway
        self.estimator = estimator
        self.recorder = recorder
        self.pool = pool or OcpPool(building)
        self.solver = solver
        self.time_limit_s = time_limit_s
        self.horizon = int(horizon_steps or building.ocp.horizon_steps)
        self.model = discrete_model(building)
        self.q_other = q_other_kw(building, building.ocp.theta_ground_mean_degc)
        self.tz = ZoneInfo(building.site.timezone)
        self._last_plans: dict[str, _LastPlan] = {}
        # The record this process wrote last per run: it is step k−1 of the next cycle, so the
        # datastore need not be asked for it, nor whether step k exists (records are immutable;
        # a step k another process recorded meanwhile makes the write refused, see _fresh_cycle).
        self._last_records: dict[str, StepRecord] = {}
        self._run_locks: dict[str, threading.Lock] = {}
        self._locks_lock = threading.Lock()

    def _run_lock(self, run_id: str) -> threading.Lock:
        with self._locks_lock:
            return self._run_locks.setdefault(run_id, threading.Lock())

    # --- the cycle ---------------------------------------------------------------------
    def run_cycle(self, req: CycleRequest) -> CycleResult:
        """One cycle at step k; a step already recorded is answered from its record."""
        if self.gateway is None or self.recorder is None:
            raise Unavailable("the controller has no gateway or datastore configured")
        solver = check_solver(req.solver, self.solver)
        lock = self._run_lock(req.run_id)
        if not lock.acquire(timeout=60.0):
            raise Conflict(f"a cycle of run {req.run_id} is still running")
        try:
            cached = self._last_records.get(req.run_id)
            follows = cached is not None and cached.step == req.step - 1
            existing = None if follows else self.recorder.get_step(req.run_id, req.step)
            if existing is not None:
                return CycleResult(run_id=req.run_id, step=req.step, replayed=True,
                                   inputs=_inputs_of(existing), record=existing,
                                   degraded=existing.degraded)
            return self._fresh_cycle(req, solver)
        finally:
            lock.release()

    def _fresh_cycle(self, req: CycleRequest, solver: str) -> CycleResult:
        assert self.gateway is not None and self.recorder is not None
        b, k = self.building, req.step
        degraded: list[str] = []
        meas = self.gateway.measurements(req.simulation_id)
        if meas.step != k:
            raise Conflict(f"the gateway is at step {meas.step}, the cycle asked for {k}",
                           gateway_step=meas.step)
        self._check_measurement(meas)
        fc = self.gateway.forecast(req.simulation_id, self.horizon)
        self._check_forecast(fc, k)
        cached = self._last_records.get(req.run_id)
        prev = (cached if cached is not None and cached.step == k - 1
                else self.recorder.get_step(req.run_id, k - 1))

        eps_prev = self._residual_prev(prev, meas, degraded)
        eps_tilde, model_version = self._eps_tilde(req, fc, degraded)
        month_peak = (req.month_peak_kw if req.month_peak_kw is not None
                      else self._month_peak(prev, meas))

        e_bat = float(np.clip(meas.e_bat_kwh, b.plant.e_bat_min_kwh, b.plant.e_bat_max_kwh))
        if abs(e_bat - meas.e_bat_kwh) > E_BAT_TOLERANCE_KWH:
            degraded.append(f"e_bat_clipped: measured {meas.e_bat_kwh} kWh outside the limits")
        inputs = OcpInputs(
            theta_degc=np.array(meas.theta_degc), e_bat_kwh=e_bat,
            theta_air_degc=np.array(fc.theta_air_degc), p_dem_kw=np.array(fc.p_dem_kw),
            p_pv_kw=np.array(fc.p_pv_kw), eps_tilde_k=eps_tilde, month_peak_kw=month_peak,
        )
        result, _ = self.pool.solve(inputs, solver, self.time_limit_s)
        if result.ok and result.plan is not None:
            move = plan_move(result.plan, 0)
            x_hat_next = result.plan.theta_degc[1]
            self._last_plans[req.run_id] = _LastPlan(step=k, plan=result.plan)
        else:
            move = self._fallback(req.run_id, k, meas, fc, result.status, result.error, degraded)
            x_hat_next = self._predict_next(meas, move, eps_tilde[0])
            self._last_plans.pop(req.run_id, None)

        gw_inputs = Inputs(step=k, q_heat_kw=move.q_heat_kw, q_cool_kw=move.q_cool_kw,
                           p_bat_kw=move.p_bat_kw, p_chp_kw=move.p_chp_kw)

        local = meas.time_utc.astimezone(self.tz)
        cost_terms = dict(result.cost_terms) if result.ok else {}
        cost_terms[MONTH_PEAK_KEY] = float(month_peak)
        cost_terms["q_rad_kw"] = move.q_rad_kw
        if result.overhead_time_s is not None:
            cost_terms["solver_overhead_s"] = result.overhead_time_s
        record = StepRecord(
            step=k, time_utc=meas.time_utc, warmup=req.warmup,
            theta_degc=meas.theta_degc, e_bat_kwh=meas.e_bat_kwh,
            theta_air_degc=meas.theta_air_degc, p_dem_kw=meas.p_dem_kw,
            p_server_kw=meas.p_server_kw, p_pv_kw=meas.p_pv_kw,
            tod_h=local.hour + local.minute / 60 + local.second / 3600, dow=local.weekday(),
            q_heat_kw=move.q_heat_kw, q_cool_kw=move.q_cool_kw, p_bat_kw=move.p_bat_kw,
            p_chp_kw=move.p_chp_kw, p_grid_kw=move.p_grid_kw,
            delivered=None if meas.delivered is None else meas.delivered.model_dump(),
            x_hat_next_degc=np.asarray(x_hat_next).tolist(),
            eps_tilde_0=eps_tilde[0].tolist(), eps_tilde_horizon=eps_tilde.tolist(),
            residual_prev=None if eps_prev is None else eps_prev.tolist(),
            model_name=req.model_name, model_version=model_version,
            solver=result.solver, solver_status=result.status,
            solve_time_s=result.solve_time_s if result.solve_time_s is not None
            else result.wall_time_s,
            solver_iterations=result.iterations, objective=result.objective,
            cost_terms=cost_terms, degraded=degraded,
        )
        # The record is written before the move is applied: if another process recorded step k
        # meanwhile (a second uvicorn worker, whose record this one had not cached), the datastore
        # refuses this one and the gateway gets the recorded move, never a second, different one.
        self._last_records.pop(req.run_id, None)   # a failed write must not leave it cached
        try:
            self.recorder.write_step(req.run_id, record)
        except Conflict:
            existing = self.recorder.get_step(req.run_id, k)
            if existing is None:
                raise
            self._last_records[req.run_id] = existing
            return CycleResult(run_id=req.run_id, step=k, replayed=True,
                               inputs=_inputs_of(existing), record=existing,
                               degraded=existing.degraded)
        self._last_records[req.run_id] = record
        self.gateway.put_inputs(req.simulation_id, gw_inputs)
        return CycleResult(run_id=req.run_id, step=k, replayed=False, inputs=gw_inputs,
                           record=record, degraded=degraded)

    # --- pieces --------------------------------------------------------------------------
    def _check_measurement(self, meas: Measurement) -> None:
        b = self.building
        if len(meas.theta_degc) != b.n_zones:
            raise InvalidInput(f"gateway measurement has {len(meas.theta_degc)} zone "
                               f"temperatures, the building {b.n_zones}")
        if not all(-50 <= t <= 80 for t in meas.theta_degc):
            raise InvalidInput("gateway measurement holds temperatures outside −50..80 °C")

    def _check_forecast(self, fc: Forecast, k: int) -> None:
        n = self.horizon
        if fc.start_step != k:
            raise Conflict(f"forecast starts at step {fc.start_step}, the cycle is at {k}")
        for name in ("theta_air_degc", "p_dem_kw", "p_pv_kw"):
            if len(getattr(fc, name)) != n:
                raise InvalidInput(f"forecast {name} has {len(getattr(fc, name))} values, need {n}")
        if any(p > 0 for p in fc.p_dem_kw) or any(p < 0 for p in fc.p_pv_kw):
            raise InvalidInput("forecast signs: P_dem must be ≤ 0 and P_pv ≥ 0 (DESIGN §2.2)")

    def _residual_prev(self, prev: StepRecord | None, meas: Measurement,
                       degraded: list[str]) -> np.ndarray | None:
        """ε(k−1) = x(k) − (A x(k−1) + B u(k−1) + S d(k−1)) with the delivered inputs (§5)."""
        if prev is None:
            return None
        if meas.delivered is not None:
            u = stack_inputs(np.array(meas.delivered.q_heat_kw), np.array(meas.delivered.q_cool_kw))
        else:
            degraded.append("residual_planned_inputs: the gateway reported no delivered inputs")
            u = stack_inputs(np.array(prev.q_heat_kw), np.array(prev.q_cool_kw))
        d = stack_disturbances(prev.theta_air_degc, self.q_other)
        return residual(self.model, np.array(prev.theta_degc), np.array(meas.theta_degc), u, d)

    def _eps_tilde(self, req: CycleRequest, fc: Forecast,
                   degraded: list[str]) -> tuple[np.ndarray, int | None]:
        zeros = np.zeros((self.horizon, self.building.n_zones))
        if req.model_name is None:
            return zeros, None
        if self.estimator is None:
            degraded.append("estimator_unavailable: no estimator configured; ε̃ = 0")
            return zeros, None
        alias = req.model_alias if req.model_version is None else None
        if req.model_version is None and alias is None:
            alias = DEFAULT_MODEL_ALIAS
        try:
            pred = self.estimator.predict(PredictRequest(
                model=req.model_name, version=req.model_version, alias=alias,
                features=horizon_features(fc)))
        except EmsError as exc:
            degraded.append(f"estimator_unavailable: {exc.code.value}: {exc.detail}; ε̃ = 0")
            return zeros, None
        eps = np.asarray(pred.eps_k, float)
        if eps.shape != zeros.shape or not np.all(np.isfinite(eps)):
            degraded.append(f"estimator_bad_shape: got {eps.shape}, need {zeros.shape}; ε̃ = 0")
            return zeros, None
        return eps, pred.version

    def _month_key(self, t: datetime) -> tuple[int, int]:
        local = t.astimezone(self.tz)
        return local.year, local.month

    def _month_peak(self, prev: StepRecord | None, meas: Measurement) -> float:
        """Highest import over this calendar month's (local) earlier steps [kW].

        Derived from the previous record (its peak before k−1 and the import over k−1:
        delivered if reported, else planned), so it survives restarts.
        """
        if prev is None or self._month_key(prev.time_utc) != self._month_key(meas.time_utc):
            return 0.0
        before = float(prev.cost_terms.get(MONTH_PEAK_KEY, 0.0))
        imported = meas.delivered.p_grid_kw if meas.delivered is not None else prev.p_grid_kw
        return max(before, float(imported), 0.0)

    def _fallback(self, run_id: str, k: int, meas: Measurement, fc: Forecast, status: str,
                  error: str | None, degraded: list[str]) -> Move:
        reason = f"solver_failed: {status}" + (f" ({error})" if error else "")
        last = self._last_plans.get(run_id)
        if last is not None and last.step == k - 1 and last.plan.p_bat_kw.size >= 2:
            degraded.append(reason + "; applied the previous plan's next move")
            return rebalanced_move(self.building, plan_move(last.plan, 1), meas.e_bat_kwh,
                                   fc.p_dem_kw[0], fc.p_pv_kw[0])
        degraded.append(reason + "; applied the rule-based fallback")
        return rule_based_move(self.building, np.array(meas.theta_degc), fc.p_dem_kw[0],
                               fc.p_pv_kw[0])

    def _predict_next(self, meas: Measurement, move: Move, eps0: np.ndarray) -> np.ndarray:
        u = stack_inputs(np.array(move.q_heat_kw), np.array(move.q_cool_kw))
        d = stack_disturbances(meas.theta_air_degc, self.q_other)
        return predict_one_step(self.model, np.array(meas.theta_degc), u, d, eps0)


def _inputs_of(record: StepRecord) -> Inputs:
    return Inputs(step=record.step, q_heat_kw=record.q_heat_kw, q_cool_kw=record.q_cool_kw,
                  p_bat_kw=record.p_bat_kw, p_chp_kw=record.p_chp_kw)
