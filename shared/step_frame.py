"""The per-run step frame: the one table shape metrics and the report read (DESIGN §5–6).

One row per recorded step k of a run. Per-zone lists are spread over 1-based numbered
columns in the building description's zone order (``theta_degc_1`` … ``theta_degc_9``);
per-building-zone lists (``q_heat_kw``) are numbered over the building zones only.

Required columns

=====================  ===========================================================
``step``               int, k counted from the run's start
``time_utc``           timezone-aware timestamp of step k (any tz; compared in UTC)
``warmup``             bool, warm-up step (excluded from metrics and KPIs)
``theta_degc_i``       measured x_i(k) [°C], every zone
``x_hat_next_degc_i``  x̂_i(1|k), the one-step prediction with ε̃(0|k) included [°C]
=====================  ===========================================================

Optional columns (used when present)

=========================  ========================================================
``eps_tilde_0_i``          ε̃_i(0|k) [K]; missing means 0 (S0)
``residual_prev_i``        ε_i(k−1) [K] (the recorded raw residual of the step before)
``p_grid_kw``              planned grid power for k → k+1 [kW], > 0 imports
``p_chp_kw``               planned CHP electrical power for k → k+1 [kW]
``q_heat_kw_j``            planned heating of building zone j for k → k+1 [kW]
``q_rad_kw``               planned boiler heat [kW]; else Σ q_heat − p_chp / c_cur
``p_bat_kw``               planned battery power for k → k+1 [kW], > 0 charges
``p_pv_kw``                PV power at k [kW], ≥ 0 (the recorded boundary)
``delivered_<name>``       what the plant delivered over k−1 → k, reported at k, for
                           ``p_grid_kw``, ``p_chp_kw``, ``q_rad_kw``, ``p_bat_kw`` and
                           ``q_heat_kw_j`` / ``q_cool_kw_i``; preferred over the plan
``model_name``             estimator model that produced ε̃ (None: no model)
``model_version``          its version number
``degraded``               list of degradation flags (or a ``;``-joined string)
=========================  ========================================================

:func:`normalize_step_frame` turns the datastore's record shape (list-valued columns such
as ``theta_degc`` and a ``delivered`` dict) into this one; already-flat frames pass through.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from shared.building import Building
from shared.clients.datastore import DatastoreClient
from shared.errors import InvalidInput
from shared.schemas.controller import ORACLE_MODEL_NAME

REQUIRED_BASE = ("step", "time_utc", "warmup")
ZONE_PREFIXES_REQUIRED = ("theta_degc", "x_hat_next_degc")
ZONE_PREFIXES_OPTIONAL = ("eps_tilde_0", "residual_prev", "q_cool_kw")
BUILDING_ZONE_PREFIXES = ("q_heat_kw",)
DELIVERED_PREFIX = "delivered_"
DELIVERED_SCALARS = ("p_grid_kw", "p_chp_kw", "q_rad_kw", "p_bat_kw")

# Columnar record fields the report reads (names of shared.schemas.datastore.StepRecord; the
# datastore's GET /runs/{id}/columns flattens per-zone lists to ``<field>_<i>`` as here).
# ``delivered`` comes flattened to ``delivered_<key>`` / ``delivered_<key>_<i>``.
REPORT_FIELDS = (
    "step", "time_utc", "warmup", "theta_degc", "x_hat_next_degc", "eps_tilde_0",
    "residual_prev", "p_grid_kw", "p_chp_kw", "q_heat_kw", "q_cool_kw",
    "model_name", "model_version", "degraded",
)


def zone_columns(prefix: str, n: int) -> list[str]:
    """``[prefix_1, …, prefix_n]``: the numbered columns of a per-zone list."""
    return [f"{prefix}_{i}" for i in range(1, n + 1)]


def zone_matrix(frame: pd.DataFrame, prefix: str, n: int) -> np.ndarray:
    """The (T, n) float array of the columns ``prefix_1..n``."""
    return frame[zone_columns(prefix, n)].to_numpy(dtype=float)


def by_step(frame: pd.DataFrame) -> pd.DataFrame:
    """The frame's rows ordered by ``step`` (stable), with a fresh index."""
    return frame.sort_values("step", kind="stable").reset_index(drop=True)


