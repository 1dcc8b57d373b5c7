"""Training of the two residual regressors from datastore rows (DESIGN §5, §6).

Pure functions on arrays and schemas: resolving selections into absolute windows, turning a
``TrainingData`` answer into feature matrices and targets, the data fingerprint, the
chronological hold-out split, and fitting + scoring both zone groups. No I/O.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass
from datetime import datetime
from typing import Literal
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd

from services.estimator.regressors import FittedRegressor, fit_regressor
from shared.building import Building
from shared.errors import EmptySelection, InvalidInput
from shared.features import server_feature_name
from shared.schemas.base import TIME_MIN_UTC
from shared.schemas.datastore import TrainingData
from shared.schemas.estimator import (
    BUILDING_FEATURES,
    RegressorSpec,
    Selection,
    TrainRequest,
)

log = logging.getLogger("resems.estimator")

KEY_COLUMNS = ("run_id", "step", "time_utc")


def eps_column(i: int) -> str:
    """Target column of zone i (0-based) in ``TrainingData``: ``eps_<i+1>``."""
    return f"eps_{i + 1}"


def building_features(building: Building) -> list[str]:
    """Features of the building-zone regressor (DESIGN §5)."""
    return list(BUILDING_FEATURES)


def server_features(building: Building) -> list[str]:
    """Features of the server-zone regressor: P_dem, θ_air and one load per server zone."""
    return ["p_dem_kw", "theta_air_degc"] + [server_feature_name(j)
                                              for j in range(len(building.server_idx))]


Group = Literal["building", "server"]


def group_layout(building: Building) -> dict[Group, tuple[list[str], list[int]]]:
    """group → (feature names, 0-based target zone indices), from the description."""
    return {
        "building": (building_features(building), [int(i) for i in building.building_idx]),
        "server": (server_features(building), [int(i) for i in building.server_idx]),
    }


# ----------------------------------------------------------------------------- selections


def resolve_selections(selections: list[Selection], as_of: datetime | None,
                       timezone: str) -> list[Selection]:
    """Absolute half-open windows [start, end) for each selection (DESIGN §6 S1–S5).

    A selection with ``last_months = N`` is intersected with [as_of − N calendar months,
    as_of), months counted in local time (as_of 1 March 00:00 local, N = 12 → from 1 March of
    the previous year 00:00 local; a day past the month's end is clipped to it). A selection
    without ``last_months`` keeps its own window: ``as_of`` does not cut it, so S5 can train
    on the whole S0 run of the year it is about to re-simulate.
    """
    tz = ZoneInfo(timezone)
    out = []
    for sel in selections:
        start, end = sel.start_utc, sel.end_utc
        if sel.last_months:
            if as_of is None:
                raise InvalidInput("a selection with last_months needs as_of")
            local = pd.Timestamp(as_of).tz_convert(tz)
            ws = (local - pd.DateOffset(months=sel.last_months)).tz_convert("UTC").to_pydatetime()
            if ws < TIME_MIN_UTC:   # the window would hold times no API takes
                raise InvalidInput(
                    f"selection of run {sel.run_id!r}: {sel.last_months} months before as_of "
                    f"{as_of.isoformat()} is {ws.isoformat()}, before the earliest time the API "
                    f"takes ({TIME_MIN_UTC.isoformat()})", field="selections.last_months",
                    run_id=sel.run_id)
            start = ws if start is None else max(start, ws)
            end = as_of if end is None else min(end, as_of)
        out.append(Selection(run_id=sel.run_id, start_utc=start, end_utc=end))
    return out


# -------------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class Dataset:
    """Training rows sorted by (time, run, step); targets ``eps`` are (rows × zones) [K]."""

    run_id: np.ndarray
    step: np.ndarray
    time_ns: np.ndarray
    features: dict[str, np.ndarray]
    eps: np.ndarray

    @property
    def n_rows(self) -> int:
        return int(self.step.size)

    def take(self, idx: np.ndarray) -> Dataset:
        return Dataset(self.run_id[idx], self.step[idx], self.time_ns[idx],
                       {k: v[idx] for k, v in self.features.items()}, self.eps[idx])

    def matrix(self, names: list[str]) -> np.ndarray:
        return np.column_stack([self.features[n] for n in names])


def dataset_from_training_data(data: TrainingData, building: Building) -> tuple[Dataset, int]:
    """Rows of a ``TrainingData`` answer as arrays; returns (dataset, rows dropped as non-finite).

    Missing columns are the datastore's fault, not the caller's, but still a clear error.
    """
    cols = data.columns
    layout = group_layout(building)
    needed = list(KEY_COLUMNS) + sorted({f for feats, _ in layout.values() for f in feats})
    needed += [eps_column(i) for i in range(building.n_zones)]
    if data.n_rows == 0 or not any(len(v) for v in cols.values()):
        return _empty_dataset(needed, building), 0  # an empty answer may omit columns
    missing = [c for c in needed if c not in cols]
    if missing:
        raise InvalidInput(f"training data lack columns {missing}")
    lengths = {len(cols[c]) for c in needed}
    if len(lengths) != 1:
        raise InvalidInput(f"training data columns differ in length: {sorted(lengths)}")
    n = lengths.pop()
    if n == 0:
        return _empty_dataset(needed, building), 0
    try:
        run_id = np.asarray([str(r) for r in cols["run_id"]], dtype=object)
        step = np.asarray(cols["step"], dtype=np.int64)
        times = pd.to_datetime(pd.Series(cols["time_utc"]), utc=True)
        time_ns = times.to_numpy(dtype="datetime64[ns]").astype(np.int64)
        feats = {c: np.asarray(cols[c], dtype=float) for c in needed[3:] if not c.startswith("eps_")}
        eps = np.column_stack([np.asarray(cols[eps_column(i)], dtype=float)
                               for i in range(building.n_zones)])
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"training data are malformed: {exc}") from exc
    finite = np.isfinite(eps).all(axis=1)
    for v in feats.values():
        finite &= np.isfinite(v)
    ds = Dataset(run_id, step, time_ns, feats, eps).take(np.flatnonzero(finite))
    return ds, int(n - finite.sum())


def _empty_dataset(needed: list[str], building: Building) -> Dataset:
    feats = {c: np.zeros(0) for c in needed[3:] if not c.startswith("eps_")}
    return Dataset(np.zeros(0, dtype=object), np.zeros(0, np.int64), np.zeros(0, np.int64),
                   feats, np.zeros((0, building.n_zones)))


def _to_ns(t: datetime | None, default: int) -> int:
    return default if t is None else int(pd.Timestamp(t).value)


def select_rows(ds: Dataset, resolved: list[Selection]) -> Dataset:
    """Rows inside any resolved window of their run, each (run, step) once, sorted by time.

    Every selection must contribute at least one row: a window that selects nothing (a run
    that does not exist, a window before the run started) is an ``EmptySelection``, not a
    silently smaller training set.
    """
    keep = np.zeros(ds.n_rows, bool)
    lo, hi = np.iinfo(np.int64).min, np.iinfo(np.int64).max
    for sel in resolved:
        m = ((ds.run_id == sel.run_id) & (ds.time_ns >= _to_ns(sel.start_utc, lo))
             & (ds.time_ns < _to_ns(sel.end_utc, hi)))
        if not m.any():
            raise EmptySelection(
                f"selection of run {sel.run_id!r} from {sel.start_utc} to {sel.end_utc} "
                "holds no training rows",
                selection=sel.model_dump(mode="json"),
            )
        keep |= m
    idx = np.flatnonzero(keep)
    sub = ds.take(idx)
    # dedupe on (run, step), then sort chronologically (the hold-out is the newest tail)
    keys = pd.DataFrame({"run": sub.run_id, "step": sub.step, "t": sub.time_ns})
    first = ~keys.duplicated(subset=["run", "step"], keep="first").to_numpy()
    keys = keys[first]
    order = keys.sort_values(["t", "run", "step"], kind="stable").index.to_numpy()
    return sub.take(order)


def data_fingerprint(ds: Dataset, feature_names: list[str]) -> str:
    """sha256 of the exact rows trained on: keys, features (in order) and targets."""
    h = hashlib.sha256()
    h.update("\x1f".join(map(str, ds.run_id.tolist())).encode())
    h.update(np.ascontiguousarray(ds.step, "<i8").tobytes())
    h.update(np.ascontiguousarray(ds.time_ns, "<i8").tobytes())
    for name in feature_names:
        h.update(name.encode())
        h.update(np.ascontiguousarray(ds.features[name], "<f8").tobytes())
    h.update(np.ascontiguousarray(ds.eps, "<f8").tobytes())
    return h.hexdigest()


def holdout_split(n_rows: int, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Chronological split of sorted rows: the newest ``fraction`` is held out.

    Residuals are autocorrelated, so a random split would score the model on neighbours of
    its training rows; the tail mimics using the model on data it has not seen yet.
    """
    n_hold = int(np.floor(n_rows * fraction))
    if n_hold > 0 and n_rows - n_hold < 2:
        n_hold = 0  # too few rows to hold any out
    cut = n_rows - n_hold
    return np.arange(cut), np.arange(cut, n_rows)


def mae_per_zone(y_true: np.ndarray, y_pred: np.ndarray) -> list[float]:
    return [float(v) for v in np.mean(np.abs(y_true - y_pred), axis=0)]


# ------------------------------------------------------------------------------- training


@dataclass
class TrainedGroup:
    group: Group
    spec: RegressorSpec
    features: list[str]
    zone_idx: list[int]
    regressor: FittedRegressor
    train_mae_k: list[float]
    holdout_mae_k: list[float] | None
    fit_time_s: float


def train_groups(ds: Dataset, request: TrainRequest, building: Building, *,
                 nthread: int = 1) -> tuple[list[TrainedGroup], int, int]:
    """Fit both regressors; returns (groups, rows fitted for the hold-out score, rows held out).

    With a hold-out, each regressor is fitted on the older rows and scored on the newest;
    with ``refit_full`` the served regressor is then refitted on every row (the hold-out
    error is then that of the same recipe on less data — the honest estimate available).
    """
    if ds.n_rows < 2:
        raise EmptySelection(f"the selections hold {ds.n_rows} usable row(s); at least 2 needed")
    train_idx, hold_idx = holdout_split(ds.n_rows, request.holdout_fraction)
    specs = {"building": request.building, "server": request.server}
    out = []
    for group, (feats, zones) in group_layout(building).items():
        if not zones:
            continue
        spec = specs[group]
        X = ds.matrix(feats)
        Y = ds.eps[:, zones]
        t0 = time.perf_counter()
        reg = fit_regressor(spec, X[train_idx], Y[train_idx], seed=request.seed, nthread=nthread)
        holdout = None
        if hold_idx.size:
            holdout = mae_per_zone(Y[hold_idx], reg.predict(X[hold_idx]))
            if request.refit_full:
                reg = fit_regressor(spec, X, Y, seed=request.seed, nthread=nthread)
        fit_time_s = time.perf_counter() - t0
        fitted = np.arange(ds.n_rows) if (request.refit_full or not hold_idx.size) else train_idx
        train_mae = mae_per_zone(Y[fitted], reg.predict(X[fitted]))
        log.info("trained %s regressor (%s) on %d rows in %.2f s; hold-out MAE %s",
                 group, spec.kind, fitted.size, fit_time_s, holdout)
        out.append(TrainedGroup(group, spec, feats, zones, reg, train_mae, holdout, fit_time_s))
    return out, int(train_idx.size), int(hold_idx.size)
