"""Identification of the gray-box model's parameters from measured data (issue 17, DESIGN §2.2).

The MPC's model (``shared.model``) is built from the building description's parameters: zone
capacities C_i, conductances to ambient H_air,i and ground H_ground,i, couplings β_ij and the
mean server heat. For a real building they are not known; here they are fitted to data:

1. *one-step* least squares: the residuals ε(k) = x(k+1) − (A x(k) + B u(k) + S d(k)) of every
   training transition (DESIGN §5), with every parameter bounded to a factor of its nominal value
   (``BOUND_FACTORS``) and scaled by it, started from the nominal values (reproducible);
2. refined on the *multi-step* simulation error: from windows of the training weeks the model
   is simulated ``horizon`` steps (the OCP's horizon, 48) with the measured inputs and ambient
   temperature, and the errors at every lead time are the residuals.

The matrices always come from :func:`shared.model.discrete_model` of a :class:`Building` that
carries the trial parameters, and the steps from :func:`shared.model.predict_one_step`: the fit
uses the model's own equations, not a copy. Held-out weeks give one-step and ``horizon``-step
RMSE per zone for the nominal and the identified parameters.

The data (one row per step k, the *identification frame*; also the CSV format of
``ems identify --csv``, ``docs/identification.md``):

=====================  ==========================================================
``time_utc``           step k's time, ISO 8601 with offset (or UTC); a T_s grid
``theta_degc_i``       measured zone temperature x_i(k) [°C], every zone i = 1..n
``theta_air_degc``     measured ambient temperature θ_air(k) [°C]
``q_heat_kw_j``        heating applied over k → k+1 [kW], building zone j = 1..n_b
``q_cool_kw_i``        cooling applied over k → k+1 [kW, ≤ 0], every zone
``warmup``             optional bool; true rows start no transition
=====================  ==========================================================

Numbering follows the building description's zone order (as the datastore's columnar read);
missing values are empty. Pure functions on numpy/pandas; no I/O but text in and out.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import yaml
from scipy.optimize import OptimizeResult, least_squares
from threadpoolctl import threadpool_limits

from shared.building import Building, ZoneKind
from shared.errors import InvalidInput
from shared.model import (
    DiscreteModel,
    discrete_model,
    predict_one_step,
    q_other_kw,
    residual,
    stack_disturbances,
    stack_inputs,
)
from shared.schemas.controller import STATE_NOT_GOOD_KEY

BOUND_FACTORS = (0.2, 5.0)
"""A parameter may move within [0.2, 5] × its nominal value (physical: it stays > 0)."""
DEFAULT_STRIDE_STEPS = 8
"""Stage 2 simulates a window from every 8th training step (4 h): overlapping windows cover
every lead time of every step, at an eighth of the Jacobian's size."""
MAX_NFEV = 200
"""Function evaluations per stage (each one a Jacobian column counts as one)."""
SIGNIFICANT_DIGITS = 6
"""Identified values are rounded to this many digits before they are evaluated and written."""
IDENTIFIED_TAG = "+id."
"""Version suffix of an identified description: ``<base version>+id.<data hash>``."""


# --- the data ---------------------------------------------------------------------------------


def zone_columns(prefix: str, n: int) -> list[str]:
    """``[prefix_1, …, prefix_n]``: the numbered columns of a per-zone quantity."""
    return [f"{prefix}_{i}" for i in range(1, n + 1)]


def frame_columns(building: Building) -> list[str]:
    """The identification frame's required columns, in the order the exporter writes them."""
    n, n_b = building.n_zones, len(building.building_idx)
    return ["time_utc", *zone_columns("theta_degc", n), "theta_air_degc",
            *zone_columns("q_heat_kw", n_b), *zone_columns("q_cool_kw", n)]


