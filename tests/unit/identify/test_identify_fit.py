"""The fit recovers known parameters from data of an independent reference (issue 17).

Data: the zone balances of DESIGN §2.2 integrated by SciPy (``identify_synthetic``) with
seeded perturbed parameters and a seeded unmodelled heat of σ = 0.3 kW per zone and step.
"""

from __future__ import annotations

import numpy as np
import pytest
from identify_synthetic import NOISE_HEAT_KW, START_UTC, make_frame

from services.orchestrator.run.identify import (
    Period,
    identify,
    parameters_of,
    series_from_frame,
)
from shared.building import Building
from shared.errors import InvalidInput

DAY = np.timedelta64(1, "D")
TRAIN_DAYS = 14
VALIDATE_DAYS = 7
N_STEPS = (TRAIN_DAYS + VALIDATE_DAYS) * 48
DATA_SEED = 11
# Tolerances, from the noise: one-step least squares on 672 transitions pins the capacities
# to a few 1e-3 and the other parameters to a few per cent, except the smallest ones — a
# server room's 0.04 kW/K to ambient beside its 0.3 kW/K coupling — which get an absolute
# tolerance [kW/K or kW]. The multi-step stage weighs long leads, where those matter least,
# and may move them further.
C_RTOL_ONE_STEP, RTOL_ONE_STEP, ATOL_ONE_STEP = 0.01, 0.05, 0.01
C_RTOL, RTOL, ATOL = 0.015, 0.1, 0.02


def _periods() -> tuple[Period, Period]:
    mid = START_UTC + TRAIN_DAYS * DAY
    return (Period(START_UTC, mid), Period(mid, mid + VALIDATE_DAYS * DAY))


@pytest.fixture(scope="module")
def series(building: Building, truth):
    truth_building, _ = truth
    return series_from_frame(make_frame(truth_building, N_STEPS, DATA_SEED), building)


def _check_recovered(result, true_values: np.ndarray, c_rtol: float, rtol: float,
                     atol: float) -> None:
    is_c = np.array([p.field == "c_th_kwh_per_k" for p in result.params])
    np.testing.assert_allclose(result.values[is_c], true_values[is_c], rtol=c_rtol)
    np.testing.assert_allclose(result.values, true_values, rtol=rtol, atol=atol)


def test_one_step_stage_recovers_the_parameters(building: Building, truth, series) -> None:
    _, true_values = truth
    train, val = _periods()
    result = identify(series, building, train, val, multi_step=False)
    assert [s.name for s in result.stages] == ["one_step"]
    _check_recovered(result, true_values, C_RTOL_ONE_STEP, RTOL_ONE_STEP, ATOL_ONE_STEP)
    # the nominal parameters are off by up to 40 %: the fit is not the start
    nominal = np.array([p.nominal for p in parameters_of(building)])
    assert np.max(np.abs(nominal / true_values - 1)) > 0.25


def test_full_fit_recovers_and_validates_better_than_nominal(building: Building, truth,
                                                             series) -> None:
    truth_building, true_values = truth
    train, val = _periods()
    result = identify(series, building, train, val)
    assert [s.name for s in result.stages] == ["one_step", "multi_step"]
    assert all(s.cost <= s.cost_start for s in result.stages)
    _check_recovered(result, true_values, C_RTOL, RTOL, ATOL)
    v = result.validation
    assert v.transitions == VALIDATE_DAYS * 48 - 1
    assert v.windows == VALIDATE_DAYS * 48 - result.horizon
    for z in v.zones:
        assert z.one_step_identified_k < z.one_step_nominal_k
        assert z.horizon_identified_k < z.horizon_nominal_k
    # what is left one step ahead is the unmodelled heat: σ_q · T_s / C_i to first order
    c = truth_building.vector("c_th_kwh_per_k")
    expected = NOISE_HEAT_KW * building.ocp.ts_h / c
    got = np.array([z.one_step_identified_k for z in v.zones])
    np.testing.assert_allclose(got, expected, rtol=0.25)
    # the result is reproducible: the same data give the same numbers
    again = identify(series, building, train, val)
    np.testing.assert_array_equal(again.values, result.values)
    assert again.identified.version == result.identified.version


def test_periods_that_overlap_or_hold_too_little_are_refused(building: Building,
                                                             series) -> None:
    train, val = _periods()
    with pytest.raises(InvalidInput, match="overlap"):
        identify(series, building, train, Period(train.end_utc - DAY, val.end_utc))
    short = Period(START_UTC, START_UTC + np.timedelta64(10, "h"))
    with pytest.raises(InvalidInput, match="usable transitions"):
        identify(series, building, short, val)
    with pytest.raises(InvalidInput, match="bound factors"):
        identify(series, building, train, val, bound_factors=(1.2, 5.0))
