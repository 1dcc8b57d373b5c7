"""A run whose controller model is another description than the controller's (issue 17: the
study with an identified model), on fakes: its A/B/S and Q_other are used for the plan,
x̂(1|k) and the recorded residual; a run without one is unchanged; a description that does not
fit, or a fingerprint that does not match, is refused with 422 and nothing is recorded; any
controller process serves it the same."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest

from services.controller.cycle import Controller
from services.controller.fakes import FakeGateway, FakeRecorder
from services.controller.solving import OcpPool
from services.orchestrator.study.records import result_digest
from shared.building import Building, model_differences
from shared.errors import InvalidInput, NotFound
from shared.model import discrete_model, q_other_kw
from shared.schemas.controller import MODEL_BUILDING_KEY, CycleRequest, EpsSource

HORIZON = 8
START = datetime(2023, 1, 10, tzinfo=UTC)


def perturbed(building: Building, *, c: float = 1.6, h_air: float = 0.7, beta: float = 1.3,
              **extra: object) -> Building:
    """The description with its thermal parameters scaled (what identify changes)."""
    data = building.model_dump(mode="python")
    for z in data["zones"]:
        z["c_th_kwh_per_k"] *= c
        z["h_air_kw_per_k"] *= h_air
        z["h_ground_kw_per_k"] *= 0.5
        if z["kind"] == "server":
            z["server_mean_kw"] *= 1.2
    for cp in data["couplings"]:
        cp["beta_kw_per_k"] *= beta
    data["version"] = building.version + "+id.test"
    data["provenance"] = {"method": "test"}
    data.update(extra)
    return Building.model_validate(data)


@pytest.fixture(scope="module")
def identified(building: Building) -> Building:
    return perturbed(building)


def setup(building: Building, pool: OcpPool, model: Building | None, *,
          physics: Building | None = None, extra=None, recorder: FakeRecorder | None = None):
    gw = FakeGateway(physics or building, extra_eps_k=extra, start_utc=START)
    rec = recorder or FakeRecorder()
    config = {} if model is None else {MODEL_BUILDING_KEY: model.model_dump(mode="json")}
    if "r1" not in rec.runs:
        rec.add_run("r1", config=config)
    ctl = Controller(building, gw, None, rec, pool=pool, horizon_steps=HORIZON)
    return gw, rec, ctl


def req(step: int, model: Building | None = None, **kw) -> CycleRequest:
    return CycleRequest(run_id="r1", simulation_id="sim-1", step=step,
                        model_building_fingerprint=None if model is None else model.fingerprint(),
                        **kw)


def one_step(b: Building, theta: list[float], theta_air: float, q_heat: list[float],
             q_cool: list[float]) -> np.ndarray:
    """x(k+1) = A x + B u + S d by hand from a description's matrices (ε = 0)."""
    m = discrete_model(b)
    d = np.concatenate([[theta_air], q_other_kw(b, b.ocp.theta_ground_mean_degc)])
    return m.A @ np.array(theta) + m.B @ np.concatenate([q_heat, q_cool]) + m.S @ d


def run(ctl: Controller, gw: FakeGateway, steps: int, model: Building | None) -> list:
    out = []
    for k in range(steps):
        out.append(ctl.run_cycle(req(k, model)).record)
        gw.advance()
    return out


def test_the_fit_check_names_what_may_not_differ(building, identified) -> None:
    assert model_differences(building, identified) == []
    other_cap = building.model_copy(update={"zones": [
        building.zones[0].model_copy(update={"q_heat_max_kw": 999.0}), *building.zones[1:]]})
    assert model_differences(building, other_cap) == [
        f"zones[{building.zones[0].name}].q_heat_max_kw"]
    plant = building.plant.model_copy(update={"p_bat_max_kw": 10.0})
    assert model_differences(building, building.model_copy(update={"plant": plant})) == [
        "plant.p_bat_max_kw"]


def test_x_hat_next_is_the_identified_models_prediction(building, pool, identified) -> None:
    _, _, ctl = setup(building, pool, identified)
    rec = ctl.run_cycle(req(0, identified)).record
    assert rec.degraded == [] and rec.solver_status == "optimal"
    args = (rec.theta_degc, rec.theta_air_degc, rec.q_heat_kw, rec.q_cool_kw)
    hand_id, hand_nom = one_step(identified, *args), one_step(building, *args)
    np.testing.assert_allclose(rec.x_hat_next_degc, hand_id, atol=1e-6)
    assert np.abs(hand_id - hand_nom).max() > 1e-2   # the two models really differ here
    assert np.abs(np.array(rec.x_hat_next_degc) - hand_nom).max() > 1e-2


def test_the_residual_is_formed_with_the_identified_model(building, pool, identified) -> None:
    """A fake plant whose physics *is* the identified description plus a known ε: the cycle
    recovers that ε exactly only if it forms ε(k−1) with the identified model."""
    extra = np.linspace(-0.05, 0.08, building.n_zones)
    gw, _, ctl = setup(building, pool, identified, physics=identified, extra=extra)
    records = run(ctl, gw, 3, identified)
    for r in records[1:]:
        np.testing.assert_allclose(r.residual_prev, extra, atol=1e-9)
    # the nominal controller on the same plant sees another residual
    gw2, _, nominal = setup(building, pool, None, physics=identified, extra=extra)
    r_nom = run(nominal, gw2, 2, None)[1]
    assert np.abs(np.array(r_nom.residual_prev) - extra).max() > 1e-3