@dataclass(frozen=True)
class Series:
    """Measured data on a regular T_s grid (missing steps are NaN rows).

    Row k holds x(k), θ_air(k) and the inputs u(k) applied over k → k+1.
    """

    time_utc: pd.DatetimeIndex
    theta_degc: np.ndarray       # (T, n)
    theta_air_degc: np.ndarray   # (T,)
    u_kw: np.ndarray             # (T, n_u): [Q_heat of the building zones, Q_cool of all]
    warmup: np.ndarray           # (T,) bool

    def __len__(self) -> int:
        return len(self.time_utc)

    def transition_ok(self) -> np.ndarray:
        """(T,) bool: k → k+1 is usable (both states, the inputs and θ_air(k) finite)."""
        ok = np.zeros(len(self), bool)
        if len(self) < 2:
            return ok
        fin_x = np.isfinite(self.theta_degc).all(axis=1)
        ok[:-1] = (fin_x[:-1] & fin_x[1:] & np.isfinite(self.u_kw[:-1]).all(axis=1)
                   & np.isfinite(self.theta_air_degc[:-1]) & ~self.warmup[:-1])
        return ok

    def fingerprint(self) -> str:
        """SHA-256 of the numbers (and times) the fit sees."""
        h = hashlib.sha256()
        h.update(self.time_utc.asi8.tobytes())
        for a in (self.theta_degc, self.theta_air_degc, self.u_kw, self.warmup):
            h.update(np.ascontiguousarray(a, dtype=float).tobytes())
        return h.hexdigest()


def series_from_frame(frame: pd.DataFrame, building: Building) -> Series:
    """Check an identification frame (module docstring) and put it on the T_s grid."""
    missing = [c for c in frame_columns(building) if c not in frame.columns]
    if missing:
        raise InvalidInput(f"identification data lacks columns: {', '.join(missing[:6])}"
                           + (" …" if len(missing) > 6 else ""))
    if frame.empty:
        raise InvalidInput("identification data has no rows")
    try:
        times = pd.to_datetime(frame["time_utc"], utc=True, format="ISO8601")
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"time_utc: not ISO 8601 times ({exc})") from None
    if times.isna().any():
        raise InvalidInput("time_utc: a row has no time")
    if times.duplicated().any():
        raise InvalidInput(f"time_utc: {times[times.duplicated()].iloc[0]} appears twice")
    step = pd.Timedelta(seconds=building.ocp.ts_s)
    t0 = times.min()
    offsets = (times - t0) / step
    if not np.allclose(offsets, np.round(offsets), rtol=0, atol=1e-9):
        raise InvalidInput(f"time_utc: rows are not on a {building.ocp.ts_s} s grid")
    n, n_b = building.n_zones, len(building.building_idx)
    numeric = frame_columns(building)[1:]
    try:
        values = frame[numeric].apply(pd.to_numeric, errors="raise").to_numpy(float)
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"identification data: a value is not a number ({exc})") from None
    if np.isinf(values).any():
        raise InvalidInput("identification data holds an infinite value")
    pos = np.round(offsets.to_numpy(float)).astype(np.int64)
    grid = np.full((int(pos.max()) + 1, values.shape[1]), np.nan)
    grid[pos] = values
    warm = np.zeros(grid.shape[0], bool)
    if "warmup" in frame.columns:
        flags = frame["warmup"].map(_flag).to_numpy(bool)
        warm[pos] = flags
    index = pd.date_range(t0, periods=grid.shape[0], freq=step)
    theta = grid[:, :n]
    theta_air = grid[:, n]
    q_heat = grid[:, n + 1:n + 1 + n_b]
    q_cool = grid[:, n + 1 + n_b:]
    return Series(time_utc=index, theta_degc=theta, theta_air_degc=theta_air,
                  u_kw=stack_inputs(q_heat, q_cool), warmup=warm)


def _flag(value: Any) -> bool:
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("true", "1", "yes"):
            return True
        if text in ("false", "0", "no", ""):
            return False
        raise InvalidInput(f"warmup: {value!r} is not true or false")
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return False
    return bool(value)


RUN_FIELDS = ("step", "time_utc", "warmup", "theta_degc", "theta_air_degc", "q_heat_kw",
              "q_cool_kw", "delivered", "cost_terms", "degraded")
