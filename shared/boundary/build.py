"""One synthetic year of boundary data: the table contract (DESIGN §4).

``build_year(year, seed, building)`` is pure: the same arguments give the same table, bit for
bit. Index ``time_utc`` (UTC, 30 min, local ``year``-01-01 00:00 to ``year+1``-01-01 00:00,
right-open). Instantaneous quantities (temperatures, cloud, wind) are values at the timestamp;
irradiance, powers and occupancy are means over the step [t, t + 30 min).

Across New Year the weather chain, the load noise and the server drift and noise run on
(each is one series from 2000 on), so a span over two years has no jump there. The ground
temperature follows each year's own air-temperature harmonic (DESIGN §3: "from the weather's
annual mean and amplitude"), which leaves a step of ~0.1–0.2 K at New Year.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from shared.boundary import latent, load, pv, weather
from shared.boundary.calendar import STEP_H, calendar_features, holiday_dates, year_index
from shared.boundary.options import DatasetOptions
from shared.building import Building, ZoneKind
from shared.errors import InvalidInput

GENERATOR_VERSION = "1.0.0"
DARK_ELEVATION_DEG = -6.0  # end of civil twilight [°]

# random streams: one per signal, so adding a signal never changes the others (the server
# zones take 10, 11, ...; the data-set options 3 and 4)
_STREAM_LOAD, _STREAM_OCCUPANCY, _STREAM_SERVER = 1, 2, 10
_STREAM_SHIFT, _STREAM_RACK = 3, 4

BASE_UNITS: dict[str, str] = {
    "theta_air_degc": "degC",
    "dir_hor_w_m2": "W/m2",
    "dif_hor_w_m2": "W/m2",
    "ghi_w_m2": "W/m2",
    "cloud_okta": "okta",
    "wind_m_s": "m/s",
    "p_dem_kw": "kW",
    "p_pv_kw": "kW",
    "occupancy": "1",
    "theta_ground_degc": "degC",
    "tod_h": "h",
    "dow": "1",
    "is_holiday": "bool",
    "is_workday": "bool",
}
LATENT_COLUMNS = ("occupancy", "theta_ground_degc")  # plus irr_facade_<zone>_w_m2


def server_column(j: int) -> str:
    """Column of the j-th (0-based) server zone's load."""
    return f"p_server_{j + 1}_kw"


def facade_column(zone_name: str) -> str:
    return f"irr_facade_{zone_name}_w_m2"


def column_units(building: Building) -> dict[str, str]:
    """Every column of the table, in order, with its unit."""
    servers = [z for z in building.zones if z.kind == ZoneKind.server]
    cols: dict[str, str] = {}
    for name in ("theta_air_degc", "dir_hor_w_m2", "dif_hor_w_m2", "ghi_w_m2", "cloud_okta",
                 "wind_m_s", "p_dem_kw"):
        cols[name] = BASE_UNITS[name]
    for j in range(len(servers)):
        cols[server_column(j)] = "kW"
    for name in ("p_pv_kw", "occupancy", "theta_ground_degc"):
        cols[name] = BASE_UNITS[name]
    for z in building.zones:
        cols[facade_column(z.name)] = "W/m2"
    for name in ("tod_h", "dow", "is_holiday", "is_workday"):
        cols[name] = BASE_UNITS[name]
    return cols


def _rng(seed: int, year: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, year, stream])


def ground_and_harmonic(index: pd.DatetimeIndex, theta_air_degc: np.ndarray,
                        building: Building) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Kusuda–Achenbach ground temperature from this year's air-temperature harmonic."""
    tz = building.site.timezone
    doy = latent.day_of_year_fraction(index, tz)
    harmonic = weather.annual_harmonic(theta_air_degc, doy)
    mean, amp, d_max = harmonic
    ground = latent.kusuda_ground_degc(doy, mean, amp, d_max, building.twin.ground_depth_m,
                                       building.twin.ground_diffusivity_m2_per_day)
    return ground, harmonic


def solar_geometry(index: pd.DatetimeIndex, building: Building) -> pd.DataFrame:
    site = building.site
    return pv.solar_geometry(index, site.latitude_deg, site.longitude_deg, site.altitude_m)


def solar_columns(index: pd.DatetimeIndex, df: pd.DataFrame, building: Building,
                  geo: pd.DataFrame | None = None) -> dict[str, np.ndarray]:
    """``p_pv_kw`` and the façade irradiance of every zone from the weather in ``df``."""
    if geo is None:
        geo = solar_geometry(index, building)
    ghi = df["ghi_w_m2"].to_numpy(float)
    dhi = df["dif_hor_w_m2"].to_numpy(float)
    dni = pv.dni_w_m2(ghi, dhi, geo["zenith"].to_numpy())
    plant = building.plant
    poa = pv.poa_global_w_m2(plant.pv_tilt_deg, plant.pv_azimuth_deg, geo, dni, ghi, dhi)
    out = {"p_pv_kw": pv.pv_power_kw(poa, df["theta_air_degc"].to_numpy(float),
                                     df["wind_m_s"].to_numpy(float), plant.pv_peak_kwp)}
    facade_cache: dict[float, np.ndarray] = {}
    for z in building.zones:
        if z.facade_azimuth_deg not in facade_cache:
            facade_cache[z.facade_azimuth_deg] = pv.poa_global_w_m2(
                90.0, z.facade_azimuth_deg, geo, dni, ghi, dhi)
        out[facade_column(z.name)] = facade_cache[z.facade_azimuth_deg]
    return out


