"""ems building-demo's pure parts: the period, and the summary of a run's records."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from services.controller.cycle import HELD_SINCE_KEY, RELEASED_KEY, STATE_NOT_GOOD_KEY
from services.orchestrator.building.demo import start_of_day, summarize
from shared.building import load_building
from shared.schemas.datastore import StepRecord


def _record(building, k: int, theta: float, **kw) -> StepRecord:
    n, nb = building.n_zones, len(building.building_idx)
    base = dict(step=k, time_utc=datetime(2023, 1, 16, tzinfo=UTC) + timedelta(minutes=30 * k),
                warmup=False, theta_degc=[theta] * n, e_bat_kwh=50.0, theta_air_degc=0.0,
                p_dem_kw=-100.0, p_server_kw=[-10.0, -10.0], p_pv_kw=0.0, tod_h=0.0, dow=0,
                q_heat_kw=[0.0] * nb, q_cool_kw=[0.0] * n, p_bat_kw=0.0, p_chp_kw=0.0,
                p_grid_kw=100.0, x_hat_next_degc=[theta] * n, eps_tilde_0=[0.0] * n)
    return StepRecord(**(base | kw))


def test_start_of_day_is_local_midnight_in_utc():
    assert start_of_day("2023-01-16", "Europe/Berlin") == datetime(2023, 1, 15, 23, tzinfo=UTC)
    assert start_of_day("2023-07-01", "Europe/Berlin") == datetime(2023, 6, 30, 22, tzinfo=UTC)


def test_summary_counts_cycles_and_leaves_bad_states_out_of_the_rmse():
    b = load_building()
    set_ = b.ocp.theta_set_degc
    recs = [_record(b, 0, set_ + 1.0), _record(b, 1, set_ - 1.0),
            _record(b, 2, 0.0, degraded=["held_previous_plan: x"],
                    cost_terms={STATE_NOT_GOOD_KEY: 1.0, HELD_SINCE_KEY: 1.0}),
            _record(b, 3, 0.0, degraded=["released_to_local_control: y"],
                    cost_terms={STATE_NOT_GOOD_KEY: 1.0, RELEASED_KEY: 1.0}),
            _record(b, 4, set_ + 2.0, degraded=["boundary_not_good: z"]),
            _record(b, 9, set_)]                               # beyond the period
    s = summarize(recs, b, n_steps=5)
    assert (s["cycles"], s["degraded_cycles"], s["held_cycles"], s["released_cycles"]) == (5, 3, 1, 1)
    assert s["degraded_reasons"] == {"held_previous_plan": 1, "released_to_local_control": 1,
                                     "boundary_not_good": 1}
    assert s["rmse_steps"] == 3
    # every building zone sees (+1, −1, +2) K: sqrt(mean(1, 1, 4)) = sqrt(2), weights sum to 1
    assert np.sum(b.comfort_weights) == pytest.approx(1.0)
    assert s["rmse_k"] == pytest.approx(np.sqrt(2.0))