"""The datastore's columnar fields (``GET /runs/{id}/columns``) an identification reads."""
PLANNED_INPUTS_FLAG = "residual_planned_inputs"
"""Degradation flag of a record whose delivered inputs were not good: the controller formed
ε(k−1) from the planned inputs, and so does the identification."""


def frame_from_run_columns(columns: pd.DataFrame, building: Building) -> pd.DataFrame:
    """A run's columnar read (``RUN_FIELDS``) as an identification frame.

    A record at step k holds what the plant delivered over k−1 → k; the frame's row k holds
    the inputs applied over k → k+1, so those come from the record k+1, and from the plan of
    record k where record k+1 is missing, has no delivered values or flags them as not good
    (as the controller's residual ε(k) does, DESIGN §5). A state flagged not good is NaN.
    """
    n, n_b = building.n_zones, len(building.building_idx)
    if "step" not in columns.columns or columns.empty:
        raise InvalidInput("the run has no recorded steps")
    raw = columns.sort_values("step").reset_index(drop=True)
    steps = raw["step"].to_numpy(np.int64)
    out = pd.DataFrame({"time_utc": pd.to_datetime(raw["time_utc"], utc=True)})
    theta = _matrix(raw, "theta_degc", n)
    bad = np.array([_cost_flag(v, STATE_NOT_GOOD_KEY) for v in raw.get(
        "cost_terms", pd.Series([None] * len(raw)))], bool)
    theta[bad] = np.nan
    out[zone_columns("theta_degc", n)] = theta
    out["theta_air_degc"] = raw["theta_air_degc"].to_numpy(float)
    planned = np.hstack([_matrix(raw, "q_heat_kw", n_b), _matrix(raw, "q_cool_kw", n)])
    delivered = np.hstack([_matrix(raw, "delivered_q_heat_kw", n_b),
                           _matrix(raw, "delivered_q_cool_kw", n)])
    planned_flag = np.array([_has_flag(v, PLANNED_INPUTS_FLAG) for v in raw.get(
        "degraded", pd.Series([None] * len(raw)))], bool)
    applied = planned.copy()
    nxt = np.flatnonzero(np.diff(steps) == 1)       # rows k whose record k+1 exists
    use = nxt[np.isfinite(delivered[nxt + 1]).all(axis=1) & ~planned_flag[nxt + 1]]
    applied[use] = delivered[use + 1]
    out[zone_columns("q_heat_kw", n_b)] = applied[:, :n_b]
    out[zone_columns("q_cool_kw", n)] = applied[:, n_b:]
    out["warmup"] = raw["warmup"].to_numpy(bool) if "warmup" in raw.columns else False
    return out


def _matrix(frame: pd.DataFrame, prefix: str, width: int) -> np.ndarray:
    cols = zone_columns(prefix, width)
    if not all(c in frame.columns for c in cols):
        return np.full((len(frame), width), np.nan)
    return frame[cols].to_numpy(float, copy=True)   # Arrow-backed reads are read-only


def _cost_flag(value: Any, key: str) -> bool:
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            return False
    return isinstance(value, dict) and bool(value.get(key))


def _has_flag(value: Any, flag: str) -> bool:
    if value is None or isinstance(value, float):
        return False
    items = value.split(";") if isinstance(value, str) else list(value)
    return any(str(item).split(":", 1)[0].strip() == flag for item in items)


def write_csv(frame: pd.DataFrame, path: Any) -> None:
    """An identification frame as CSV: ISO 8601 times, floats to full precision, empty where
    missing (what :func:`read_csv` reads back to the same numbers)."""
    out = frame.assign(time_utc=pd.to_datetime(frame["time_utc"], utc=True).map(
        lambda t: t.isoformat()))
    out.to_csv(path, index=False, float_format="%.17g")


def read_csv(path: Any, building: Building) -> Series:
    """An identification CSV (``docs/identification.md``) as a :class:`Series`."""
    try:
        frame = pd.read_csv(path)
    except (ValueError, pd.errors.ParserError) as exc:
        raise InvalidInput(f"{path}: not a readable CSV ({exc})") from None
    return series_from_frame(frame, building)


