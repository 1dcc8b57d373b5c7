"""Import real measurements as a boundary data set (DESIGN §4).

CSV format: one header row, comma-separated, one row per half-hour of the local calendar year
Y (``time_utc`` from Y-01-01 00:00 local time — the building's ``site.timezone``, Europe/Berlin for
the shipped one — to Y+1-01-01 00:00, right-open: 17,520 rows,
17,568 in leap years), no gaps, no duplicates. Rows hold the value at the timestamp for
temperatures, cloud and wind, and the mean over [t, t+30 min) for powers and irradiance.

Required columns:

=================  ======  ==========================================================
time_utc           —       ISO 8601; an offset or ``Z`` is honoured, naive means UTC
theta_air_degc     °C      outdoor air temperature, in the building's plausible range
p_dem_kw           kW      total electrical demand, ≤ 0 (consumption negative), servers
                           included: |p_dem_kw| ≥ Σ |p_server_j_kw|
p_server_<j>_kw    kW      one per server zone of the building description (j = 1, 2, …), ≤ 0
p_pv_kw            kW      PV feed-in, 0 … 1.2 × the PV peak power
=================  ======  ==========================================================

Optional columns (filled as stated when missing):

* ``dir_hor_w_m2``, ``dif_hor_w_m2`` [W/m², 0 … 1500]: direct and diffuse horizontal
  irradiance; ``ghi_w_m2`` [W/m², 0 … 1500]. Given both components, ghi is their sum; given
  only ghi, the components come from the Erbs decomposition (pvlib); given none, all three
  and the façade irradiance are NaN and listed as absent.
* ``cloud_okta`` [okta, 0 … 8], ``wind_m_s`` [m/s, 0 … 60]: NaN and absent when missing.
* ``occupancy`` [0 … 1]: when missing, the synthetic occupancy model on the real calendar
  (seed 0), recorded in the metadata's sources.
* ``theta_ground_degc`` [°C, −20 … 40]: when missing, Kusuda–Achenbach from the imported air
  temperature's annual harmonic (as for synthetic data).
* ``irr_facade_<zone>_w_m2`` [W/m², 0 … 1500]: when missing, transposed from the irradiance.

Calendar columns (``tod_h``, ``dow``, ``is_holiday``, ``is_workday``) are always computed.
Any violation raises :class:`shared.errors.InvalidInput` naming the column and the first
offending rows and times; nothing is written then.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pvlib

from shared.boundary import latent, pv
from shared.boundary.build import (
    column_units,
    facade_column,
    ground_and_harmonic,
    server_column,
    solar_columns,
)
from shared.boundary.calendar import calendar_features, year_index
from shared.building import Building, ZoneKind
from shared.errors import InvalidInput

MAX_SHOWN = 5
IRRADIANCE_MAX_W_M2 = 1500.0
PV_OVERLOAD = 1.2
TOLERANCE_KW = 1e-6
RANGES: dict[str, tuple[float, float]] = {
    "dir_hor_w_m2": (0.0, IRRADIANCE_MAX_W_M2),
    "dif_hor_w_m2": (0.0, IRRADIANCE_MAX_W_M2),
    "ghi_w_m2": (0.0, IRRADIANCE_MAX_W_M2),
    "cloud_okta": (0.0, 8.0),
    "wind_m_s": (0.0, 60.0),
    "occupancy": (0.0, 1.0),
    "theta_ground_degc": (-20.0, 40.0),
    "p_dem_kw": (-np.inf, 0.0),
}


def required_columns(building: Building) -> list[str]:
    n_server = sum(z.kind == ZoneKind.server for z in building.zones)
    return ["time_utc", "theta_air_degc", "p_dem_kw",
            *[server_column(j) for j in range(n_server)], "p_pv_kw"]


def _where(df: pd.DataFrame, mask: np.ndarray) -> str:
    rows = np.flatnonzero(mask)
    shown = ", ".join(f"row {r + 2} ({df.index[r].isoformat()})" for r in rows[:MAX_SHOWN])
    more = f" and {rows.size - MAX_SHOWN} more" if rows.size > MAX_SHOWN else ""
    return f"{shown}{more}"


def _bad(column: str, what: str, df: pd.DataFrame, mask: np.ndarray) -> InvalidInput:
    rows = np.flatnonzero(mask)
    return InvalidInput(f"column {column!r}: {what} at {_where(df, mask)}", field=column,
                        rows=[int(r) + 2 for r in rows[:MAX_SHOWN]])


def _parse_time(raw: pd.DataFrame) -> pd.DatetimeIndex:
    try:
        t = pd.to_datetime(raw["time_utc"], utc=True, format="ISO8601")
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"column 'time_utc': not ISO 8601 timestamps ({exc})",
                           field="time_utc") from exc
    return pd.DatetimeIndex(t, name="time_utc").as_unit("ns")


def _check_grid(index: pd.DatetimeIndex, year: int, tz: str) -> None:
    dup = index.duplicated(keep="first")
    if dup.any():
        rows = np.flatnonzero(dup)[:MAX_SHOWN]
        raise InvalidInput("column 'time_utc': duplicate timestamps at "
                           + ", ".join(f"row {r + 2} ({index[r].isoformat()})" for r in rows),
                           field="time_utc")
    expected = year_index(year, tz).as_unit("ns")
    missing = expected.difference(index)
    extra = index.difference(expected)
    if len(extra):
        raise InvalidInput(f"column 'time_utc': {len(extra)} timestamps are not half-hours of "
                           f"local year {year}, first: "
                           + ", ".join(t.isoformat() for t in extra[:MAX_SHOWN]),
                           field="time_utc")
    if len(missing):
        raise InvalidInput(f"column 'time_utc': gap, {len(missing)} half-hours of {year} are "
                           "missing, first: "
                           + ", ".join(t.isoformat() for t in missing[:MAX_SHOWN]),
                           field="time_utc")


def _check_values(df: pd.DataFrame, building: Building) -> None:
    for col in df.columns:
        values = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
        bad = ~np.isfinite(values)
        if bad.any():
            raise _bad(col, "missing or non-numeric value", df, bad)
        df[col] = values
    ranges = dict(RANGES)
    ranges["theta_air_degc"] = building.plausible.theta_air_degc
    ranges["p_pv_kw"] = (0.0, PV_OVERLOAD * building.plant.pv_peak_kwp)
    for col in df.columns:
        if col.startswith("p_server_"):
            lo, hi = -np.inf, 0.0
        elif col.startswith("irr_facade_"):
            lo, hi = 0.0, IRRADIANCE_MAX_W_M2
        elif col in ranges:
            lo, hi = ranges[col]
        else:
            continue
        v = df[col].to_numpy(float)
        out = (v < lo) | (v > hi)
        if out.any():
            raise _bad(col, f"value outside [{lo:g}, {hi:g}]", df, out)
    servers = [c for c in df.columns if c.startswith("p_server_")]
    if servers:
        short = -df["p_dem_kw"].to_numpy() + TOLERANCE_KW < -df[servers].sum(axis=1).to_numpy()
        if short.any():
            raise _bad("p_dem_kw", "|p_dem_kw| smaller than the server loads it includes", df,
                       short)


def read_measurements(path: Path, year: int, building: Building) -> tuple[pd.DataFrame,
                                                                          list[str],
                                                                          dict[str, str]]:
    """Validate ``path`` and complete it to the table contract.

    Returns (table, absent columns, sources of filled columns).
    """
    try:
        raw = pd.read_csv(path)
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise InvalidInput(f"cannot read {path}: {exc}", field="file") from exc
    need = required_columns(building)
    missing = [c for c in need if c not in raw.columns]
    if missing:
        raise InvalidInput(f"missing required columns: {', '.join(missing)}", field=missing[0],
                           missing=missing)
    known = set(column_units(building)) | {"time_utc"}
    unknown = [c for c in raw.columns if c not in known]
    if unknown:
        raise InvalidInput(f"unknown columns: {', '.join(unknown)}", field=unknown[0])
    tz = building.site.timezone
    index = _parse_time(raw)
    df = raw.drop(columns="time_utc")
    df.index = index
    _check_grid(index, year, tz)
    _check_values(df, building)
    df = df.sort_index()
    df.index = year_index(year, tz)  # identical timestamps, the canonical index object
    return _complete(df, year, building)


def _complete(df: pd.DataFrame, year: int,
              building: Building) -> tuple[pd.DataFrame, list[str], dict[str, str]]:
    tz = building.site.timezone
    index = df.index
    absent: list[str] = []
    sources = {"measurements": "imported CSV"}
    has_dir, has_dif, has_ghi = (c in df for c in ("dir_hor_w_m2", "dif_hor_w_m2", "ghi_w_m2"))
    if has_dir and has_dif:
        df["ghi_w_m2"] = df["dir_hor_w_m2"] + df["dif_hor_w_m2"]
    elif has_ghi:
        site = building.site
        geo = pv.solar_geometry(index, site.latitude_deg, site.longitude_deg, site.altitude_m)
        erbs = pvlib.irradiance.erbs(df["ghi_w_m2"].to_numpy(), geo["zenith"].to_numpy(),
                                     (index + pd.Timedelta(minutes=15)).day_of_year.to_numpy())
        dhi = np.clip(np.nan_to_num(np.asarray(erbs["dhi"], float)), 0, None)
        dhi = np.minimum(dhi, df["ghi_w_m2"].to_numpy())
        df["dif_hor_w_m2"] = dhi
        df["dir_hor_w_m2"] = df["ghi_w_m2"].to_numpy() - dhi
        sources["irradiance"] = "direct/diffuse from ghi by the Erbs decomposition (pvlib)"
    else:
        for c in ("dir_hor_w_m2", "dif_hor_w_m2", "ghi_w_m2"):
            df[c] = np.nan
            absent.append(c)
    for c in ("cloud_okta", "wind_m_s"):
        if c not in df:
            df[c] = np.nan
            absent.append(c)
    cal = calendar_features(index, tz, building.site.holiday_subdivision)
    if "occupancy" not in df:
        local_mid = (index + pd.Timedelta(minutes=15)).tz_convert(tz)
        ordinal = np.array([d.toordinal() for d in index.tz_convert(tz).date])
        tod_mid = (local_mid.hour + local_mid.minute / 60.0).to_numpy(float)
        df["occupancy"] = latent.occupancy_fraction(ordinal, tod_mid,
                                                    cal["is_workday"].to_numpy(bool),
                                                    np.random.default_rng([0, year, 2]))
        sources["occupancy"] = "synthetic occupancy model on the real calendar, seed 0"
    if "theta_ground_degc" not in df:
        df["theta_ground_degc"], _ = ground_and_harmonic(index,
                                                         df["theta_air_degc"].to_numpy(),
                                                         building)
        sources["theta_ground"] = "Kusuda-Achenbach from the imported air temperature"
    facades = [facade_column(z.name) for z in building.zones]
    if any(c not in df for c in facades):
        if "ghi_w_m2" in absent:
            for c in facades:
                if c not in df:
                    df[c] = np.nan
                    absent.append(c)
        else:
            solar = solar_columns(index, df.fillna({"wind_m_s": 1.0}), building)
            for c in facades:
                if c not in df:
                    df[c] = solar[c]
            sources["facade"] = "pvlib Hay-Davies transposition of the imported irradiance"
    df = pd.concat([df, cal], axis=1)
    return df[list(column_units(building))].copy(), absent, sources


def import_csv(path: Path, name: str, year: int, data_dir: Path, building: Building):
    """Validate, complete and store ``path`` as year ``year`` of data set ``name``."""
    from shared.boundary.store import write_year  # store imports build; keep the core pure

    if name.startswith("synthetic-"):
        raise InvalidInput("names starting with 'synthetic-' are reserved for generated data",
                           field="name")
    df, absent, sources = read_measurements(Path(path), year, building)
    return write_year(df, name, year, data_dir, building=building, kind="imported", seed=None,
                      sources=sources, absent=absent)
