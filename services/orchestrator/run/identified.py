"""The controller model a scenario identifies from the S0 run of Y−1 (issue 17 item 3).

Before the first S0i/S1i run of year Y the orchestrator fits the gray-box parameters
(:mod:`services.orchestrator.run.identify`, as ``ems identify --run`` does) to the S0 run of Y−1: trained on the
first 75 % of its evaluated period, validated on the last 25 %. The description is written to
``<data dir>/buildings/identified-<prior run id>.yaml`` with its provenance, and reused while
its provenance matches (same run, same data hash, same nominal description, same periods and
fit settings). Its ``created_utc`` is the end of the data it was fitted to, so the same data
(and code) give the same file, byte for byte.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import pandas as pd

from services.orchestrator.run import identify as ident
from shared.building import Building, load_building
from shared.clients.datastore import DatastoreClient
from shared.errors import InvalidInput, NotFound
from shared.schemas.datastore import RunStatus
from shared.version import code_version

TRAIN_SHARE = 0.75
"""The first 75 % of the prior run's evaluated period train the fit, the rest validates it."""
MAX_TRAIN_WINDOWS = 600
"""Stage 2 uses at most about this many multi-step windows: a window every 8 steps of a
quick run's 10.5 training days (57), every 22 steps of a year's 9 months (about 600), so the
Jacobian stays small (600 × 48 × 9 residuals × 36 parameters, 75 MB)."""

BUILDINGS_DIR = "buildings"
"""Where ``ems identify`` writes identified building descriptions, below the data directory."""


def read_run_frame(client: DatastoreClient, run_id: str,
                   building: Building) -> tuple[pd.DataFrame, dict[str, Any]]:
    """A run's identification frame and its provenance ``source`` block. The run must have been
    made with ``building`` (its fingerprint), else its zones may not be the same."""
    from services.orchestrator.run.identify import RUN_FIELDS, frame_from_run_columns

    run = client.get_run(run_id)
    if run.building_fingerprint != building.fingerprint():
        raise InvalidInput(
            f"run {run_id} was made with building description {run.building_fingerprint}, not "
            f"{building.fingerprint()} ({building.name} {building.version}); pass the one it "
            "was made with as --building")
    columns = client.read_columns_frame(run_id, fields=list(RUN_FIELDS))
    source = {"kind": "run", "run_id": run_id, "scenario": run.scenario, "year": run.year,
              "dataset": run.dataset, "run_code_version": run.code_version,
              "steps": len(columns)}
    return frame_from_run_columns(columns, building), source



def identified_path(data_dir: Path, prior_run_id: str) -> Path:
    return Path(data_dir) / BUILDINGS_DIR / f"identified-{prior_run_id}.yaml"


@dataclass(frozen=True)
class FitPlan:
    """Periods and settings of the identification on a prior run's evaluated period."""

    train: ident.Period
    validate: ident.Period
    horizon: int
    stride: int


def fit_plan(start_local: datetime, end_local: datetime, building: Building) -> FitPlan:
    """75 % / 25 % of [start, end) on the step grid; the stage-2 horizon is the OCP's (48),
    shortened where the periods are too short for it: at most half the validation steps and a
    quarter of the training steps, so both hold windows (a quick run's 14 days keep 48)."""
    ts = timedelta(seconds=building.ocp.ts_s)
    n = int((end_local - start_local) / ts)
    n_train = round(TRAIN_SHARE * n)
    horizon = min(building.ocp.horizon_steps, (n - n_train) // 2, n_train // 4)
    if horizon < 1:
        raise InvalidInput(f"the prior run's evaluated period ({n} steps) is too short to "
                           "identify a model from")
    split = start_local + n_train * ts
    stride = max(ident.DEFAULT_STRIDE_STEPS, math.ceil((n_train - horizon) / MAX_TRAIN_WINDOWS))

    def period(a: datetime, b: datetime) -> ident.Period:
        return ident.Period(pd.Timestamp(a).tz_convert("UTC"), pd.Timestamp(b).tz_convert("UTC"))

    return FitPlan(train=period(start_local, split), validate=period(split, end_local),
                   horizon=horizon, stride=stride)


def _matches(provenance: dict[str, Any] | None, prior_run_id: str, data_sha256: str,
             building: Building, plan: FitPlan) -> bool:
    if not provenance:
        return False
    want = {
        ("source", "run_id"): prior_run_id,
        ("data_sha256",): data_sha256,
        ("base_building", "fingerprint"): building.fingerprint(),
        ("train", "start_utc"): plan.train.start_utc.isoformat(),
        ("train", "end_utc"): plan.train.end_utc.isoformat(),
        ("train", "window_stride_steps"): plan.stride,
        ("validate", "start_utc"): plan.validate.start_utc.isoformat(),
        ("validate", "end_utc"): plan.validate.end_utc.isoformat(),
        ("horizon_steps",): plan.horizon,
    }
    for keys, value in want.items():
        got: Any = provenance
        for key in keys:
            got = got.get(key) if isinstance(got, dict) else None
        if got != value:
            return False
    return True


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """One identification per file at a time (S0i and S1i of a year start together)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(path.suffix + ".lock"), "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def identified_model(datastore: DatastoreClient, prior_run_id: str, building: Building,
                     data_dir: Path, *, needed_by: str = "the run") -> Building:
    """The description identified from ``prior_run_id`` (a finished run made with
    ``building``): read from its file when the provenance matches, else fitted and written."""
    try:
        prior = datastore.get_run(prior_run_id)
    except NotFound:
        raise InvalidInput(f"{needed_by} needs its controller model identified from the S0 "
                           f"run {prior_run_id}, which does not exist: run it first") from None
    if prior.status is not RunStatus.finished:
        raise InvalidInput(f"{needed_by} needs the finished S0 run {prior_run_id}; it is "
                           f"{prior.status.value}: finish it first (`ems run --resume "
                           f"{prior_run_id}`)")
    cfg = prior.config or {}
    tz = building.site.timezone
    try:
        start = pd.Timestamp(cfg["start_local"]).tz_convert(tz).to_pydatetime()
        end = pd.Timestamp(cfg["end_local"]).tz_convert(tz).to_pydatetime()
    except (KeyError, ValueError, TypeError):
        raise InvalidInput(f"run {prior_run_id} has no evaluated period in its config") from None
    plan = fit_plan(start, end, building)
    frame, source = read_run_frame(datastore, prior_run_id, building)
    series = ident.series_from_frame(frame, building)
    data_sha256 = series.fingerprint()
    path = identified_path(data_dir, prior_run_id)
    with _file_lock(path):
        if path.exists():
            existing = load_building(path)
            if _matches(existing.provenance, prior_run_id, data_sha256, building, plan):
                return existing
        result = ident.identify(series, building, plan.train, plan.validate,
                                horizon=plan.horizon, stride=plan.stride)
        described = ident.with_provenance(result, source, code_version(),
                                          created_utc=plan.validate.end_utc.to_pydatetime())
        tmp = path.with_suffix(".tmp")
        tmp.write_text(ident.building_yaml(described))
        os.replace(tmp, path)
    return load_building(path)
