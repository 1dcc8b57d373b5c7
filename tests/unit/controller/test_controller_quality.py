"""The cycle on a building whose points are not all good: hold the plan, release, resume."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest
from pydantic import ValidationError

from services.controller.cycle import (
    HELD_SINCE_KEY,
    RELEASED_KEY,
    STATE_NOT_GOOD_KEY,
    Controller,
)
from services.controller.fakes import FakeGateway, FakeObservingGateway, FakeRecorder
from shared.building import Building
from shared.plant import battery_energy_next_kwh
from shared.schemas.controller import CycleRequest
from shared.schemas.gateway import Measurement, Quality

HORIZON = 8
START = datetime(2023, 1, 10, tzinfo=UTC)


def make(building, pool, *, lease=1.5, gateway=FakeGateway):
    gw = gateway(building, start_utc=START)
    rec = FakeRecorder()
    rec.add_run("r1")
    ctl = Controller(building, gw, None, rec, pool=pool, horizon_steps=HORIZON,
                     hold_lease_cycles=lease)
    return gw, rec, ctl


def req(step: int) -> CycleRequest:
    return CycleRequest(run_id="r1", simulation_id="sim-1", step=step)


def zone(building: Building, i: int = 0) -> str:
    return f"theta_degc[{building.zone_names[i]}]"


def test_a_stale_temperature_holds_the_plan_from_its_predicted_state(building, pool):
    gw, _, ctl = make(building, pool)
    first = ctl.run_cycle(req(0))
    gw.advance()
    gw.quality = {zone(building): Quality.stale}
    gw.theta_override = np.zeros(building.n_zones)       # what the broken sensor says
    held = ctl.run_cycle(req(1))
    assert gw.put_calls == 2                               # the held plan is written
    assert any(f.startswith("held_previous_plan") and "stale" in f for f in held.degraded)
    terms = held.record.cost_terms
    assert terms[STATE_NOT_GOOD_KEY] == 1.0 and terms[HELD_SINCE_KEY] == 0.0
    assert held.record.theta_degc == [0.0] * building.n_zones   # recorded as reported
    assert held.record.residual_prev is None
    # reference: the same cycle on a gateway that measures exactly x̂(1|0) and Ê(1|0), all good
    ref_gw, _, ref = make(building, pool)
    ref.run_cycle(req(0))
    ref_gw.advance()
    ref_gw.theta = np.array(first.record.x_hat_next_degc)
    ref_gw.e_bat = battery_energy_next_kwh(first.record.e_bat_kwh, first.record.p_bat_kw,
                                          building.ocp.ts_h)
    expected = ref.run_cycle(req(1))
    assert expected.degraded == []
    np.testing.assert_allclose(held.inputs.q_heat_kw, expected.inputs.q_heat_kw, atol=1e-6)
    np.testing.assert_allclose(held.inputs.q_cool_kw, expected.inputs.q_cool_kw, atol=1e-6)
    assert held.inputs.p_bat_kw == pytest.approx(expected.inputs.p_bat_kw, abs=1e-6)
    assert held.inputs.p_chp_kw == pytest.approx(expected.inputs.p_chp_kw, abs=1e-6)


def test_after_the_lease_the_cycle_releases_and_writes_nothing(building, pool):
    gw, rec, ctl = make(building, pool)
    ctl.run_cycle(req(0))
    gw.advance()
    gw.quality = {"e_bat_kwh": Quality.comm_fail}
    ctl.run_cycle(req(1))                                   # held (k − j = 1 < 1.5)
    gw.advance()
    released = ctl.run_cycle(req(2))                        # k − j = 2: the lease has ended
    assert gw.put_calls == 2                                # nothing written at step 2
    assert any(f.startswith("released_to_local_control") and "lease" in f
               for f in released.degraded)
    r = released.record
    assert r.cost_terms[RELEASED_KEY] == 1.0 and r.solver_status == "released"
    assert (r.p_bat_kw, r.p_chp_kw, sum(r.q_heat_kw)) == (0.0, 0.0, 0.0)
    assert rec.steps["r1"][2] == r
    # still not good at step 3: released again (a released step holds no plan)
    gw.put_inputs("sim-1", released.inputs)   # the site ran itself; the fake needs inputs
    gw.advance()
    again = ctl.run_cycle(req(3))
    assert any("no previous plan" in f for f in again.degraded) and gw.put_calls == 3
    # good again: an ordinary cycle, but no residual from the state that was not good
    gw.quality = {}
    gw.put_inputs("sim-1", again.inputs)
    gw.advance()
    back = ctl.run_cycle(req(4))
    assert back.degraded == [] and back.record.residual_prev is None
    assert STATE_NOT_GOOD_KEY not in back.record.cost_terms and gw.put_calls == 5


def test_no_previous_plan_releases_at_once(building, pool):
    gw, _, ctl = make(building, pool)
    gw.quality = {zone(building, 3): Quality.out_of_range}
    out = ctl.run_cycle(req(0))
    assert gw.put_calls == 0
    assert any("out_of_range" in f and "no previous plan" in f for f in out.degraded)


def test_a_longer_lease_holds_for_more_cycles(building, pool):
    gw, _, ctl = make(building, pool, lease=3.0)
    ctl.run_cycle(req(0))
    flags = []
    for k in (1, 2, 3):
        gw.advance()
        gw.quality = {zone(building): Quality.stale}
        out = ctl.run_cycle(req(k))
        flags.append(out.degraded[0].split(":")[0])
        if k == 3:
            gw.put_inputs("sim-1", out.inputs)
    assert flags == ["held_previous_plan", "held_previous_plan", "released_to_local_control"]


def test_boundary_and_delivered_points_that_are_not_good_are_flagged_not_fatal(building, pool):
    gw, _, ctl = make(building, pool)
    ctl.run_cycle(req(0))
    gw.advance()
    gw.quality = {"p_pv_kw": Quality.comm_fail, "delivered.q_heat_kw[office_north]": Quality.stale}
    out = ctl.run_cycle(req(1))
    assert gw.put_calls == 2 and out.record.residual_prev is not None
    kinds = [f.split(":")[0] for f in out.degraded]
    assert kinds == ["boundary_not_good", "residual_planned_inputs"]


def test_one_observation_request_per_cycle_where_served(building, pool):
    gw, _, ctl = make(building, pool, gateway=FakeObservingGateway)
    ctl.run_cycle(req(0))
    assert gw.observations == 1


class NullingGateway(FakeGateway):
    """A gateway right after its start: the points in ``nulls`` were never read (null, stale)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.nulls: set[str] = set()

    def measurements(self, simulation_id: str) -> Measurement:
        data = super().measurements(simulation_id).model_dump(mode="json")
        names = self.b.zone_names
        for name in self.nulls:
            data["quality"][name] = {"quality": "stale", "detail": "not read yet"}
            field, _, zone_name = name.partition("[")
            if field == "theta_degc":
                data[field][names.index(zone_name[:-1])] = None
            elif field == "p_server_kw":
                servers = [names[i] for i in self.b.server_idx]
                data[field][servers.index(zone_name[:-1])] = None
            else:
                data[field] = None
        return Measurement.model_validate(data)


