"""Forecasts from CSV files (a site's weather and load forecasts), validated, re-read on change.

Two files — or one holding both column groups; a header row, comma-separated, one row per
30-minute step (value at the timestamp for temperatures, mean over [t, t+30 min) for powers):

**Weather forecast** (``EMS_FORECAST_WEATHER_FILE``)

=================  ======  ==========================================================
time_utc           —       ISO 8601 step start; an offset or ``Z`` is honoured, naive is UTC;
                           on the 30-minute grid, strictly increasing, no duplicates
theta_air_degc     °C      outdoor air temperature, in the building's plausible range
p_pv_kw            kW      PV feed-in forecast, 0 … 1.2 × the building's PV peak power
=================  ======  ==========================================================

**Load forecast** (``EMS_FORECAST_LOAD_FILE``)

=================  ======  ==========================================================
time_utc           —       as above
p_dem_kw           kW      total electrical demand, ≤ 0 (consumption negative), servers
                           included: |p_dem_kw| ≥ Σ_j |p_server_j_kw|
p_server_<j>_kw    kW      one per server zone of the building description (j = 1, 2, …), ≤ 0
=================  ======  ==========================================================

Extra columns are ignored. The files may have gaps and may cover any span; a forecast request
whose window they do not cover answers :class:`~shared.errors.Unavailable` naming the first
missing step. θ_air at k−2, k−1 comes from the weather file where it has them, else the first
forecast value is repeated. Every violation raises :class:`~shared.errors.InvalidInput` naming
the file, the column and the first offending rows; at start-up that stops the gateway. A file
that changes (modification time or size) is read again before the next forecast; a changed
file that is invalid is not used — the previous contents stay in use and ``last_error`` says
why.
"""

from __future__ import annotations

import logging
import threading
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

from shared.building import Building
from shared.errors import InvalidInput, Unavailable
from shared.features import server_feature_name
from shared.forecast.steps import PAST_STEPS, assemble, step_times
from shared.schemas.gateway import Forecast, Measurement

log = logging.getLogger("resems.forecast")

MAX_SHOWN = 3
PV_OVERLOAD = 1.2
TOLERANCE_KW = 1e-6
TIME_COLUMN = "time_utc"


def weather_columns() -> list[str]:
    return ["theta_air_degc", "p_pv_kw"]


def load_columns(building: Building) -> list[str]:
    return ["p_dem_kw", *(server_feature_name(j) for j in range(len(building.server_idx)))]


def _rows(df: pd.DataFrame, mask: np.ndarray) -> str:
    idx = np.flatnonzero(mask)
    shown = ", ".join(f"row {i + 2} ({df.index[i].isoformat()})" for i in idx[:MAX_SHOWN])
    more = f" and {len(idx) - MAX_SHOWN} more" if len(idx) > MAX_SHOWN else ""
    return shown + more   # row numbers count the header as line 1


def read_forecast_csv(path: Path, columns: list[str], building: Building) -> pd.DataFrame:
    """Read and validate one forecast file: a UTC-indexed frame with exactly ``columns``."""
    path = Path(path)
    where = str(path)
    try:
        raw = pd.read_csv(path)
    except FileNotFoundError:
        raise InvalidInput(f"{where}: no such forecast file", file=where) from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise InvalidInput(f"{where}: not a readable CSV file: {exc}", file=where) from None
    missing = [c for c in (TIME_COLUMN, *columns) if c not in raw.columns]
    if missing:
        raise InvalidInput(f"{where}: missing column(s) {missing} (has {list(raw.columns)})",
                           file=where, columns=missing)
    if raw.empty:
        raise InvalidInput(f"{where}: no rows", file=where)
    try:
        times = pd.to_datetime(raw[TIME_COLUMN].astype(str), utc=True, format="ISO8601")
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"{where}: column {TIME_COLUMN!r} is not ISO 8601: {exc}",
                           file=where, column=TIME_COLUMN) from None
    index = pd.DatetimeIndex(times)
    df = pd.DataFrame(index=index)
    for c in columns:
        values = pd.to_numeric(raw[c], errors="coerce").to_numpy(float)
        df[c] = values
        bad = ~np.isfinite(values)
        if bad.any():
            raise InvalidInput(f"{where}: column {c!r} is not a finite number at "
                               f"{_rows(df, bad)}", file=where, column=c)
    ts = pd.Timedelta(seconds=building.ocp.ts_s)
    off_grid = np.asarray(index != index.floor(ts))
    if off_grid.any():
        raise InvalidInput(f"{where}: {TIME_COLUMN} off the {building.ocp.ts_s} s grid at "
                           f"{_rows(df, off_grid)}", file=where, column=TIME_COLUMN)
    if len(index) > 1:
        order = np.concatenate([[False], np.asarray(index[1:] <= index[:-1])])
        if order.any():
            raise InvalidInput(f"{where}: {TIME_COLUMN} not strictly increasing (a duplicate "
                               f"or an earlier time) at {_rows(df, order)}", file=where,
                               column=TIME_COLUMN)
    _check_ranges(df, building, where)
    return df


