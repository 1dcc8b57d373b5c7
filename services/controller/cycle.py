"""One control cycle (DESIGN §1, §5, §7): measure, estimate ε̃, solve, act, record.

Works on the ports of :mod:`services.controller.ports`; degrades instead of stopping and records
every degradation with its reason in ``StepRecord.degraded``. A *strict* cycle (a study's,
``CycleRequest.strict``) does not degrade for want of ε̃: a service that cannot give it makes
the cycle fail with :class:`~shared.errors.Unavailable` naming the service, before anything is
recorded or written, so the study retries the same step and its result does not depend on when
a service was away.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from pydantic import StrictFloat, ValidationError

from services.controller.ocp import DEFAULT_SOLVER, OcpInputs, OcpResult
from services.controller.ports import Estimator, Gateway, Recorder, ResidualOracle
from services.controller.solving import (
    OcpPool,
    check_solver,
    check_weight_monetary,
    plan_move,
    rebalanced_move,
    rule_based_move,
)
from shared.building import Building, model_differences
from shared.errors import Conflict, EmsError, InvalidInput, NotFound, Unavailable
from shared.features import horizon_features
from shared.model import (
    DiscreteModel,
    discrete_model,
    predict_one_step,
    q_other_kw,
    residual,
    stack_disturbances,
    stack_inputs,
)
from shared.plant import battery_energy_next_kwh, grid_power_kw
from shared.schemas.controller import (
    HELD_SINCE_KEY,
    MODEL_BUILDING_KEY,
    ORACLE_MODEL_NAME,
    RELEASED_KEY,
    STATE_NOT_GOOD_KEY,
    CycleRequest,
    CycleResult,
    EpsSource,
    Move,
)
from shared.schemas.datastore import StepRecord
from shared.schemas.estimator import PredictRequest
from shared.schemas.gateway import DELIVERED_PREFIX, Forecast, Inputs, Measurement, Quality

log = logging.getLogger("resems.controller")

DEFAULT_MODEL_ALIAS = "active"
# A measured battery energy this close outside its limits is rounding (the plant integrating
# at a bound), clipped without a flag; further out it is flagged as a measurement problem.
E_BAT_TOLERANCE_KWH = 1e-6
MONTH_PEAK_KEY = "month_peak_kw"
"""cost_terms key of a record: the month's import peak before its step [kW] (restart-safe)."""
DEFAULT_HOLD_LEASE_CYCLES = 1.5
"""A plan is held for (k − j) < this many cycles after its last good measurement at step j."""
ORACLE_PASSES_KEY = "oracle_passes"
"""cost_terms key: how many times ε̃ was asked of the oracle and the OCP solved."""
MAX_MODEL_BUNDLES = 4
"""Model descriptions (runs with an identified model, issue 17) kept built per process."""


@dataclass(frozen=True)
class ModelBundle:
    """Everything in a cycle that depends on the controller's model description: the gray-box
    model, Q_other and the OCPs built with them. ``fingerprint`` None: the controller's own."""

    fingerprint: str | None
    building: Building
    model: DiscreteModel
    q_other: np.ndarray
    pool: OcpPool


