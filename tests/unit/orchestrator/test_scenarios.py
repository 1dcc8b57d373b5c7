"""The study protocol of DESIGN §6: when each scenario retrains and on what."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from services.orchestrator.run.scenarios import (
    Period,
    quick_period,
    retrain_due,
    scenario,
    study_runs,
    training_selections,
    year_period,
)
from shared.building import Building, load_building

BUILDING = load_building()


def _in_zone(timezone: str) -> Building:
    """The shipped building, moved to another time zone."""
    data = BUILDING.model_dump()
    data["site"]["timezone"] = timezone
    return Building.model_validate(data)


def _due(name: str, period: Period) -> list[datetime]:
    sc = scenario(name)
    return [period.time_utc(k) for k in range(period.n_steps) if retrain_due(sc, period, k)]


def test_year_period_counts() -> None:
    p = year_period(2023, BUILDING)
    # 2023 has 365 days; plus a 7-day warm-up; DST days cancel out over a year.
    assert p.n_steps == (365 + 7) * 48
    assert p.warmup_steps == 336
    assert p.sim_start_utc == datetime(2022, 12, 24, 23, tzinfo=UTC)
    assert p.time_utc(p.warmup_steps) == datetime(2022, 12, 31, 23, tzinfo=UTC)  # 1 Jan 00:00 CET
    assert year_period(2024, BUILDING).n_steps == (366 + 7) * 48


def test_monthly_retraining_happens_at_local_month_starts() -> None:
    p = year_period(2023, BUILDING)
    s1 = _due("S1", p)
    # S1 has no data in January: 11 trainings, 1 Feb .. 1 Dec local midnight
    assert len(s1) == 11
    assert s1[0] == datetime(2023, 1, 31, 23, tzinfo=UTC)   # 1 Feb 00:00 CET
    assert s1[5] == datetime(2023, 6, 30, 22, tzinfo=UTC)   # 1 Jul 00:00 CEST
    s2 = _due("S2", p)
    assert len(s2) == 12 and s2[0] == datetime(2022, 12, 31, 23, tzinfo=UTC)


def test_a_building_elsewhere_retrains_at_its_own_month_boundaries() -> None:
    """Month starts in the building's time zone, not in Berlin's (issue 19): New York is
    UTC−5 in winter, UTC−4 in summer."""
    ny = _in_zone("America/New_York")
    s1 = _due("S1", year_period(2023, ny))
    assert s1[0] == datetime(2023, 2, 1, 5, tzinfo=UTC)     # 1 Feb 00:00 EST
    assert s1[5] == datetime(2023, 7, 1, 4, tzinfo=UTC)     # 1 Jul 00:00 EDT
    quick = study_runs(ny, quick=True)
    assert all(r.period.start_local.utcoffset() == year_period(2023, ny).start_local.utcoffset()
               for r in quick)
    s1_2023 = next(r for r in quick if r.key == ("S1", 2023))
    assert _due("S1", s1_2023.period) == [datetime(2023, 2, 1, 5, tzinfo=UTC)]


def test_the_step_comes_from_the_building() -> None:
    data = BUILDING.model_dump()
    data["ocp"]["ts_s"] = 900
    quarter = Building.model_validate(data)
    p = quick_period(2023, quarter)
    assert p.steps_per_day == 96 and p.warmup_steps == 2 * 96
    assert p.n_steps == (2 + 14) * 96
    with pytest.raises(ValueError, match="does not divide a day"):
        Period(p.start_local, p.end_local, 1.0, 7 * 60 + 1)


@pytest.mark.parametrize("name", ["S4", "S5"])
def test_once_scenarios_train_once_at_the_first_evaluated_step(name: str) -> None:
    p = year_period(2022, BUILDING)
    assert _due(name, p) == [p.time_utc(p.warmup_steps)]


def test_s0_never_trains_and_warmup_never_trains() -> None:
    p = quick_period(2023, BUILDING)
    assert _due("S0", p) == []
    for name in ("S1", "S2", "S3", "S4", "S5"):
        assert all(t >= p.time_utc(p.warmup_steps) for t in _due(name, p))


def test_quick_period_spans_a_month_boundary() -> None:
    p = quick_period(2023, BUILDING)
    assert len(_due("S1", p)) == 1     # 1 February
    assert len(_due("S2", p)) == 2     # start, 1 February


def test_training_selections() -> None:
    t = datetime(2023, 3, 31, 22, tzinfo=UTC)
    assert training_selections(scenario("S1"), run_id="r", as_of_utc=t, prior_run_id=None)[0].run_id == "r"
    s2 = training_selections(scenario("S2"), run_id="r", as_of_utc=t, prior_run_id="p")
    assert [s.run_id for s in s2] == ["p", "r"] and s2[1].end_utc == t
    first = training_selections(scenario("S2"), run_id="r", as_of_utc=t, prior_run_id="p",
                                own_has_data=False)
    assert [s.run_id for s in first] == ["p"]
    s3 = training_selections(scenario("S3"), run_id="r", as_of_utc=t, prior_run_id="p")
    assert all(s.last_months == 12 for s in s3)
    s4 = training_selections(scenario("S4"), run_id="r", as_of_utc=t, prior_run_id="p")
    assert [s.run_id for s in s4] == ["p"]
    with pytest.raises(ValueError, match="needs the S0 Y-1 run"):
        training_selections(scenario("S4"), run_id="r", as_of_utc=t, prior_run_id=None)


def test_study_protocol() -> None:
    runs = study_runs(BUILDING)
    assert [r.key for r in runs[:3]] == [("S0", 2021), ("S0", 2022), ("S0", 2023)]
    assert len(runs) == 13
    needs = {r.key: r.needs for r in runs}
    assert needs[("S2", 2022)] == (("S0", 2021),)
    assert needs[("S5", 2023)] == (("S0", 2023),)
    assert needs[("S1", 2023)] == ()
    with pytest.raises(ValueError, match="lacks"):
        study_runs(BUILDING, s0_years=(2023,), eval_years=(2023,))


def test_unknown_scenario() -> None:
    with pytest.raises(ValueError, match="unknown scenario 'S9'"):
        scenario("S9")
