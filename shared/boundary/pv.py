"""PV power and irradiance on tilted surfaces with pvlib (DESIGN §4).

Solar position at the middle of each half-hour (rows hold means over [t, t+30 min)); DNI from
the measured direct and diffuse horizontal irradiance (``pvlib.irradiance.dni``, zero beyond 88°
zenith, limited near the horizon to 1.1 × the simplified-Solis clear-sky DNI and to
1000 W/m²); transposition with the Hay–Davies model; cell temperature with
the SAPM model (open rack, glass/polymer); DC power with PVWatts (γ = −0.37 %/K), the
PVWatts default system losses and inverter efficiency.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pvlib

PV_SOURCE = "pvlib (Hay-Davies transposition, SAPM cell temperature, PVWatts DC/AC)"
ALBEDO = 0.2
DNI_MAX_W_M2 = 1000.0  # above the clearest-sky DNI at 100 m (≈ 950 W/m² in Germany)
GAMMA_PDC_PER_K = -0.0037
HALF_STEP = pd.Timedelta(minutes=15)
SAPM = pvlib.temperature.TEMPERATURE_MODEL_PARAMETERS["sapm"]["open_rack_glass_polymer"]


def solar_geometry(index: pd.DatetimeIndex, latitude_deg: float, longitude_deg: float,
                   altitude_m: float) -> pd.DataFrame:
    """Apparent zenith and azimuth [°], extra-terrestrial DNI [W/m²] at each step's middle."""
    mid = index + HALF_STEP
    pos = pvlib.solarposition.get_solarposition(mid, latitude_deg, longitude_deg,
                                                altitude=altitude_m)
    dni_extra = pvlib.irradiance.get_extra_radiation(mid)
    return pd.DataFrame({"zenith": pos["apparent_zenith"].to_numpy(),
                         "azimuth": pos["azimuth"].to_numpy(),
                         "dni_extra": np.asarray(dni_extra, float)}, index=index)


def dni_w_m2(ghi_w_m2: np.ndarray, dhi_w_m2: np.ndarray, zenith_deg: np.ndarray) -> np.ndarray:
    """Direct normal irradiance [W/m²] from global and diffuse horizontal."""
    elevation = np.clip(90.0 - np.asarray(zenith_deg, float), 0.0, None)
    dni_clear = np.asarray(pvlib.clearsky.simplified_solis(elevation)["dni"], float)
    dni = pvlib.irradiance.dni(pd.Series(ghi_w_m2), pd.Series(dhi_w_m2),
                               pd.Series(zenith_deg), dni_clear=pd.Series(dni_clear))
    dni = np.nan_to_num(np.asarray(dni, float), nan=0.0).clip(min=0.0)
    # near the horizon B/cos(z) explodes where the hourly data and the sun disagree
    return np.minimum(dni, DNI_MAX_W_M2)


def poa_global_w_m2(tilt_deg: float, azimuth_deg: float, geo: pd.DataFrame, dni: np.ndarray,
                    ghi: np.ndarray, dhi: np.ndarray) -> np.ndarray:
    """Plane-of-array global irradiance [W/m²] (Hay–Davies, ground albedo 0.2)."""
    poa = pvlib.irradiance.get_total_irradiance(
        tilt_deg, azimuth_deg, geo["zenith"].to_numpy(), geo["azimuth"].to_numpy(),
        dni, ghi, dhi, dni_extra=geo["dni_extra"].to_numpy(), albedo=ALBEDO,
        model="haydavies")
    return np.nan_to_num(np.asarray(poa["poa_global"], float), nan=0.0).clip(min=0.0)


def pv_power_kw(poa_w_m2: np.ndarray, theta_air_degc: np.ndarray, wind_m_s: np.ndarray,
                peak_kwp: float) -> np.ndarray:
    """AC power [kW, ≥ 0] of a PV system of ``peak_kwp`` from its plane-of-array irradiance."""
    t_cell = pvlib.temperature.sapm_cell(poa_w_m2, theta_air_degc, wind_m_s, **SAPM)
    pdc0_w = peak_kwp * 1000.0
    pdc = pvlib.pvsystem.pvwatts_dc(poa_w_m2, t_cell, pdc0_w, GAMMA_PDC_PER_K)
    pdc = pdc * (1.0 - pvlib.pvsystem.pvwatts_losses() / 100.0)
    pac = pvlib.inverter.pvwatts(pdc, pdc0_w)
    return np.nan_to_num(np.asarray(pac, float) / 1000.0, nan=0.0).clip(min=0.0)