class FilledMeasurement(Measurement):
    """A measurement whose never-read points are filled (:meth:`Controller._fill_unread`):
    every value a number; their quality still says they were not read."""

    # narrower than the base (no null); a list is invariant to mypy, not to what is stored
    theta_degc: list[StrictFloat]  # type: ignore[assignment]
    e_bat_kwh: StrictFloat
    theta_air_degc: StrictFloat
    p_dem_kw: StrictFloat
    p_server_kw: list[StrictFloat]  # type: ignore[assignment]
    p_pv_kw: StrictFloat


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
        hold_lease_cycles: float = DEFAULT_HOLD_LEASE_CYCLES,
        oracle: ResidualOracle | None = None,
    ) -> None:
        self.building = building
        self.gateway = gateway
        self.estimator = estimator
        self.recorder = recorder
        self.oracle = oracle   # twin only; None: a real building, eps_source 'oracle' refused
        self.pool = pool or OcpPool(building)
        self.solver = solver
        self.time_limit_s = time_limit_s
        self.horizon = int(horizon_steps or building.ocp.horizon_steps)
        self.model = discrete_model(building)
        self.q_other = q_other_kw(building, building.ocp.theta_ground_mean_degc)
        self.tz = ZoneInfo(building.site.timezone)
        self.hold_lease_cycles = hold_lease_cycles
        names = building.zone_names
        self.state_points = [f"theta_degc[{z}]" for z in names] + ["e_bat_kwh"]
        self.boundary_points = ["theta_air_degc", "p_dem_kw", "p_pv_kw",
                                *(f"p_server_kw[{names[i]}]" for i in building.server_idx)]
        # The record this process wrote last per run: it is step k−1 of the next cycle, so the
        # datastore need not be asked for it, nor whether step k exists (records are immutable;
        # a step k another process recorded meanwhile makes the write refused, see _fresh_cycle).
        self._last_records: dict[str, StepRecord] = {}
        self._run_locks: dict[str, threading.Lock] = {}
        self._locks_lock = threading.Lock()
        # Bundles of other model descriptions, by fingerprint: rebuilt from the run's config
        # in the datastore on a miss, so any process (or one restarted) builds the same.
        self._bundles: OrderedDict[str, ModelBundle] = OrderedDict()
        self._bundles_lock = threading.Lock()

    def _run_lock(self, run_id: str) -> threading.Lock:
        with self._locks_lock:
            return self._run_locks.setdefault(run_id, threading.Lock())

    # --- the cycle ---------------------------------------------------------------------
    def run_cycle(self, req: CycleRequest) -> CycleResult:
        """One cycle at step k; a step already recorded is answered from its record."""
        if self.gateway is None or self.recorder is None:
            raise Unavailable("the controller has no gateway or datastore configured")
        solver = check_solver(req.solver, self.solver)
        check_weight_monetary(self.building, req.weight_monetary)
        if req.eps_source is EpsSource.oracle and self.oracle is None:
            raise InvalidInput("eps_source 'oracle' needs the twin's residual oracle, and this "
                               "controller has none (its gateway is a real building, which "
                               "cannot know its own residual): use the estimator")
        bundle = self._bundle(req)
        lock = self._run_lock(req.run_id)
        if not lock.acquire(timeout=60.0):
            raise Conflict(f"a cycle of run {req.run_id} is still running")
        try:
            cached = self._last_records.get(req.run_id)
            follows = cached is not None and cached.step == req.step - 1
            if cached is not None and cached.step == req.step:
                existing: StepRecord | None = cached   # a retry of the cycle this process ran
            else:
                existing = None if follows else self.recorder.get_step(req.run_id, req.step)
            if existing is not None:
                return CycleResult(run_id=req.run_id, step=req.step, replayed=True,
                                   inputs=_inputs_of(existing), record=existing,
                                   degraded=existing.degraded)
            return self._fresh_cycle(req, solver, bundle)
        finally:
            lock.release()

    def _bundle(self, req: CycleRequest) -> ModelBundle:
        """The cycle's model: the controller's own, or the run's model description (its
        config's ``model_building``, with the fingerprint the request names), which must fit
        the controller's building (:func:`shared.building.model_differences`), else 422."""
        fp = req.model_building_fingerprint
        if fp is None:
            return ModelBundle(None, self.building, self.model, self.q_other, self.pool)
        with self._bundles_lock:
            hit = self._bundles.get(fp)
            if hit is not None:
                self._bundles.move_to_end(fp)
                return hit
        assert self.recorder is not None
        run = self.recorder.get_run(req.run_id)
        if run is None:
            raise NotFound(f"no run {req.run_id!r}")
        body = (run.config or {}).get(MODEL_BUILDING_KEY)
        if not isinstance(body, dict):
            raise InvalidInput(f"the cycle names model description {fp}, but run {req.run_id} "
                               f"has no config.{MODEL_BUILDING_KEY}",
                               field="model_building_fingerprint")
        try:
            desc = Building.model_validate(body)
        except ValidationError as exc:
            raise InvalidInput(f"run {req.run_id}: config.{MODEL_BUILDING_KEY} is not a valid "
                               f"building description: {exc.errors()[0]['msg']}") from None
        if desc.fingerprint() != fp:
            raise InvalidInput(f"run {req.run_id}'s model description has fingerprint "
                               f"{desc.fingerprint()}, the cycle names {fp}",
                               field="model_building_fingerprint")
        diffs = model_differences(self.building, desc)
        if diffs:
            shown = ", ".join(diffs[:6]) + (f" and {len(diffs) - 6} more" if len(diffs) > 6
                                            else "")
            raise InvalidInput(f"run {req.run_id}'s model description {desc.name} "
                               f"{desc.version} does not fit this controller's building "
                               f"{self.building.name} {self.building.version}: {shown} "
                               "differ; only the thermal parameters (C, H_air, H_ground, the "
                               "servers' mean heat, β) may")
        bundle = ModelBundle(fp, desc, discrete_model(desc),
                             q_other_kw(desc, desc.ocp.theta_ground_mean_degc),
                             OcpPool(self.building, model_building=desc))
        with self._bundles_lock:
            bundle = self._bundles.setdefault(fp, bundle)
            while len(self._bundles) > MAX_MODEL_BUNDLES:
                self._bundles.popitem(last=False)
        return bundle

    def _fresh_cycle(self, req: CycleRequest, solver: str, bundle: ModelBundle) -> CycleResult:
        assert self.gateway is not None and self.recorder is not None
        b, k = self.building, req.step
        degraded: list[str] = []
        meas, fc = self._observe(req.simulation_id)
        if meas.step != k:
            raise Conflict(f"the gateway is at step {meas.step}, the cycle asked for {k}",
                           gateway_step=meas.step)
        self._check_forecast(fc, k)
        cached = self._last_records.get(req.run_id)
        prev = (cached if cached is not None and cached.step == k - 1
                else self.recorder.get_step(req.run_id, k - 1))
        meas = self._fill_unread(meas, fc, prev, degraded)
        bad_state = self._not_good(meas, self.state_points)
        if not bad_state:
            self._check_measurement(meas)
        extra_terms: dict[str, float] = {}
        bad_boundary = self._not_good(meas, self.boundary_points)
        if bad_boundary:
            degraded.append(f"boundary_not_good: {_describe(bad_boundary)}; recorded as "
                            "reported, the forecast drives the plan")

        if bad_state:
            held = self._held_state(prev, k)
            if held is None:
                return self._release(req, meas, fc, prev, bad_state, degraded)
            theta_k, e_bat_k, since = held
            degraded.append(f"held_previous_plan: {_describe(bad_state)}; acted on the plan's "
                            f"predicted state x̂(k|k−1) (last good state at step {since})")
            extra_terms = {STATE_NOT_GOOD_KEY: 1.0, HELD_SINCE_KEY: float(since)}
            eps_prev = None
        else:
            theta_k, e_bat_k = np.array(meas.theta_degc, float), float(meas.e_bat_kwh)
            eps_prev = self._residual_prev(prev, meas, degraded, bundle)
        month_peak = (req.month_peak_kw if req.month_peak_kw is not None
                      else self._month_peak(prev, meas))

        e_bat = float(np.clip(e_bat_k, b.plant.e_bat_min_kwh, b.plant.e_bat_max_kwh))
        if abs(e_bat - e_bat_k) > E_BAT_TOLERANCE_KWH:
            degraded.append(f"e_bat_clipped: measured {e_bat_k} kWh outside the limits")
        inputs = OcpInputs(
            theta_degc=theta_k, e_bat_kwh=e_bat,
            theta_air_degc=np.array(fc.theta_air_degc), p_dem_kw=np.array(fc.p_dem_kw),
            p_pv_kw=np.array(fc.p_pv_kw), month_peak_kw=month_peak,
            weight_monetary=req.weight_monetary,
        )
        model_name = req.model_name
        if req.eps_source is EpsSource.oracle:
            result, eps_tilde, passes = self._solve_with_oracle(req, inputs, prev, solver,
                                                                degraded)
            model_name, model_version = ORACLE_MODEL_NAME, None
            extra_terms[ORACLE_PASSES_KEY] = float(passes)
        else:
            eps_tilde, model_version = self._eps_tilde(req, fc, degraded)
            result, _ = bundle.pool.solve(replace(inputs, eps_tilde_k=eps_tilde), solver,
                                          self.time_limit_s)
        next_move: Move | None = None
        if result.ok and result.plan is not None:
            move = plan_move(result.plan, 0)
            x_hat_next = result.plan.theta_degc[1]
            if result.plan.p_bat_kw.size >= 2:
                next_move = plan_move(result.plan, 1)
        else:
            move = self._fallback(prev, k, fc, result.status, result.error, degraded, theta_k,
                                  e_bat, bundle.building)
            x_hat_next = self._predict_next(meas, move, eps_tilde[0], theta_k, bundle)

        gw_inputs = Inputs(step=k, q_heat_kw=move.q_heat_kw, q_cool_kw=move.q_cool_kw,
                           p_bat_kw=move.p_bat_kw, p_chp_kw=move.p_chp_kw)

        cost_terms = dict(result.cost_terms) if result.ok else {}
        cost_terms[MONTH_PEAK_KEY] = float(month_peak)
        cost_terms["q_rad_kw"] = move.q_rad_kw
        cost_terms.update(extra_terms)
        if result.overhead_time_s is not None:
            cost_terms["solver_overhead_s"] = result.overhead_time_s
        record = self._step_record(
            req, meas,
            q_heat_kw=move.q_heat_kw, q_cool_kw=move.q_cool_kw, p_bat_kw=move.p_bat_kw,
            p_chp_kw=move.p_chp_kw, p_grid_kw=move.p_grid_kw,
            next_move=next_move, x_hat_next_degc=np.asarray(x_hat_next).tolist(),
            eps_tilde_0=eps_tilde[0].tolist(), eps_tilde_horizon=eps_tilde.tolist(),
            residual_prev=None if eps_prev is None else eps_prev.tolist(),
            model_name=model_name, model_version=model_version,
            solver=result.solver, solver_status=result.status,
            solve_time_s=result.solve_time_s if result.solve_time_s is not None
            else result.wall_time_s,
            solver_iterations=result.iterations, objective=result.objective,
            cost_terms=cost_terms, degraded=degraded,
        )
        return self._record_and_apply(req, record, gw_inputs)

    def _step_record(self, req: CycleRequest, meas: Measurement, **decision: Any) -> StepRecord:
        """Step k's record, built in this one place for a solved, held or released step: what
        the gateway measured at k and its local calendar (the building's time zone), with the
        cycle's ``decision`` (the move, the predicted state, model, solver, cost terms and
        degradations)."""
        local = meas.time_utc.astimezone(self.tz)
        return StepRecord(
            step=meas.step, time_utc=meas.time_utc, warmup=req.warmup,
            theta_degc=meas.theta_degc, e_bat_kwh=meas.e_bat_kwh,
            theta_air_degc=meas.theta_air_degc, p_dem_kw=meas.p_dem_kw,
            p_server_kw=meas.p_server_kw, p_pv_kw=meas.p_pv_kw,
            tod_h=local.hour + local.minute / 60 + local.second / 3600, dow=local.weekday(),
            delivered=None if meas.delivered is None else meas.delivered.model_dump(),
            **decision,
        )

    def _record_and_apply(self, req: CycleRequest, record: StepRecord,
                          gw_inputs: Inputs | None) -> CycleResult:
        """Record step k, then write its move (``None``: released, nothing is written)."""
        assert self.gateway is not None and self.recorder is not None
        k = record.step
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
        if gw_inputs is not None:
            self.gateway.put_inputs(req.simulation_id, gw_inputs)
        return CycleResult(run_id=req.run_id, step=k, replayed=False,
                           inputs=gw_inputs if gw_inputs is not None else _inputs_of(record),
                           record=record, degraded=list(record.degraded))

    # --- pieces --------------------------------------------------------------------------
    def _observe(self, simulation_id: str) -> tuple[Measurement, Forecast]:
        """Measurement and forecast of step k: one ``observation`` request where the gateway
        serves it, else the two requests of older gateways."""
        assert self.gateway is not None
        observe = getattr(self.gateway, "observation", None)
        if observe is not None:
            try:
                obs = observe(simulation_id, self.horizon)
                return obs.measurement, obs.forecast
            except NotFound:
                pass   # no such endpoint (an unknown simulation fails again just below)
        meas = self.gateway.measurements(simulation_id)
        return meas, self.gateway.forecast(simulation_id, self.horizon)

    def _fill_unread(self, meas: Measurement, fc: Forecast, prev: StepRecord | None,
                     degraded: list[str]) -> FilledMeasurement:
        """The measurement with its never-read points (null; their quality is not good, so
        nothing acts on them) filled for the record and the checks: a zone temperature and
        the battery energy with the previous plan's prediction for k (the description's
        initial state without one), a boundary value with the forecast for k. Delivered
        values stay null (the residual then uses the planned inputs)."""
        b, k = self.building, meas.step
        names = b.zone_names
        planned = prev is not None and prev.step == k - 1
        unread: list[str] = []
        used: list[str] = []
        theta: list[float] = []
        for i, v in enumerate(meas.theta_degc):
            if v is None:
                v = float(prev.x_hat_next_degc[i] if planned and prev is not None
                          else b.initial_state.theta_degc[i])
                unread.append(f"theta_degc[{names[i]}]")
            theta.append(v)
        e_bat = meas.e_bat_kwh
        if e_bat is None:
            e_bat = (battery_energy_next_kwh(prev.e_bat_kwh, prev.p_bat_kw, b.ocp.ts_h)
                     if planned and prev is not None else b.initial_state.e_bat_kwh)
            unread.append("e_bat_kwh")
        if unread:
            used.append("the previous plan's prediction" if planned else
                        "the description's initial state")
        boundary: dict[str, float] = {}
        for name in ("theta_air_degc", "p_dem_kw", "p_pv_kw"):
            value = getattr(meas, name)
            if value is None:
                value = float(getattr(fc, name)[0])
                unread.append(name)
            boundary[name] = value
        servers: list[float] = []
        for j, v in enumerate(meas.p_server_kw):
            if v is None:
                v = float(fc.p_server_kw[0][j])
                unread.append(f"p_server_kw[{names[b.server_idx[j]]}]")
            servers.append(v)
        n_state = sum(1 for n in unread if n.startswith(("theta_degc", "e_bat")))
        if len(unread) > n_state:
            used.append("the forecast for step k")
        if unread:
            degraded.append(f"unread_points: {', '.join(unread[:4])}"
                            f"{' …' if len(unread) > 4 else ''} never read; recorded as "
                            f"{' and '.join(used)}")
        # not validated again: the quality map still says which values were not read
        return FilledMeasurement.model_construct(
            **{**dict(meas), "theta_degc": theta, "e_bat_kwh": e_bat, "p_server_kw": servers,
               **boundary})

    @staticmethod
    def _not_good(meas: Measurement, names: list[str]) -> dict[str, Quality]:
        return {n: q for n in names if (q := meas.quality_of(n)) is not Quality.good}

    def _held_state(self, prev: StepRecord | None, k: int) -> tuple[np.ndarray, float, int] | None:
        """x̂(k|k−1), Ê(k|k−1) from the previous record while the lease of its plan lasts.

        The plan made at the last step j with a good state is held — re-solved from the state
        it predicted, which continues it — for the steps k with k − j < the lease in cycles;
        after that (or with no previous plan) None: release.
        """
        if prev is None or prev.step != k - 1 or prev.cost_terms.get(RELEASED_KEY):
            return None
        since = int(prev.cost_terms.get(HELD_SINCE_KEY, prev.step))
        if k - since >= self.hold_lease_cycles:
            return None
        e_next = battery_energy_next_kwh(prev.e_bat_kwh, prev.p_bat_kw, self.building.ocp.ts_h)
        return np.array(prev.x_hat_next_degc, float), float(e_next), since

    def _release(self, req: CycleRequest, meas: FilledMeasurement, fc: Forecast,
                 prev: StepRecord | None, bad: dict[str, Quality],
                 degraded: list[str]) -> CycleResult:
        """Record step k as released to local control; nothing is written to the gateway.

        The set-points' leases end at the gateway, whose fallbacks hand the plant to the site's
        own control. The record holds zero moves (nothing was commanded), the state as
        reported (flagged ``state_not_good``) and the month's peak carried on.
        """
        b, k = self.building, meas.step
        why = ("no previous plan to hold" if prev is None or prev.step != k - 1
               or prev.cost_terms.get(RELEASED_KEY) else
               f"the lease of the plan from step "
               f"{int(prev.cost_terms.get(HELD_SINCE_KEY, prev.step))} has ended")
        degraded.append(f"released_to_local_control: {_describe(bad)}; {why}; nothing written")
        n_b, n = len(b.building_idx), b.n_zones
        p_grid = float(grid_power_kw(b.plant, 0.0, 0.0, 0.0, fc.p_dem_kw[0], fc.p_pv_kw[0]))
        month_peak = (req.month_peak_kw if req.month_peak_kw is not None
                      else self._month_peak(prev, meas))
        x_hat = (prev.x_hat_next_degc if prev is not None and prev.step == k - 1
                 else list(meas.theta_degc))
        record = self._step_record(
            req, meas,
            q_heat_kw=[0.0] * n_b, q_cool_kw=[0.0] * n, p_bat_kw=0.0, p_chp_kw=0.0,
            p_grid_kw=p_grid,
            x_hat_next_degc=list(x_hat), eps_tilde_0=[0.0] * n, eps_tilde_horizon=None,
            residual_prev=None, model_name=req.model_name, model_version=None,
            solver=None, solver_status="released", solve_time_s=None, solver_iterations=None,
            objective=None,
            cost_terms={MONTH_PEAK_KEY: float(month_peak), STATE_NOT_GOOD_KEY: 1.0,
                        RELEASED_KEY: 1.0},
            degraded=degraded,
        )
        return self._record_and_apply(req, record, None)

    def _check_measurement(self, meas: FilledMeasurement) -> None:
        b = self.building
        if len(meas.theta_degc) != b.n_zones:
            raise InvalidInput(f"gateway measurement has {len(meas.theta_degc)} zone "
                               f"temperatures, the building {b.n_zones}")
        # the building's plausible ranges: what the datastore would refuse to record
        lo, hi = b.plausible.theta_zone_degc
        if not all(lo <= t <= hi for t in meas.theta_degc):
            raise InvalidInput(f"gateway measurement holds zone temperatures outside "
                               f"{lo:g}..{hi:g} °C")
        lo, hi = b.plausible.theta_air_degc
        if not lo <= meas.theta_air_degc <= hi:
            raise InvalidInput(f"gateway measurement holds an ambient temperature outside "
                               f"{lo:g}..{hi:g} °C")

    def _check_forecast(self, fc: Forecast, k: int) -> None:
        n = self.horizon
        if fc.start_step != k:
            raise Conflict(f"forecast starts at step {fc.start_step}, the cycle is at {k}")
        for name in ("theta_air_degc", "p_dem_kw", "p_pv_kw"):
            if len(getattr(fc, name)) != n:
                raise InvalidInput(f"forecast {name} has {len(getattr(fc, name))} values, need {n}")
        if any(p > 0 for p in fc.p_dem_kw) or any(p < 0 for p in fc.p_pv_kw):
            raise InvalidInput("forecast signs: P_dem must be ≤ 0 and P_pv ≥ 0 (DESIGN §2.2)")

    def _residual_prev(self, prev: StepRecord | None, meas: FilledMeasurement,
                       degraded: list[str], bundle: ModelBundle | None = None
                       ) -> np.ndarray | None:
        """ε(k−1) = x(k) − (A x(k−1) + B u(k−1) + S d(k−1)) with the delivered inputs (§5), with
        the run's model (``bundle``; None: the controller's own)."""
        if bundle is None:
            bundle = ModelBundle(None, self.building, self.model, self.q_other, self.pool)
        if prev is None or prev.cost_terms.get(STATE_NOT_GOOD_KEY):
            return None   # no residual from a state that was not good
        bad_delivered = [n for n, q in meas.quality.items()
                         if n.startswith(DELIVERED_PREFIX) and q.quality is not Quality.good]
        if meas.delivered is not None and bad_delivered:
            degraded.append(f"residual_planned_inputs: delivered values not good "
                            f"({', '.join(bad_delivered[:3])}{' …' if len(bad_delivered) > 3 else ''})")
            u = stack_inputs(np.array(prev.q_heat_kw), np.array(prev.q_cool_kw))
        elif meas.delivered is not None:
            u = stack_inputs(np.array(meas.delivered.q_heat_kw), np.array(meas.delivered.q_cool_kw))
        else:
            degraded.append("residual_planned_inputs: the gateway reported no delivered inputs")
            u = stack_inputs(np.array(prev.q_heat_kw), np.array(prev.q_cool_kw))
        d = stack_disturbances(prev.theta_air_degc, bundle.q_other)
        return residual(bundle.model, np.array(prev.theta_degc), np.array(meas.theta_degc), u, d)

    def _solve_with_oracle(self, req: CycleRequest, inputs: OcpInputs, prev: StepRecord | None,
                           solver: str, degraded: list[str]) -> tuple[OcpResult, np.ndarray, int]:
        """Solve with ε̃ = the twin's true residual along the plan (issue 17 item 4).

        The first plan is solved with step k−1's final ε̃ shifted by one step (its last row
        repeated), read from that step's record — so the cycle is the same whichever process
        serves it, or after a restart; at a run's first step (or after a step without an oracle
        ε̃) with ε̃ = 0. Every pass then asks the oracle along the plan the last solve made and
        solves again. Returns the last solve, its ε̃ and the passes done (0: the oracle failed,
        the plan of the first solve is used with its ε̃ guess, flagged).
        """
        assert self.oracle is not None
        k, n, zeros = req.step, self.horizon, np.zeros((self.horizon, self.building.n_zones))
        guess = zeros
        if (prev is not None and prev.step == k - 1 and prev.model_name == ORACLE_MODEL_NAME
                and prev.eps_tilde_horizon is not None):
            shifted = np.asarray(prev.eps_tilde_horizon, float)
            if shifted.shape == zeros.shape:
                guess = np.vstack([shifted[1:], shifted[-1:]])
        result, _ = self.pool.solve(replace(inputs, eps_tilde_k=guess), solver,
                                    self.time_limit_s)
        eps, passes = guess, 0
        for _ in range(req.oracle_passes):
            if not result.ok or result.plan is None:
                degraded.append(f"oracle_no_plan: the solve before pass {passes + 1} failed")
                break
            try:
                asked = np.asarray(self.oracle.residuals(
                    req.simulation_id, k, result.plan.q_heat_kw, result.plan.q_cool_kw), float)
            except EmsError as exc:
                _strict_unavailable(req, "twin", "the twin's residual oracle", exc)
                degraded.append(f"oracle_unavailable: {exc.code.value}: {exc.detail}; "
                                + ("ε̃ of the previous step, shifted" if passes == 0
                                   else f"ε̃ of pass {passes}"))
                break
            if asked.shape != (n, self.building.n_zones) or not np.all(np.isfinite(asked)):
                _strict_unavailable(req, "twin", "the twin's residual oracle", None,
                                    f"answered a shape {asked.shape} or non-finite values")
                degraded.append(f"oracle_bad_shape: got {asked.shape}, need "
                                f"{(n, self.building.n_zones)}; "
                                + ("ε̃ of the previous step, shifted" if passes == 0
                                   else f"ε̃ of pass {passes}"))
                break
            result, _ = self.pool.solve(replace(inputs, eps_tilde_k=asked), solver,
                                        self.time_limit_s)
            eps, passes = asked, passes + 1
        return result, eps, passes

    def _eps_tilde(self, req: CycleRequest, fc: Forecast,
                   degraded: list[str]) -> tuple[np.ndarray, int | None]:
        zeros = np.zeros((self.horizon, self.building.n_zones))
        if req.model_name is None:
            return zeros, None
        if self.estimator is None:
            _strict_unavailable(req, "estimator", "the estimator", None,
                                "is not configured at this controller")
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
            _strict_unavailable(req, "estimator", "the estimator", exc)
            degraded.append(f"estimator_unavailable: {exc.code.value}: {exc.detail}; ε̃ = 0")
            return zeros, None
        eps = np.asarray(pred.eps_k, float)
        if eps.shape != zeros.shape or not np.all(np.isfinite(eps)):
            _strict_unavailable(req, "estimator", "the estimator", None,
                                f"answered ε̃ of shape {eps.shape} or non-finite values, "
                                f"need {zeros.shape}")
            degraded.append(f"estimator_bad_shape: got {eps.shape}, need {zeros.shape}; ε̃ = 0")
            return zeros, None
        return eps, pred.version

    def _month_key(self, t: datetime) -> tuple[int, int]:
        local = t.astimezone(self.tz)
        return local.year, local.month

    def _month_peak(self, prev: StepRecord | None, meas: FilledMeasurement) -> float:
        """Highest import over this calendar month's (local) earlier steps [kW].

        Derived from the previous record (its peak before k−1 and the import over k−1:
        delivered if reported, else planned), so it survives restarts.
        """
        if prev is None or self._month_key(prev.time_utc) != self._month_key(meas.time_utc):
            return 0.0
        before = float(prev.cost_terms.get(MONTH_PEAK_KEY, 0.0))
        grid_good = meas.quality_of(DELIVERED_PREFIX + "p_grid_kw") is Quality.good
        imported = meas.delivered.p_grid_kw if meas.delivered is not None and grid_good \
            else None
        return max(before, float(prev.p_grid_kw if imported is None else imported), 0.0)

    def _fallback(self, prev: StepRecord | None, k: int, fc: Forecast, status: str,
                  error: str | None, degraded: list[str], theta_k: np.ndarray,
                  e_bat_k: float, model_building: Building) -> Move:
        """The move of a cycle whose solve failed: the previous plan's move for k, kept in the
        record of k−1 (so any controller process, or one restarted, applies the same), else
        the rule-based move."""
        reason = f"solver_failed: {status}" + (f" ({error})" if error else "")
        if prev is not None and prev.step == k - 1 and prev.next_move is not None:
            degraded.append(reason + "; applied the previous plan's next move")
            return rebalanced_move(self.building, prev.next_move, e_bat_k,
                                   fc.p_dem_kw[0], fc.p_pv_kw[0])
        degraded.append(reason + "; applied the rule-based fallback")
        return rule_based_move(model_building, theta_k, fc.p_dem_kw[0], fc.p_pv_kw[0])

    def _predict_next(self, meas: FilledMeasurement, move: Move, eps0: np.ndarray,
                      theta_k: np.ndarray, bundle: ModelBundle) -> np.ndarray:
        u = stack_inputs(np.array(move.q_heat_kw), np.array(move.q_cool_kw))
        d = stack_disturbances(meas.theta_air_degc, bundle.q_other)
        return predict_one_step(bundle.model, theta_k, u, d, eps0)