def test_a_run_without_a_model_description_is_unchanged(building, pool, identified) -> None:
    """A nominal run never reads its run record and records exactly what a controller that
    has seen identified runs records; a description with the nominal parameters (another
    fingerprint: its provenance) gives the nominal run's records bit for bit."""
    extra = np.linspace(-0.1, 0.1, building.n_zones)
    gw, rec, ctl = setup(building, pool, None, extra=extra)
    plain = run(ctl, gw, 3, None)
    assert rec.run_reads == 0
    same = building.model_copy(update={"provenance": {"method": "copy"}})
    assert same.fingerprint() != building.fingerprint()
    # a controller that served a run with another model first, then this nominal run
    rec2 = FakeRecorder()
    rec2.add_run("r2", config={MODEL_BUILDING_KEY: perturbed(building).model_dump(mode="json")})
    rec2.add_run("r1")
    ctl2 = Controller(building, FakeGateway(building, start_utc=START, simulation_id="sim-2"),
                      None, rec2, pool=pool, horizon_steps=HORIZON)
    ctl2.run_cycle(CycleRequest(run_id="r2", simulation_id="sim-2", step=0,
                                model_building_fingerprint=perturbed(building).fingerprint()))
    gw3 = FakeGateway(building, extra_eps_k=extra, start_utc=START)
    ctl2.gateway = gw3
    again = run(ctl2, gw3, 3, None)
    assert [result_digest(r) for r in plain] == [result_digest(r) for r in again]
    gw4, _, ctl4 = setup(building, pool, same, extra=extra)
    via_bundle = run(ctl4, gw4, 3, same)
    assert [result_digest(r) for r in plain] == [result_digest(r) for r in via_bundle]


def swapped_zones(building: Building) -> Building:
    """The first two (building) zones in the other order (server zones stay last)."""
    data = perturbed(building).model_dump(mode="python")
    data["zones"][0], data["zones"][1] = data["zones"][1], data["zones"][0]
    data["initial_state"]["theta_degc"] = list(data["initial_state"]["theta_degc"])
    return Building.model_validate(data)


@pytest.mark.parametrize("change", ["zones", "capacity", "prices"])
def test_a_description_that_does_not_fit_is_refused(building, pool, change) -> None:
    ident = perturbed(building)
    if change == "zones":
        bad = swapped_zones(building)
    elif change == "capacity":
        bad = ident.model_copy(update={"zones": [
            z.model_copy(update={"q_cool_max_kw": z.q_cool_max_kw * 2}) for z in ident.zones]})
    else:
        bad = ident.model_copy(update={"prices": building.prices.model_copy(
            update={"c_buy_eur_per_kwh": 0.5})})
    gw, rec, ctl = setup(building, pool, bad)
    with pytest.raises(InvalidInput) as exc:
        ctl.run_cycle(req(0, bad))
    assert exc.value.status == 422
    assert {"zones": "zones [", "capacity": "q_cool_max_kw",
            "prices": "prices.c_buy_eur_per_kwh"}[change] in exc.value.detail
    assert rec.writes == 0 and gw.put_calls == 0 and not rec.steps["r1"]


def test_a_fingerprint_that_does_not_match_is_refused(building, pool, identified) -> None:
    gw, rec, ctl = setup(building, pool, identified)
    other = perturbed(building, c=1.5)
    with pytest.raises(InvalidInput, match="fingerprint"):
        ctl.run_cycle(req(0, other))
    bare = FakeRecorder()
    bare.add_run("r1")
    _, _, ctl2 = setup(building, pool, None, recorder=bare)
    with pytest.raises(InvalidInput, match=MODEL_BUILDING_KEY):
        ctl2.run_cycle(req(0, identified))
    with pytest.raises(NotFound):
        ctl2.run_cycle(CycleRequest(run_id="nope", simulation_id="sim-1", step=0,
                                    model_building_fingerprint=identified.fingerprint()))
    assert rec.writes == 0 and bare.writes == 0 and gw.put_calls == 0


def test_two_controllers_serving_alternate_cycles_record_the_same(
        building, pool, identified) -> None:
    extra = np.linspace(-0.1, 0.1, building.n_zones)
    gw, _, ctl = setup(building, pool, identified, extra=extra)
    one = run(ctl, gw, 4, identified)
    digests_one = [result_digest(r) for r in one]
    gw2 = FakeGateway(building, extra_eps_k=extra, start_utc=START)
    rec2 = FakeRecorder()
    rec2.add_run("r1", config={MODEL_BUILDING_KEY: identified.model_dump(mode="json")})
    a = Controller(building, gw2, None, rec2, pool=pool, horizon_steps=HORIZON)
    b = Controller(building, gw2, None, rec2, pool=OcpPool(building), horizon_steps=HORIZON)
    alternate = []
    for k in range(4):
        alternate.append((a if k % 2 == 0 else b).run_cycle(req(k, identified)).record)
        gw2.advance()
    assert [result_digest(r) for r in alternate] == digests_one
    assert rec2.run_reads == 2   # each controller built the bundle once from the run record
    # and the identified run is not the nominal one
    gw3, _, nominal = setup(building, pool, None, extra=extra)
    assert [result_digest(r) for r in run(nominal, gw3, 4, None)] != digests_one


def test_the_oracle_takes_no_model_description(identified) -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="oracle"):
        CycleRequest(run_id="r1", simulation_id="sim-1", step=0, eps_source=EpsSource.oracle,
                     model_building_fingerprint=identified.fingerprint())