# --- periods ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Period:
    """The half-open time range [start_utc, end_utc)."""

    start_utc: pd.Timestamp
    end_utc: pd.Timestamp

    def overlaps(self, other: Period) -> bool:
        return self.start_utc < other.end_utc and other.start_utc < self.end_utc

    def as_json(self) -> dict[str, str]:
        return {"start_utc": self.start_utc.isoformat(), "end_utc": self.end_utc.isoformat()}


def parse_period(text: str, timezone: str) -> Period:
    """``START..END`` (ISO dates or times; without an offset in ``timezone``), END exclusive."""
    parts = text.split("..")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise InvalidInput(f"period {text!r}: give START..END, e.g. 2023-01-01..2023-01-29")
    ends = []
    for part in parts:
        try:
            t = datetime.fromisoformat(part.strip())
        except ValueError:
            raise InvalidInput(f"period {text!r}: {part!r} is not an ISO date or time") from None
        if t.tzinfo is None:
            t = t.replace(tzinfo=ZoneInfo(timezone))
        ends.append(pd.Timestamp(t).tz_convert("UTC"))
    if ends[1] <= ends[0]:
        raise InvalidInput(f"period {text!r}: END must come after START")
    return Period(ends[0], ends[1])


# --- the parameters ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Parameter:
    """One fitted number of the building description.

    ``field`` is the Zone or Coupling field; ``target`` the zone name or the coupling's index.
    """

    name: str
    field: str
    target: str | int
    nominal: float


def parameters_of(building: Building) -> list[Parameter]:
    """The gray-box parameters to fit: C, H_air, H_ground of every zone, the servers' mean heat,
    every coupling β. A parameter whose nominal value is 0 (a server room's ground contact) is
    held at 0: a factor bound cannot move it, and the description says it is absent."""
    out: list[Parameter] = []
    fields = ["c_th_kwh_per_k", "h_air_kw_per_k", "h_ground_kw_per_k", "server_mean_kw"]
    for f in fields:
        for z in building.zones:
            value = float(getattr(z, f))
            if f == "server_mean_kw" and z.kind is not ZoneKind.server:
                continue
            if value > 0:
                out.append(Parameter(f"{f}[{z.name}]", f, z.name, value))
    for i, c in enumerate(building.couplings):
        out.append(Parameter(f"beta_kw_per_k[{c.a}|{c.b}]", "beta_kw_per_k", i, c.beta_kw_per_k))
    return out


def with_parameters(building: Building, params: Sequence[Parameter],
                    values: np.ndarray) -> Building:
    """The description with ``values`` in place of the parameters' (validated afresh)."""
    data = building.model_dump(mode="python")
    zones = {z["name"]: z for z in data["zones"]}
    for p, v in zip(params, values, strict=True):
        if p.field == "beta_kw_per_k":
            data["couplings"][int(p.target)]["beta_kw_per_k"] = float(v)
        else:
            zones[str(p.target)][p.field] = float(v)
    return Building.model_validate(data)


def _round_sig(values: np.ndarray, digits: int = SIGNIFICANT_DIGITS) -> np.ndarray:
    return np.array([float(f"{v:.{digits}g}") for v in values])


# --- errors of a parameter set ------------------------------------------------------------------