def build_year(year: int, seed: int, building: Building,
               options: DatasetOptions | None = None) -> pd.DataFrame:
    """The synthetic boundary table of local calendar ``year`` (DESIGN §4), changed by the
    data-set ``options`` (:mod:`shared.boundary.options`) if any."""
    df = _base_year(year, seed, building)
    if options is None or options.is_empty():
        return df
    return apply_options(df, options, year, seed, building)


def _local_days_and_mid_tod(index: pd.DatetimeIndex, tz: str) -> tuple[np.ndarray, np.ndarray]:
    """Each row's local day (ordinal) and local time of day at the step's middle [h]."""
    local_mid = (index + pd.Timedelta(minutes=15)).tz_convert(tz)
    ordinal = np.array([d.toordinal() for d in index.tz_convert(tz).date])
    tod_mid = (local_mid.hour + local_mid.minute / 60.0).to_numpy(float)
    return ordinal, tod_mid


def apply_options(df: pd.DataFrame, options: DatasetOptions, year: int, seed: int,
                  building: Building) -> pd.DataFrame:
    """The base table ``df`` of ``year`` with the data-set options (module docstring of
    :mod:`shared.boundary.options`). Rows and columns an option does not touch keep their
    values bit for bit: changes are added as differences that are exactly 0 there."""
    tz = building.site.timezone
    index = pd.DatetimeIndex(df.index)
    out = df.copy()
    servers = [c for c in column_units(building) if c.startswith("p_server_")]
    servers_kw = -out[servers].to_numpy(float).sum(axis=1) if servers else 0.0
    rest_kw = -out["p_dem_kw"].to_numpy(float) - servers_kw
    new_rest_kw = rest_kw
    if (s := options.shift_pattern) is not None:
        ordinal, tod_mid = _local_days_and_mid_tod(index, tz)
        active = out["is_workday"].to_numpy(bool) & (index >= s.start_utc(tz))
        presence, peak = latent.second_shift_presence(ordinal, tod_mid, active, s.start_h,
                                                      s.end_h, _rng(seed, year, _STREAM_SHIFT))
        occ = out["occupancy"].to_numpy(float)
        out["occupancy"] = np.where(presence > 0, np.clip(np.maximum(occ, peak * presence),
                                                          0.0, 1.0), occ)
        new_rest_kw = load.second_shift_load_kw(new_rest_kw, presence,
                                                round(s.offset_h / STEP_H))
    if (g := options.load_growth) is not None:
        base = pd.Timestamp(f"{g.base_year}-01-01", tz=tz).tz_convert("UTC")
        new_rest_kw = new_rest_kw * load.growth_factor(index, g.pct_per_year, base)
    added_kw = new_rest_kw - rest_kw
    if (r := options.server_rack) is not None:
        if r.server > len(servers):
            raise InvalidInput(f"option server_rack: server zone {r.server} does not exist; the "
                               f"building has {len(servers)}", field="option")
        rack_kw = np.where(index >= r.start_utc(tz),
                           load.rack_load_kw(r.kw, year, seed, _STREAM_RACK), 0.0)
        column = server_column(r.server - 1)
        out[column] = out[column].to_numpy(float) - rack_kw
        added_kw = added_kw + rack_kw
    out["p_dem_kw"] = out["p_dem_kw"].to_numpy(float) - added_kw
    return out


def _base_year(year: int, seed: int, building: Building) -> pd.DataFrame:
    """The table without options: what ``build_year`` has always made."""
    tz = building.site.timezone
    index = year_index(year, tz)
    df = weather.weather_30min(index, year, seed)
    cal = calendar_features(index, tz, building.site.holiday_subdivision)
    tod = cal["tod_h"].to_numpy(float)
    workday = cal["is_workday"].to_numpy(bool)

    servers = [z for z in building.zones if z.kind == ZoneKind.server]
    server_kw = np.column_stack([
        load.server_load_kw(index, z.server_mean_kw, workday, tod, year, seed,
                            _STREAM_SERVER + j)
        for j, z in enumerate(servers)]) if servers else np.zeros((index.size, 0))
    hol = holiday_dates(range(year - 1, year + 2), building.site.holiday_subdivision)
    total_kw = load.total_load_kw(index, building.plant.mean_load_kw, server_kw, hol, tz,
                                  year, seed, _STREAM_LOAD)
    df["p_dem_kw"] = -total_kw
    for j in range(server_kw.shape[1]):
        df[server_column(j)] = -server_kw[:, j]

    geo = solar_geometry(index, building)
    # Interpolating hourly means spreads a little irradiance into the night; beyond civil
    # twilight the sky gives < 1 W/m², so what the data hold there is an artefact.
    dark = (90.0 - geo["zenith"].to_numpy()) < DARK_ELEVATION_DEG
    df.loc[dark, ["dir_hor_w_m2", "dif_hor_w_m2", "ghi_w_m2"]] = 0.0
    solar = solar_columns(index, df, building, geo)
    df["p_pv_kw"] = solar.pop("p_pv_kw")

    ordinal, tod_mid = _local_days_and_mid_tod(index, tz)
    df["occupancy"] = latent.occupancy_fraction(ordinal, tod_mid, workday,
                                                _rng(seed, year, _STREAM_OCCUPANCY))
    df["theta_ground_degc"], _ = ground_and_harmonic(index, df["theta_air_degc"].to_numpy(),
                                                     building)
    for name, values in solar.items():
        df[name] = values
    df = pd.concat([df, cal], axis=1)
    return df[list(column_units(building))].copy()