def successor_rows(steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For sorted steps: the row index of step k+1 (clamped) and whether it is recorded."""
    nxt = np.searchsorted(steps, steps + 1)
    nxt_c = np.minimum(nxt, max(len(steps) - 1, 0))
    has_next = (nxt < len(steps)) & (steps[nxt_c] == steps + 1)
    return nxt_c, has_next


def has_zone_columns(frame: pd.DataFrame, prefix: str, n: int) -> bool:
    return all(c in frame.columns for c in zone_columns(prefix, n))


def _spread(frame: pd.DataFrame, column: str, prefix: str, n: int) -> pd.DataFrame:
    """Spread a list-valued column into ``prefix_1..n``; None rows become NaN."""
    rows = []
    for value in frame[column]:
        if value is None or (isinstance(value, float) and np.isnan(value)):
            rows.append([np.nan] * n)
            continue
        vals = list(value)
        if len(vals) != n:
            raise InvalidInput(f"column {column!r} holds {len(vals)} values, expected {n}")
        rows.append([np.nan if v is None else float(v) for v in vals])
    return pd.DataFrame(rows, columns=zone_columns(prefix, n), index=frame.index)


def _is_listlike(series: pd.Series) -> bool:
    first = series.dropna()
    return not first.empty and isinstance(first.iloc[0], list | tuple | np.ndarray)


def normalize_step_frame(raw: pd.DataFrame, building: Building) -> pd.DataFrame:
    """Bring a run's step table into the documented flat shape, sorted by ``step``.

    Accepts list-valued per-zone columns (``theta_degc`` holding 9 values per row) and a
    ``delivered`` column of dicts, as the datastore records them; flat numbered columns are
    kept as they are. ``time_utc`` is parsed to tz-aware UTC.
    """
    n, n_b = building.n_zones, len(building.building_idx)
    frame = raw.copy()
    widths = {p: n for p in (*ZONE_PREFIXES_REQUIRED, *ZONE_PREFIXES_OPTIONAL)}
    widths.update({p: n_b for p in BUILDING_ZONE_PREFIXES})
    for prefix, width in widths.items():
        if prefix in frame.columns and _is_listlike(frame[prefix]):
            frame = frame.join(_spread(frame, prefix, prefix, width)).drop(columns=prefix)
    if "delivered" in frame.columns:
        frame = frame.join(_flatten_delivered(frame["delivered"], n, n_b)).drop(
            columns="delivered"
        )
    if "degraded" in frame.columns:
        frame["degraded"] = frame["degraded"].map(_flags_text)
    validate_step_frame(frame, building)
    frame["time_utc"] = pd.to_datetime(frame["time_utc"], utc=True)
    frame["step"] = frame["step"].astype(int)
    frame["warmup"] = frame["warmup"].astype(bool)
    return frame.sort_values("step").reset_index(drop=True)


def _flags_text(value: Any) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return ""
    if isinstance(value, str):
        return value
    return ";".join(str(v) for v in value)


def _flatten_delivered(column: pd.Series, n: int, n_b: int) -> pd.DataFrame:
    names = [DELIVERED_PREFIX + s for s in DELIVERED_SCALARS]
    names += zone_columns(DELIVERED_PREFIX + "q_heat_kw", n_b)
    names += zone_columns(DELIVERED_PREFIX + "q_cool_kw", n)
    rows = []
    for value in column:
        row = dict.fromkeys(names, np.nan)
        if isinstance(value, dict):
            for s in DELIVERED_SCALARS:
                if value.get(s) is not None:
                    row[DELIVERED_PREFIX + s] = float(value[s])
            for key, width in (("q_heat_kw", n_b), ("q_cool_kw", n)):
                vals = value.get(key)
                if vals is not None and len(vals) == width:
                    for i, v in enumerate(vals, start=1):
                        row[f"{DELIVERED_PREFIX}{key}_{i}"] = float(v)
        rows.append(row)
    return pd.DataFrame(rows, columns=names, index=column.index)


def missing_columns(frame: pd.DataFrame, building: Building) -> list[str]:
    """The required columns the frame lacks (empty when it is usable)."""
    need: list[str] = list(REQUIRED_BASE)
    for prefix in ZONE_PREFIXES_REQUIRED:
        need += zone_columns(prefix, building.n_zones)
    return [c for c in need if c not in frame.columns]


def validate_step_frame(frame: pd.DataFrame, building: Building) -> None:
    """Raise :class:`InvalidInput` naming the missing columns or duplicated steps."""
    missing = missing_columns(frame, building)
    if missing:
        raise InvalidInput(f"step frame lacks columns: {', '.join(missing)}")
    if frame["step"].duplicated().any():
        dup = frame.loc[frame["step"].duplicated(), "step"].iloc[0]
        raise InvalidInput(f"step frame holds step {dup} more than once")


def used_model_versions(frame: pd.DataFrame) -> list[str]:
    """``name:version`` of every estimator version behind the run's ε̃, in first-use order
    (``oracle`` where it came from the twin's residual oracle)."""
    if "model_version" not in frame.columns:
        return []
    names: Iterable[Any] = frame["model_name"] if "model_name" in frame.columns else [None] * len(frame)
    seen: dict[str, None] = {}
    for name, version in zip(names, frame["model_version"], strict=True):
        if version is None or pd.isna(version):
            if name == ORACLE_MODEL_NAME:   # ε̃ from the twin's residual oracle, no version
                seen[ORACLE_MODEL_NAME] = None
            continue
        seen[f"{name or 'model'}:{int(version)}"] = None
    return list(seen)


def degraded_counts(frame: pd.DataFrame) -> dict[str, int]:
    """How many steps carry each degradation flag (the text before any ':' reason)."""
    counts: dict[str, int] = {}
    if "degraded" not in frame.columns:
        return counts
    for text in frame["degraded"].map(_flags_text):
        for flag in filter(None, text.split(";")):
            key = flag.split(":", 1)[0].strip()
            counts[key] = counts.get(key, 0) + 1
    return counts


def read_run_frame(
    client: DatastoreClient,
    run_id: str,
    building: Building,
    *,
    delivered: bool = False,
    extra: Iterable[str] = (),
) -> pd.DataFrame:
    """One run's step frame in the documented flat shape, read from the datastore: the
    report's fields (``REPORT_FIELDS``), ``extra`` ones (``p_bat_kw``, ``p_pv_kw`` for the
    operator's energy summary) and, when asked, what the plant delivered."""
    fields = [*REPORT_FIELDS, *extra, *(["delivered"] if delivered else [])]
    frame = client.read_columns_frame(run_id, fields=fields)
    return normalize_step_frame(frame, building)