@dataclass(frozen=True)
class _Evaluator:
    """Errors of the model of a trial parameter vector on one data series."""

    building: Building
    params: tuple[Parameter, ...]
    series: Series

    def model(self, values: np.ndarray) -> tuple[DiscreteModel, np.ndarray]:
        b = with_parameters(self.building, self.params, values)
        return discrete_model(b), q_other_kw(b, b.ocp.theta_ground_mean_degc)

    def one_step_errors(self, values: np.ndarray, ks: np.ndarray) -> np.ndarray:
        """(len(ks), n) ε(k) of the transitions ``ks`` [K]."""
        model, q_other = self.model(values)
        s = self.series
        d = stack_disturbances(s.theta_air_degc[ks], q_other)
        return residual(model, s.theta_degc[ks], s.theta_degc[ks + 1], s.u_kw[ks], d)

    def horizon_errors(self, values: np.ndarray, starts: np.ndarray, horizon: int) -> np.ndarray:
        """(len(starts), horizon, n): x(k+m) − x̂(m|k) for m = 1..horizon, the model simulated
        from the measured x(k) with the measured inputs and ambient temperature [K]."""
        model, q_other = self.model(values)
        s = self.series
        x = s.theta_degc[starts]
        out = np.empty((len(starts), horizon, s.theta_degc.shape[1]))
        for m in range(horizon):
            k = starts + m
            d = stack_disturbances(s.theta_air_degc[k], q_other)
            x = predict_one_step(model, x, s.u_kw[k], d)
            out[:, m] = s.theta_degc[k + 1] - x
        return out


def transitions_in(series: Series, period: Period) -> np.ndarray:
    """Indices k of the usable transitions with k and k+1 inside ``period``."""
    t = series.time_utc
    step = t[1] - t[0] if len(t) > 1 else pd.Timedelta(0)
    inside = np.asarray((t >= period.start_utc) & (t + step <= period.end_utc))
    return np.flatnonzero(series.transition_ok() & inside)


def windows_in(series: Series, period: Period, horizon: int, stride: int = 1) -> np.ndarray:
    """Starts k of the ``horizon``-step windows that lie in ``period`` with every transition
    usable; every ``stride``-th of them (counted from the first)."""
    ok = np.zeros(len(series) + 1, int)
    ok[1:] = np.cumsum(np.isin(np.arange(len(series)), transitions_in(series, period)))
    starts = np.arange(max(len(series) - horizon, 0))
    full = ok[starts + horizon] - ok[starts] == horizon
    return starts[full][::stride]


