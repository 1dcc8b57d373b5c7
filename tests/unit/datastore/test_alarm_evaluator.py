"""The alarm evaluator on hand-made steps (issue 30 item 1): a zone 8 K off its reference
raises once it has been off for the delay, clears at the first step back; split batches
judge as one; the building's other rules (server band, degraded, solver, point quality)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from services.datastore.alarms import (
    Cleared,
    ConditionState,
    Raised,
    evaluate,
    step_observations,
    trend_observations,
)
from shared.building import Alarms, Building, load_building
from shared.schemas.alarms import AlarmRule
from shared.schemas.datastore import StepRecord

T0 = datetime(2023, 1, 16, tzinfo=UTC)
TS = timedelta(minutes=30)


@pytest.fixture(scope="module")
def building() -> Building:
    return load_building()


def _step(b: Building, k: int, theta: dict[str, float] | None = None, **kw) -> StepRecord:
    n, nb = b.n_zones, len(b.building_idx)
    temps = [b.ocp.theta_set_degc if z.kind.value == "building" else 18.0 for z in b.zones]
    for name, value in (theta or {}).items():
        temps[b.zone_names.index(name)] = value
    base = dict(step=k, time_utc=T0 + k * TS, warmup=False, theta_degc=temps, e_bat_kwh=50.0,
                theta_air_degc=0.0, p_dem_kw=-100.0, p_server_kw=[-10.0, -10.0], p_pv_kw=0.0,
                tod_h=0.0, dow=0, q_heat_kw=[0.0] * nb, q_cool_kw=[0.0] * n, p_bat_kw=0.0,
                p_chp_kw=0.0, p_grid_kw=100.0, x_hat_next_degc=temps, eps_tilde_0=[0.0] * n)
    return StepRecord(**(base | kw))


def _delays(b: Building) -> dict[AlarmRule, float]:
    a = b.alarms
    return {AlarmRule.zone_band: a.zone_delay_s, AlarmRule.server_band: a.server_delay_s,
            AlarmRule.point_quality: a.point_delay_s,
            AlarmRule.degraded_cycle: a.degraded_delay_s,
            AlarmRule.solver_failed: a.solver_delay_s}


def _run(b: Building, steps: list[StepRecord], states=None):
    states = {} if states is None else states
    return evaluate(states, step_observations(b, "r1", steps), _delays(b)), states


def test_the_defaults_and_the_description_fingerprint(building):
    assert building.alarms == Alarms()
    assert (building.alarms.zone_band_k, building.alarms.zone_delay_s) == (3.0, 3600.0)
    assert "alarms" not in building.model_dump()          # defaults: left out of the dump
    assert building.fingerprint() == "379a609616ae3129"
    other = building.model_copy(update={"alarms": Alarms(zone_band_k=2.0)})
    assert other.model_dump()["alarms"]["zone_band_k"] == 2.0


def test_a_zone_8_k_off_for_the_delay_raises_and_clears_when_back(building):
    zone = "office_north"
    ref = building.ocp.theta_set_degc
    # off (ref + 8 K) at steps 2..6, back at 7; 30-min steps, delay 1 h
    steps = [_step(building, k, {zone: ref + 8.0} if 2 <= k <= 6 else None) for k in range(10)]
    events, states = _run(building, steps)
    assert [type(e) for e in events] == [Raised, Cleared]
    raised, cleared = events
    assert raised.obs.rule is AlarmRule.zone_band and raised.obs.subject == zone
    # independent reference: the first step whose off-time since step 2 reaches 3600 s
    first_off = T0 + 2 * TS
    expected = next(T0 + k * TS for k in range(2, 7)
                    if (T0 + k * TS - first_off).total_seconds() >= 3600)
    assert raised.obs.time_us == int(expected.timestamp() * 1e6)          # step 4
    assert raised.since_us == int(first_off.timestamp() * 1e6)
    assert raised.obs.run_id == "r1" and "+8.0 K" in raised.obs.text
    assert cleared.end_us == int((T0 + 7 * TS).timestamp() * 1e6)
    assert not states[("zone_band", zone, "r1")].active


def test_off_for_less_than_the_delay_raises_nothing(building):
    ref = building.ocp.theta_set_degc
    steps = [_step(building, k, {"office_north": ref - 5.0} if k in (2, 3) else None)
             for k in range(6)]
    assert _run(building, steps)[0] == []               # off 30 min < 1 h
    # exactly at the band is inside it
    at_band = [_step(building, k, {"office_north": ref + 3.0}) for k in range(6)]
    assert _run(building, at_band)[0] == []


def test_split_batches_judge_as_one_and_a_resent_step_is_not_judged_again(building):
    ref = building.ocp.theta_set_degc
    steps = [_step(building, k, {"office_north": ref + 8.0} if 2 <= k <= 6 else None)
             for k in range(10)]
    whole, _ = _run(building, steps)
    states: dict = {}
    parts = []
    for chunk in (steps[:3], steps[3:5], steps[5:8], steps[8:]):
        parts += _run(building, chunk, states)[0]
    assert parts == whole
    assert _run(building, steps[4:6], states)[0] == []    # re-sent: nothing new


def test_server_band_degraded_and_solver_rules(building):
    steps = [_step(building, 0), _step(building, 1, {"server_1": 23.5}),
             _step(building, 2, degraded=["solver_failed: infeasible",
                                          "estimator_unavailable: down"]),
             _step(building, 3)]
    events, _ = _run(building, steps)
    got = [(type(e).__name__, e.obs.rule.value if isinstance(e, Raised) else e.key[0])
           for e in events]
    assert got == [("Raised", "server_band"), ("Cleared", "server_band"),
                   ("Raised", "solver_failed"), ("Raised", "degraded_cycle"),
                   ("Cleared", "solver_failed"), ("Cleared", "degraded_cycle")]
    solver = events[2]
    assert isinstance(solver, Raised) and "infeasible" in solver.obs.text


def test_a_point_stale_for_the_delay_raises(building):
    us = 60_000_000
    rows = [{"gateway": "gw", "point": "p_pv_kw", "time_utc_us": i * us,
             "quality": "good" if i < 2 or i > 20 else ("stale" if i % 2 else "comm_fail")}
            for i in range(25)]
    events = evaluate({}, trend_observations(rows), _delays(building))
    assert [type(e) for e in events] == [Raised, Cleared]
    assert events[0].obs.time_us == 17 * us             # bad from minute 2, 15 min delay
    assert events[0].obs.source == "gateway:gw"
    assert events[1].end_us == 21 * us


def test_a_condition_state_moves_forward_only():
    st = {("zone_band", "z", "r"): ConditionState(since_us=None, last_us=100, active=False)}
    assert evaluate(st, [], {}) == []


def test_a_server_zone_a_few_tenths_past_its_band_raises_nothing(building):
    """The controller keeps a server zone at its band's edge: within the margin, no alarm;
    past it, one."""
    lo, hi = building.ocp.server_band_degc
    margin = building.alarms.server_margin_k
    assert margin > 0
    inside = [_step(building, 0, {"server_1": hi + 0.9 * margin}),
              _step(building, 1, {"server_2": lo - 0.9 * margin})]
    assert _run(building, inside)[0] == []
    past = [_step(building, 0, {"server_1": hi + 1.1 * margin}), _step(building, 1)]
    got = [type(e).__name__ for e in _run(building, past)[0]]
    assert got == ["Raised", "Cleared"]