def test_never_read_points_are_null_and_recorded_as_predicted_or_forecast(building, pool):
    gw, rec, ctl = make(building, pool, gateway=NullingGateway)
    first = ctl.run_cycle(req(0))
    gw.advance()
    server = building.zone_names[building.server_idx[0]]
    gw.nulls = {zone(building, 2), "p_pv_kw", f"p_server_kw[{server}]"}
    fc = gw.forecast("sim-1", HORIZON)
    held = ctl.run_cycle(req(1))
    assert gw.put_calls == 2                               # held plan written, nothing crashed
    unread = [f for f in held.degraded if f.startswith("unread_points")]
    assert len(unread) == 1 and zone(building, 2) in unread[0] and "p_pv_kw" in unread[0]
    r = held.record
    assert r.theta_degc[2] == first.record.x_hat_next_degc[2]          # x̂(1|0)
    assert r.theta_degc[0] == gw.theta[0]                                # as measured
    assert r.p_pv_kw == fc.p_pv_kw[0] and r.p_server_kw[0] == fc.p_server_kw[0][0]
    assert rec.steps["r1"][1] == r


def test_a_never_read_state_without_a_plan_releases_with_the_initial_state(building, pool):
    gw, _, ctl = make(building, pool, gateway=NullingGateway)
    gw.nulls = {"e_bat_kwh"}
    out = ctl.run_cycle(req(0))
    assert gw.put_calls == 0 and out.record.solver_status == "released"
    assert out.record.e_bat_kwh == building.initial_state.e_bat_kwh
    assert any(f.startswith("unread_points: e_bat_kwh never read; recorded as the "
                            "description's initial state") for f in out.degraded)


def test_a_null_value_must_not_be_good(building):
    gw = FakeGateway(building, start_utc=START)
    data = gw.measurements("sim-1").model_dump(mode="json")
    data["p_pv_kw"] = None
    with pytest.raises(ValidationError, match="p_pv_kw: a null value needs a quality"):
        Measurement.model_validate(data)
    data["quality"]["p_pv_kw"] = {"quality": "stale"}
    assert Measurement.model_validate(data).p_pv_kw is None
    data["theta_degc"][1] = None                           # a list: a zone not good per null
    with pytest.raises(ValidationError, match="theta_degc: 1 null value"):
        Measurement.model_validate(data)
    data["quality"][zone(building, 1)] = {"quality": "stale"}
    assert Measurement.model_validate(data).theta_degc[1] is None