def _rmse(errors: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    return np.sqrt(np.mean(errors ** 2, axis=axes)) if errors.size else np.full(
        errors.shape[-1], np.nan)


# --- the fit ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageResult:
    """One least-squares stage: its objective (½ Σ r²), evaluations, status and RMSE [K]."""

    name: str
    cost_start: float
    cost: float
    nfev: int
    status: int
    message: str
    rmse_k: float

    def as_json(self) -> dict[str, Any]:
        return {"cost_start": self.cost_start, "cost": self.cost, "nfev": self.nfev,
                "status": self.status, "message": self.message, "rmse_k": self.rmse_k}


@dataclass(frozen=True)
class ZoneErrors:
    """Validation RMSE of one zone [K]: one step ahead and over the horizon (every lead time
    1..H pooled), for the nominal and the identified parameters."""

    zone: str
    one_step_nominal_k: float
    one_step_identified_k: float
    horizon_nominal_k: float
    horizon_identified_k: float


@dataclass(frozen=True)
class Validation:
    period: Period
    horizon: int
    transitions: int
    windows: int
    zones: list[ZoneErrors]

    def weighted(self, weights: np.ndarray) -> dict[str, float]:
        """Σ w_i RMSE_i with the metric weights w_i = C_i / Σ C_j (DESIGN §6)."""
        cols = ("one_step_nominal_k", "one_step_identified_k", "horizon_nominal_k",
                "horizon_identified_k")
        return {c: float(sum(w * getattr(z, c) for w, z in zip(weights, self.zones,
                                                               strict=True))) for c in cols}


@dataclass(frozen=True)
class Identification:
    """The outcome of :func:`identify`."""

    nominal: Building
    identified: Building
    params: list[Parameter]
    values: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    train: Period
    train_transitions: int
    train_windows: int
    stages: list[StageResult]
    validation: Validation
    data_sha256: str
    horizon: int
    stride: int

    def parameters_json(self) -> dict[str, dict[str, Any]]:
        out = {}
        for p, v, lo, hi in zip(self.params, self.values, self.lower, self.upper, strict=True):
            out[p.name] = {"nominal": p.nominal, "identified": float(v),
                           "ratio": float(v / p.nominal),
                           "at_bound": bool(np.isclose(v, lo, rtol=1e-3)
                                            or np.isclose(v, hi, rtol=1e-3))}
        return out

    def summary_json(self) -> dict[str, Any]:
        """Everything a reader of the fit needs: periods, stages, parameters, validation."""
        val = self.validation
        return {
            "base_building": {"name": self.nominal.name, "version": self.nominal.version,
                              "fingerprint": self.nominal.fingerprint()},
            "building": {"name": self.identified.name, "version": self.identified.version},
            "data_sha256": self.data_sha256,
            "train": {**self.train.as_json(), "transitions": self.train_transitions,
                      "windows": self.train_windows, "window_stride_steps": self.stride},
            "validate": {**val.period.as_json(), "transitions": val.transitions,
                         "windows": val.windows},
            "horizon_steps": self.horizon,
            "bound_factors": list(BOUND_FACTORS),
            "stages": {s.name: s.as_json() for s in self.stages},
            "parameters": self.parameters_json(),
            "validation_rmse_k": {
                "zones": {z.zone: {"one_step": {"nominal": z.one_step_nominal_k,
                                                "identified": z.one_step_identified_k},
                                   "horizon": {"nominal": z.horizon_nominal_k,
                                               "identified": z.horizon_identified_k}}
                          for z in val.zones},
                "weighted": val.weighted(self.nominal.metric_weights),
            },
        }


def _stage(name: str, fun: Any, x0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
           scale: np.ndarray, max_nfev: int) -> tuple[np.ndarray, StageResult]:
    r0 = fun(x0)
    res: OptimizeResult = least_squares(fun, x0, bounds=(lower, upper), x_scale=scale,
                                        method="trf", max_nfev=max_nfev)
    rmse = float(np.sqrt(np.mean(res.fun ** 2))) if res.fun.size else float("nan")
    return res.x, StageResult(name=name, cost_start=float(0.5 * r0 @ r0), cost=float(res.cost),
                              nfev=int(res.nfev), status=int(res.status),
                              message=str(res.message), rmse_k=rmse)


def identify(
    series: Series,
    building: Building,
    train: Period,
    validate: Period,
    *,
    horizon: int | None = None,
    stride: int = DEFAULT_STRIDE_STEPS,
    bound_factors: tuple[float, float] = BOUND_FACTORS,
    max_nfev: int = MAX_NFEV,
    multi_step: bool = True,
) -> Identification:
    """Fit the gray-box parameters on ``train`` and validate them on ``validate`` (module doc).

    ``horizon`` defaults to the OCP's (``building.ocp.horizon_steps``). ``multi_step=False``
    stops after the one-step stage.
    """
    # The matrices are small (9 zones): BLAS threads only contend, on a shared machine badly
    # (a 36-column SVD took 0.7 s with two busy cores, 10 ms on one thread).
    with threadpool_limits(limits=1):
        return _identify(series, building, train, validate, horizon=horizon, stride=stride,
                         bound_factors=bound_factors, max_nfev=max_nfev, multi_step=multi_step)


def _identify(series: Series, building: Building, train: Period, validate: Period, *,
              horizon: int | None, stride: int, bound_factors: tuple[float, float],
              max_nfev: int, multi_step: bool) -> Identification:
    if train.overlaps(validate):
        raise InvalidInput("the training and validation periods overlap: validate on held-out "
                           "data")
    lo_f, hi_f = bound_factors
    if not 0 < lo_f <= 1 <= hi_f:
        raise InvalidInput("bound factors must satisfy 0 < low ≤ 1 ≤ high")
    h = int(horizon or building.ocp.horizon_steps)
    params = parameters_of(building)
    nominal = np.array([p.nominal for p in params])
    lower, upper = nominal * lo_f, nominal * hi_f
    ev = _Evaluator(building, tuple(params), series)
    ks = transitions_in(series, train)
    if len(ks) < 2 * len(params):
        raise InvalidInput(f"the training period holds {len(ks)} usable transitions; "
                           f"fitting {len(params)} parameters needs at least {2 * len(params)}")
    stages: list[StageResult] = []
    values, st = _stage("one_step", lambda v: ev.one_step_errors(v, ks).ravel(), nominal,
                        lower, upper, nominal, max_nfev)
    stages.append(st)
    starts = windows_in(series, train, h, stride)
    if multi_step and len(starts) > 0:
        # Errors of a window grow with the lead time, so the longer leads dominate: that is the
        # point of this stage (the MPC uses all 48), and the one-step stage fixed the short ones.
        values, st = _stage("multi_step", lambda v: ev.horizon_errors(v, starts, h).ravel(),
                            values, lower, upper, nominal, max_nfev)
        stages.append(st)
    values = np.clip(_round_sig(values), lower, upper)
    identified = with_parameters(building, params, values)
    validation = validate_parameters(series, building, identified, validate, h)
    data_hash = series.fingerprint()
    base_version = building.version.split(IDENTIFIED_TAG)[0]
    identified = identified.model_copy(update={"version": f"{base_version}{IDENTIFIED_TAG}"
                                                          f"{data_hash[:12]}"})
    return Identification(nominal=building, identified=identified, params=params, values=values,
                          lower=lower, upper=upper, train=train, train_transitions=len(ks),
                          train_windows=len(starts), stages=stages, validation=validation,
                          data_sha256=data_hash, horizon=h, stride=stride)


def validate_parameters(series: Series, nominal: Building, identified: Building,
                        period: Period, horizon: int) -> Validation:
    """One-step and ``horizon``-step RMSE per zone on ``period``, for both descriptions."""
    ks = transitions_in(series, period)
    starts = windows_in(series, period, horizon)
    if len(ks) == 0:
        raise InvalidInput("the validation period holds no usable transition")
    per: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for label, b in (("nominal", nominal), ("identified", identified)):
        params = parameters_of(b)
        ev = _Evaluator(b, tuple(params), series)
        vals = np.array([p.nominal for p in params])
        one = _rmse(ev.one_step_errors(vals, ks), (0,))
        hor = _rmse(ev.horizon_errors(vals, starts, horizon), (0, 1))
        per[label] = (one, hor)
    zones = [ZoneErrors(zone=name, one_step_nominal_k=float(per["nominal"][0][i]),
                        one_step_identified_k=float(per["identified"][0][i]),
                        horizon_nominal_k=float(per["nominal"][1][i]),
                        horizon_identified_k=float(per["identified"][1][i]))
             for i, name in enumerate(nominal.zone_names)]
    return Validation(period=period, horizon=horizon, transitions=len(ks), windows=len(starts),
                      zones=zones)


# --- the new building description ----------------------------------------------------------------


def with_provenance(result: Identification, source: dict[str, Any], code_version: str,
                    created_utc: datetime | None = None) -> Building:
    """The identified description with its provenance block: the data's source and hash, the
    periods, the fit statistics, the code version."""
    created = (created_utc or datetime.now(UTC)).isoformat()
    provenance = {"method": "ems identify (services.orchestrator.run.identify): bounded least squares on one-step "
                            "residuals, refined on multi-step simulation error",
                  "created_utc": created, "code_version": code_version, "source": source,
                  **result.summary_json()}
    return result.identified.model_copy(update={"provenance": _plain(provenance)})


def _plain(value: Any) -> Any:
    """JSON-like data of builtin types only (yaml.safe_dump writes no numpy scalars)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def building_yaml(building: Building) -> str:
    """The description as YAML, loadable by :func:`shared.building.load_building`."""
    head = (f"# resEMS building description {building.name} {building.version}"
            + (" — identified from data, see provenance" if building.provenance else "") + "\n")
    body = yaml.safe_dump(_plain(building.model_dump(mode="json")), sort_keys=False,
                          allow_unicode=True, width=100)
    return head + body