def _strict_unavailable(req: CycleRequest, service: str, what: str, exc: EmsError | None,
                        why: str | None = None) -> None:
    """In a strict cycle, the degradation about to be recorded is a 503 naming ``service``
    instead (nothing has been recorded or written yet); in any other cycle, nothing."""
    if not req.strict:
        return
    cause = why if exc is None else f"answered {exc.code.value}: {exc.detail}"
    extra = {"service": service} | ({} if exc is None else {"cause_code": exc.code.value})
    raise Unavailable(f"{what} {cause}; strict cycle of run {req.run_id} step {req.step}: "
                      "nothing recorded, send the step again", **extra)


def _describe(bad: dict[str, Quality], most: int = 4) -> str:
    """``theta_degc[a] stale, e_bat_kwh comm_fail, …`` for a degraded flag."""
    parts = [f"{n} {q.value}" for n, q in list(bad.items())[:most]]
    more = f" and {len(bad) - most} more" if len(bad) > most else ""
    return ", ".join(parts) + more + " not good"


def _inputs_of(record: StepRecord) -> Inputs:
    return Inputs(step=record.step, q_heat_kw=record.q_heat_kw, q_cool_kw=record.q_cool_kw,
                  p_bat_kw=record.p_bat_kw, p_chp_kw=record.p_chp_kw)