def _check_ranges(df: pd.DataFrame, building: Building, where: str) -> None:
    def bad(column: str, mask: np.ndarray, what: str) -> None:
        if mask.any():
            raise InvalidInput(f"{where}: column {column!r} {what} at {_rows(df, mask)}",
                               file=where, column=column)

    if "theta_air_degc" in df:
        lo, hi = building.plausible.theta_air_degc
        v = df["theta_air_degc"].to_numpy()
        bad("theta_air_degc", (v < lo) | (v > hi), f"outside {lo:g} … {hi:g} °C")
    if "p_pv_kw" in df:
        cap = PV_OVERLOAD * building.plant.pv_peak_kwp
        v = df["p_pv_kw"].to_numpy()
        bad("p_pv_kw", (v < 0) | (v > cap), f"outside 0 … {cap:g} kW (1.2 × the PV peak)")
    servers = [c for c in df.columns if c.startswith("p_server_")]
    for c in ["p_dem_kw", *servers]:
        if c in df:
            bad(c, df[c].to_numpy() > TOLERANCE_KW, "is positive (consumption is ≤ 0)")
    if "p_dem_kw" in df and servers:
        total = -df[servers].to_numpy().sum(axis=1)
        bad("p_dem_kw", -df["p_dem_kw"].to_numpy() < total - TOLERANCE_KW,
            "is smaller in magnitude than the server loads it includes")


class _Watched:
    """One file, re-read when its modification time or size changes."""

    def __init__(self, path: Path, columns: list[str], building: Building) -> None:
        self.path, self.columns, self.building = Path(path), columns, building
        self.frame = read_forecast_csv(self.path, columns, building)   # invalid: raise now
        self.stamp = self._stamp()
        self.last_error: str | None = None

    def _stamp(self) -> tuple[int, int] | None:
        try:
            st = self.path.stat()
        except OSError:
            return None
        return st.st_mtime_ns, st.st_size

    def current(self) -> pd.DataFrame:
        stamp = self._stamp()
        if stamp is not None and stamp != self.stamp:
            try:
                self.frame = read_forecast_csv(self.path, self.columns, self.building)
                self.last_error = None
            except InvalidInput as exc:
                if self.last_error != exc.detail:
                    log.error("forecast file changed but is invalid, keeping the previous "
                              "contents: %s", exc.detail)
                self.last_error = exc.detail
            self.stamp = stamp
        return self.frame


class FileForecast:
    """Forecasts from a weather file and a load file (possibly the same file)."""

    def __init__(self, weather_file: Path, load_file: Path, building: Building) -> None:
        self.building = building
        same = Path(weather_file).resolve() == Path(load_file).resolve()
        if same:
            both = _Watched(weather_file, weather_columns() + load_columns(building), building)
            self._files = {"weather": both, "load": both}
        else:
            self._files = {"weather": _Watched(weather_file, weather_columns(), building),
                           "load": _Watched(load_file, load_columns(building), building)}
        self._lock = threading.Lock()
        self.name = f"file:{Path(weather_file).name}" + ("" if same else f"+{Path(load_file).name}")

    @property
    def last_error(self) -> str | None:
        """Why a changed file was not taken (None: the files in use are the latest)."""
        errors = {w.last_error for w in self._files.values() if w.last_error}
        return "; ".join(sorted(errors)) or None

    def _window(self, kind: str, times: pd.DatetimeIndex) -> pd.DataFrame:
        watched = self._files[kind]
        frame = watched.current()
        got = frame.reindex(times)
        missing = got.isna().any(axis=1).to_numpy()
        if missing.any():
            first = times[int(np.flatnonzero(missing)[0])]
            raise Unavailable(f"the {kind} forecast file {watched.path} has no values for "
                              f"{first.isoformat()} ({int(missing.sum())} of the {len(times)} "
                              f"steps asked for are missing)", file=str(watched.path))
        return got

    def forecast(self, start_utc: datetime, start_step: int, horizon: int) -> Forecast:
        times = step_times(self.building, start_utc, horizon)
        with self._lock:
            weather = self._window("weather", times)
            load = self._window("load", times)
            wframe = self._files["weather"].frame
        past_idx = pd.DatetimeIndex([times[0] - (PAST_STEPS - i) * times.freq
                                     for i in range(PAST_STEPS)])
        past = wframe["theta_air_degc"].reindex(past_idx).to_numpy(float)
        if not np.isfinite(past).all():
            past = np.repeat(weather["theta_air_degc"].iloc[0], PAST_STEPS)
        servers = load[load_columns(self.building)[1:]].to_numpy(float)
        return assemble(self.building, start_step, times, weather["theta_air_degc"].to_numpy(),
                        load["p_dem_kw"].to_numpy(), servers, weather["p_pv_kw"].to_numpy(),
                        past)

    def observe(self, measurement: Measurement) -> None:
        """File forecasts learn nothing from measurements."""
