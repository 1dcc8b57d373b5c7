"""services.orchestrator.study.records: what counts as a run's result, and where two runs differ (issue 18)."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta

from services.orchestrator.study.records import (
    RUN_OWN_MODEL,
    compare_runs,
    result_digest,
    result_payload,
)
from shared.schemas.datastore import StepRecord

T0 = datetime(2023, 1, 1, tzinfo=UTC)


def record(k: int, **kw: object) -> StepRecord:
    base: dict[str, object] = dict(
        step=k, time_utc=T0 + timedelta(seconds=1800 * k), warmup=False,
        theta_degc=[21.0, 22.5], e_bat_kwh=50.0, theta_air_degc=3.0, p_dem_kw=-250.0,
        p_server_kw=[30.0], p_pv_kw=0.0, tod_h=0.5 * (k % 48), dow=6,
        q_heat_kw=[10.0], q_cool_kw=[0.0, -5.0], p_bat_kw=0.0, p_chp_kw=0.0, p_grid_kw=255.0,
        x_hat_next_degc=[21.1, 22.4], eps_tilde_0=[0.0, 0.0], solve_time_s=0.006,
        cost_terms={"objective": 20.5, "solver_overhead_s": 0.001}, model_name="S1-x",
    )
    base.update(kw)
    return StepRecord.model_validate(base)


def test_timings_are_not_part_of_the_result() -> None:
    a = record(0)
    b = record(0, solve_time_s=0.9, cost_terms={"objective": 20.5, "solver_overhead_s": 0.3})
    assert result_digest(a) == result_digest(b)
    assert "solve_time_s" not in result_payload(a)
    assert "solver_overhead_s" not in result_payload(a)["cost_terms"]


def test_the_last_bit_of_a_float_is_a_difference() -> None:
    a = record(0)
    b = record(0, theta_degc=[21.0, math.nextafter(22.5, 23.0)])
    assert result_digest(a) != result_digest(b)


def test_a_model_named_after_its_run_compares_equal_across_run_ids() -> None:
    a, b = record(0, model_name="S1-a"), record(0, model_name="S1-b")
    assert result_digest(a) != result_digest(b)
    assert result_digest(a, "S1-a") == result_digest(b, "S1-b")
    assert result_payload(a, "S1-a")["model_name"] == RUN_OWN_MODEL
    assert result_digest(a, "S1-a") != result_digest(record(0, model_name="other"), "S1-b")


def test_compare_names_the_first_step_and_the_largest_difference() -> None:
    run_a = [record(k) for k in range(5)]
    run_b = [record(0), record(1),
             record(2, q_heat_kw=[10.5]),
             record(3, q_heat_kw=[12.0], theta_degc=[21.0, 22.6]),
             record(4)]
    cmp = compare_runs(run_a, run_b)
    assert not cmp.identical
    assert (cmp.common_steps, cmp.identical_steps, cmp.first_step) == (5, 3, 2)
    assert cmp.first_leaves == ["q_heat_kw[0]"]
    q = cmp.fields["q_heat_kw"]
    assert (q.steps_differing, q.first_step, q.max_abs_step) == (2, 2, 3)
    assert q.max_abs == 2.0   # hand: |12.0 − 10.0|
    th = cmp.fields["theta_degc"]
    assert (th.steps_differing, th.first_step, th.max_abs_leaf) == (1, 3, "theta_degc[1]")
    assert math.isclose(th.max_abs, 0.1, rel_tol=1e-9)


def test_compare_reports_missing_steps_and_identical_runs() -> None:
    run = [record(k) for k in range(3)]
    assert compare_runs(run, list(reversed(run))).identical   # order of reading is irrelevant
    cmp = compare_runs(run, run[:2])
    assert not cmp.identical and cmp.only_in_a == [2] and cmp.identical_steps == 2
    cmp = compare_runs(run, [*run[:2], record(2, eps_tilde_horizon=[[0.1, 0.2]])])
    assert cmp.fields["eps_tilde_horizon"].max_abs == math.inf   # present in one run only
    assert cmp.to_json()["first_differing_step"] == 2
