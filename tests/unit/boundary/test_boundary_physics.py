"""PV and façade irradiance against hand calculations (pvlib's published equations)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from shared.boundary import latent, pv


def test_pv_power_at_one_operating_point():
    e, t_air, wind, kwp = 800.0, 20.0, 2.0, 750.0
    # SAPM open rack glass/polymer: a = −3.56, b = −0.075, ΔT = 3 K (King et al. 2004)
    t_module = e * np.exp(-3.56 - 0.075 * wind) + t_air
    t_cell = t_module + e / 1000.0 * 3.0
    pdc = kwp * e / 1000.0 * (1 - 0.0037 * (t_cell - 25.0)) * (1 - 0.14076)
    # PVWatts inverter (Dobos 2014): η = η_nom/η_ref (−0.0162ζ − 0.0059/ζ + 0.9858), ζ = pdc/pdc0
    zeta = pdc / kwp
    eta = 0.96 / 0.9637 * (-0.0162 * zeta - 0.0059 / zeta + 0.9858)
    expected_kw = min(eta * pdc, 0.96 * kwp)
    got = pv.pv_power_kw(np.array([e]), np.array([t_air]), np.array([wind]), kwp)
    assert got[0] == pytest.approx(expected_kw, rel=1e-3)
    assert pv.pv_power_kw(np.array([0.0]), np.array([5.0]), np.array([1.0]), kwp)[0] == 0.0


def test_vertical_facade_irradiance_hay_davies():
    zenith, sun_az, dni, dhi, dni_extra = 60.0, 180.0, 800.0, 100.0, 1360.0
    ghi = dni * np.cos(np.radians(zenith)) + dhi
    geo = pd.DataFrame({"zenith": [zenith], "azimuth": [sun_az], "dni_extra": [dni_extra]})
    cos_aoi = np.sin(np.radians(zenith))  # vertical surface facing the sun's azimuth
    beam = dni * cos_aoi
    a = dni / dni_extra
    rb = cos_aoi / np.cos(np.radians(zenith))
    sky = dhi * (a * rb + (1 - a) * 0.5)
    ground = ghi * 0.2 * 0.5
    got = pv.poa_global_w_m2(90.0, 180.0, geo, np.array([dni]), np.array([ghi]),
                             np.array([dhi]))
    assert got[0] == pytest.approx(beam + sky + ground, rel=1e-6)
    # a façade facing away from the sun gets diffuse and ground light only
    away = pv.poa_global_w_m2(90.0, 0.0, geo, np.array([dni]), np.array([ghi]),
                              np.array([dhi]))
    assert away[0] == pytest.approx(dhi * (1 - a) * 0.5 + ground, rel=1e-6)


def test_kusuda_at_the_surface_is_the_air_harmonic():
    d = np.linspace(0, 365, 50)
    got = latent.kusuda_ground_degc(d, 11.0, 9.0, 200.0, 0.0, 0.05)
    np.testing.assert_allclose(got, 11.0 + 9.0 * np.cos(2 * np.pi / 365.25 * (d - 200.0)))


def test_occupancy_shape_on_one_workday():
    tod = np.arange(0.25, 24, 0.5)
    occ = latent.occupancy_fraction(np.zeros(tod.size, int), tod, np.ones(tod.size, bool),
                                    np.random.default_rng(0))
    assert occ[tod < 5].max() == pytest.approx(latent.OCCUPANCY_BACKGROUND)
    assert occ[(tod > 9) & (tod < 12)].min() > 0.7
    lunch = (tod > 12) & (tod < 13)
    assert occ[lunch].max() < occ[(tod > 10) & (tod < 11)].min()
    assert occ[tod > 19].max() == pytest.approx(latent.OCCUPANCY_BACKGROUND)
