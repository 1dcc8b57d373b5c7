"""Training rows for the residual estimators (DESIGN §5), from one run's stored steps.

Row j: features at j from the measurements of steps j, j−1, j−2 (built by
``shared.features.feature_columns``, the function the horizon prediction uses too) and the
target ε(j) = ``residual_prev`` of step j+1, because the controller records ε(k−1) in step
k's record. Warm-up steps j, steps whose j−1, j−2 or j+1 record is missing and steps whose
j+1 record has no residual are left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np

from shared.features import feature_columns

LAGS = 2  # θ_air(j−1), θ_air(j−2)


@dataclass(frozen=True)
class StepArrays:
    """One run's stored steps as arrays, sorted by step (the columns training needs)."""

    step: np.ndarray            # (n,) int
    time_utc_us: np.ndarray     # (n,) int
    warmup: np.ndarray          # (n,) bool
    theta_air_degc: np.ndarray  # (n,)
    p_dem_kw: np.ndarray        # (n,)
    p_server_kw: np.ndarray     # (n, n_server)
    tod_h: np.ndarray           # (n,)
    dow: np.ndarray             # (n,)
    residual_prev: np.ndarray   # (n, n_zones), NaN where absent
    has_residual: np.ndarray    # (n,) bool
    content_hash: np.ndarray    # (n,) str


@dataclass(frozen=True)
class TrainingRows:
    step: np.ndarray
    time_utc_us: np.ndarray
    features: dict[str, np.ndarray]
    eps: np.ndarray               # (rows, n_zones): ε(j)
    hashes: list[str]             # content hashes of steps j and j+1 per row


def training_rows(a: StepArrays, start_us: int | None, end_us: int | None) -> TrainingRows:
    """Rows j with start ≤ time(j) < end (None: open), see the module docstring."""
    n = a.step.size
    n_zones = a.residual_prev.shape[1] if a.residual_prev.ndim == 2 else 0
    keep_steps: list[np.ndarray] = []
    keep_rows: list[np.ndarray] = []
    feats: list[dict[str, np.ndarray]] = []
    # Contiguous segments of steps: feature_columns needs consecutive steps.
    breaks = np.flatnonzero(np.diff(a.step) != 1) + 1 if n else np.array([], int)
    for seg in np.split(np.arange(n), breaks):
        if seg.size < LAGS + 2:  # needs j−2, j−1, j and j+1
            continue
        cols = feature_columns(
            a.theta_air_degc[seg[LAGS:]], a.p_dem_kw[seg[LAGS:]], a.p_server_kw[seg[LAGS:]],
            a.tod_h[seg[LAGS:]], a.dow[seg[LAGS:]], a.theta_air_degc[seg[:LAGS]],
        )
        rows = seg[LAGS:-1]                  # j; j+1 = rows + 1 lies in the segment
        nxt = rows + 1
        ok = ~a.warmup[rows] & a.has_residual[nxt]
        t = a.time_utc_us[rows]
        if start_us is not None:
            ok &= t >= start_us
        if end_us is not None:
            ok &= t < end_us
        keep_rows.append(rows[ok])
        keep_steps.append(nxt[ok])
        feats.append({k: v[:-1][ok] for k, v in cols.items()})
    if not keep_rows:
        return TrainingRows(np.array([], int), np.array([], int), {}, np.empty((0, n_zones)), [])
    rows = np.concatenate(keep_rows)
    nxt = np.concatenate(keep_steps)
    features = {k: np.concatenate([f[k] for f in feats]) for k in feats[0]}
    hashes = [f"{a.content_hash[r]}{a.content_hash[q]}" for r, q in zip(rows, nxt, strict=True)]
    return TrainingRows(a.step[rows], a.time_utc_us[rows], features, a.residual_prev[nxt], hashes)


def months_before(as_of: datetime, months: int, timezone: str) -> datetime:
    """``as_of`` moved back by whole calendar months in ``timezone`` (day clipped to the
    month's end), e.g. 2023-03-01 00:00 local − 12 months = 2022-03-01 00:00 local."""
    import calendar

    local = as_of.astimezone(ZoneInfo(timezone))
    total = local.year * 12 + (local.month - 1) - months
    year, month = divmod(total, 12)
    month += 1
    day = min(local.day, calendar.monthrange(year, month)[1])
    naive = local.replace(tzinfo=None, year=year, month=month, day=day)
    return naive.replace(tzinfo=ZoneInfo(timezone))
