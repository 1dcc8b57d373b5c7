"""The control cycle on fakes: residuals, ε̃, degradation, idempotence, the month's peak."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest

from services.controller.cycle import MONTH_PEAK_KEY, Controller
from services.controller.fakes import FakeEstimator, FakeGateway, FakeRecorder
from services.controller.ocp import OcpResult
from services.controller.solving import OcpPool
from shared.building import Building
from shared.errors import Conflict, Unavailable
from shared.model import discrete_model, q_other_kw
from shared.schemas.controller import CycleRequest

HORIZON = 8   # short horizons keep these tests fast; the OCP itself is tested in integration


def make(building: Building, pool: OcpPool, *, extra=None, eps=None,
         start=datetime(2023, 1, 10, tzinfo=UTC)):
    gw = FakeGateway(building, extra_eps_k=extra, start_utc=start)
    est = FakeEstimator(np.zeros(building.n_zones) if eps is None else eps)
    rec = FakeRecorder()
    rec.add_run("r1")
    ctl = Controller(building, gw, est, rec, pool=pool, horizon_steps=HORIZON)
    return gw, est, rec, ctl


def req(step: int, **kw) -> CycleRequest:
    return CycleRequest(run_id="r1", simulation_id="sim-1", step=step, **kw)


def test_residual_is_the_buildings_unmodelled_heat(building: Building, pool: OcpPool) -> None:
    """The fake building adds a known ε every step; the cycle must recover it as ε(k−1)."""
    extra = np.linspace(-0.1, 0.1, building.n_zones)
    gw, _, rec, ctl = make(building, pool, extra=extra)
    first = ctl.run_cycle(req(0))
    assert first.record.residual_prev is None
    gw.advance()
    second = ctl.run_cycle(req(1))
    np.testing.assert_allclose(second.record.residual_prev, extra, atol=1e-9)
    assert rec.steps["r1"][1] == second.record


def test_x_hat_next_includes_eps_tilde_0(building: Building, pool: OcpPool) -> None:
    eps = np.full(building.n_zones, 0.2)
    _, est, _, ctl = make(building, pool, eps=eps)
    out = ctl.run_cycle(req(0, model_name="m", model_alias="active"))
    rec = out.record
    model = discrete_model(building)
    d = np.concatenate([[rec.theta_air_degc],
                        q_other_kw(building, building.ocp.theta_ground_mean_degc)])
    u = np.concatenate([rec.q_heat_kw, rec.q_cool_kw])
    hand = model.A @ np.array(rec.theta_degc) + model.B @ u + model.S @ d + eps
    np.testing.assert_allclose(rec.x_hat_next_degc, hand, atol=1e-6)
    np.testing.assert_allclose(rec.eps_tilde_0, eps)
    assert rec.model_version == est.version and est.calls[0].alias == "active"
    assert est.calls[0].features.n_rows == HORIZON
    assert out.degraded == []


def test_applied_move_follows_the_plant_rules(building: Building, pool: OcpPool) -> None:
    gw, _, _, ctl = make(building, pool)
    out = ctl.run_cycle(req(0))
    inp = gw.inputs[0]
    assert inp == out.inputs
    assert all(q >= -1e-9 for q in inp.q_heat_kw) and all(q <= 1e-9 for q in inp.q_cool_kw)
    rec = out.record
    plant = building.plant
    balance = (rec.p_grid_kw - rec.p_bat_kw + rec.p_chp_kw
               + sum(rec.q_cool_kw) / plant.eer_cooling + rec.p_dem_kw + rec.p_pv_kw)
    assert abs(balance) < 1e-6


def test_estimator_down_degrades_to_zero_eps(building: Building, pool: OcpPool) -> None:
    _, est, _, ctl = make(building, pool, eps=np.full(building.n_zones, 0.3))
    est.down = True
    out = ctl.run_cycle(req(0, model_name="m"))
    assert out.record.eps_tilde_0 == [0.0] * building.n_zones
    assert any(flag.startswith("estimator_unavailable") for flag in out.record.degraded)
    assert out.record.model_version is None
    assert out.record.solver_status == "optimal"


def test_a_strict_cycle_answers_503_naming_the_estimator_and_records_nothing(
        building: Building, pool: OcpPool) -> None:
    """A study's cycle (``strict``) does not degrade for want of ε̃; the same step sent again
    once the estimator is back gives the record the undisturbed cycle gives."""
    eps = np.full(building.n_zones, 0.3)
    gw, est, rec, ctl = make(building, pool, eps=eps)
    est.down = True
    with pytest.raises(Unavailable, match="estimator") as err:
        ctl.run_cycle(req(0, model_name="m", strict=True))
    assert err.value.extra == {"service": "estimator", "cause_code": "unavailable"}
    assert rec.steps["r1"] == {} and gw.inputs == {} and rec.writes == 0
    est.down = False
    again = ctl.run_cycle(req(0, model_name="m", strict=True))
    assert again.degraded == [] and not again.replayed
    np.testing.assert_allclose(again.record.eps_tilde_0, eps)
    _, _, _, undisturbed = make(building, pool, eps=eps)
    alone = undisturbed.run_cycle(req(0, model_name="m", strict=True)).record
    assert again.record.model_dump(exclude={"solve_time_s", "cost_terms"}) == \
        alone.model_dump(exclude={"solve_time_s", "cost_terms"})


def test_a_strict_cycle_without_an_estimator_or_with_a_bad_answer_is_503(
        building: Building, pool: OcpPool) -> None:
    gw, est, rec, _ = make(building, pool)
    no_estimator = Controller(building, gw, None, rec, pool=pool, horizon_steps=HORIZON)
    with pytest.raises(Unavailable, match="not configured"):
        no_estimator.run_cycle(req(0, model_name="m", strict=True))
    est.eps_k = np.zeros(building.n_zones + 1)   # one column too many
    shaped = Controller(building, gw, est, rec, pool=pool, horizon_steps=HORIZON)
    with pytest.raises(Unavailable, match="shape"):
        shaped.run_cycle(req(0, model_name="m", strict=True))
    assert rec.steps["r1"] == {}
    # without strict the same cycle degrades, as a building's does
    assert any(f.startswith("estimator_bad_shape")
               for f in shaped.run_cycle(req(0, model_name="m")).degraded)


def _failing(pool: OcpPool):
    def solve(inputs, solver, time_limit_s):
        return OcpResult(status="solver_error", ok=False, solver=solver, plan=None,
                         objective=None, error="SolverError: injected"), 0.0
    return solve


@pytest.mark.parametrize("process", ["same", "another"])
def test_solver_failure_applies_the_previous_plans_next_move(
        building: Building, pool: OcpPool, monkeypatch: pytest.MonkeyPatch,
        process: str) -> None:
    """The fallback is the k−1 plan's move for k, read from the k−1 record: the same whether
    the process that planned it serves step k or another one (a second worker, a restart)."""
    gw, est, recorder, ctl = make(building, pool)
    first = ctl.run_cycle(req(0))
    planned = first.record.next_move
    assert planned is not None
    gw.advance()
    fresh = OcpPool(building)
    monkeypatch.setattr(fresh, "solve", _failing(fresh))
    if process == "same":
        ctl.pool = fresh
    else:
        ctl = Controller(building, gw, est, recorder, pool=fresh, horizon_steps=HORIZON)
    out = ctl.run_cycle(req(1))
    assert any("previous plan's next move" in f for f in out.degraded)
    np.testing.assert_allclose(out.inputs.q_heat_kw, planned.q_heat_kw, atol=1e-9)
    np.testing.assert_allclose(out.inputs.q_cool_kw, planned.q_cool_kw, atol=1e-9)
    assert out.record.next_move is None   # no plan at k: a failure at k+1 uses the rule
    assert out.record.solver_status == "solver_error"
    rec = out.record
    balance = (rec.p_grid_kw - rec.p_bat_kw + rec.p_chp_kw
               + sum(rec.q_cool_kw) / building.plant.eer_cooling + rec.p_dem_kw + rec.p_pv_kw)
    assert abs(balance) < 1e-6


def test_solver_failure_without_a_plan_uses_the_rule(
        building: Building, monkeypatch: pytest.MonkeyPatch) -> None:
    fresh = OcpPool(building)
    monkeypatch.setattr(fresh, "solve", _failing(fresh))
    gw, _, rec, ctl = make(building, fresh)
    gw.theta = np.array([21.5] * 7 + [23.0, 23.0])
    out = ctl.run_cycle(req(0))
    assert any("rule-based fallback" in f for f in out.degraded)
    c = building.vector("c_th_kwh_per_k")
    expected = c[:7] * 0.5 / building.ocp.ts_h   # C·Δθ/T_s, within the zone and boiler limits
    np.testing.assert_allclose(out.inputs.q_heat_kw, expected)
    assert all(q < 0 for q in out.inputs.q_cool_kw[7:])   # server rooms above the band: cool
    assert out.inputs.p_bat_kw == 0 and out.inputs.p_chp_kw == 0
    assert rec.steps["r1"][0].degraded == out.degraded


def test_a_recorded_step_is_replayed_not_resolved(building: Building, pool: OcpPool) -> None:
    gw, _, rec, ctl = make(building, pool)
    first = ctl.run_cycle(req(0))
    again = ctl.run_cycle(req(0))
    assert again.replayed and again.record == first.record and again.inputs == first.inputs
    assert gw.put_calls == 1 and rec.writes == 1


def test_a_worker_with_an_older_record_replays_what_another_worker_recorded(
        building: Building, pool: OcpPool) -> None:
    """Two controller processes share the datastore; each caches only the record it wrote."""
    gw, est, rec, a = make(building, pool)
    b = Controller(building, gw, est, rec, pool=pool, horizon_steps=HORIZON)
    a.run_cycle(req(0))
    gw.advance()
    snapshot = (gw.step, gw.theta.copy(), gw.e_bat, gw.delivered)
    first = b.run_cycle(req(1))
    gw.advance()
    b.run_cycle(req(2))
    gw.advance()
    # the orchestrator resumes from the twin's snapshot at step 1 and reaches worker a, whose
    # last record is step 0
    gw.step, gw.theta, gw.e_bat, gw.delivered = snapshot
    gw.inputs = {0: gw.inputs[0]}
    again = a.run_cycle(req(1))
    assert again.replayed and again.record == first.record and again.inputs == first.inputs
    assert gw.put_calls == 3 and 1 not in gw.inputs   # the orchestrator applies the replay
    assert rec.writes == 3 and rec.steps["r1"][1] == first.record


def test_wrong_step_is_a_conflict_and_changes_nothing(building: Building, pool: OcpPool) -> None:
    gw, _, rec, ctl = make(building, pool)
    with pytest.raises(Conflict):
        ctl.run_cycle(req(3))
    assert gw.put_calls == 0 and rec.writes == 0


def test_month_peak_is_derived_from_records_and_resets_each_month(
        building: Building, pool: OcpPool) -> None:
    # 2023-01-31 21:00 UTC = 22:00 local; step 4 is 2023-02-01 00:00 local (a new month)
    gw, _, rec, ctl = make(building, pool, start=datetime(2023, 1, 31, 21, 0, tzinfo=UTC))
    peaks, imports = [], []
    for k in range(6):
        if k == 3:   # restart: a new controller, same datastore — the peak must survive
            ctl = Controller(building, gw, None, rec, pool=pool, horizon_steps=HORIZON)
        out = ctl.run_cycle(req(k))
        peaks.append(out.record.cost_terms[MONTH_PEAK_KEY])
        gw.advance()
        imports.append(max(gw.delivered.p_grid_kw, 0.0))
    assert peaks[0] == 0.0
    assert peaks[1] == pytest.approx(imports[0])
    assert peaks[3] == pytest.approx(max(imports[:3]))
    assert peaks[4] == 0.0   # February
    assert peaks[5] == pytest.approx(imports[4])


def test_month_peak_from_the_request_wins(building: Building, pool: OcpPool) -> None:
    _, _, _, ctl = make(building, pool)
    out = ctl.run_cycle(req(0, month_peak_kw=321.0))
    assert out.record.cost_terms[MONTH_PEAK_KEY] == 321.0


@pytest.mark.parametrize(("below_kwh", "flagged"), [(1e-10, False), (5.0, True)])
def test_battery_energy_outside_its_limits_is_clipped_and_flagged_beyond_rounding(
        building: Building, pool: OcpPool, below_kwh: float, flagged: bool) -> None:
    gw, _, _, ctl = make(building, pool)
    gw.e_bat = building.plant.e_bat_min_kwh - below_kwh
    out = ctl.run_cycle(req(0))
    assert out.record.e_bat_kwh == gw.e_bat          # the record keeps what was measured
    assert any(d.startswith("e_bat_clipped") for d in out.degraded) is flagged
    assert out.inputs.p_bat_kw >= -1e-6              # the plan starts from the lower limit
