"""ε̃ from the twin's residual oracle (issue 17 item 4), on fakes: the passes, the plans it is
asked along, how it is recorded, a building without one, degradation, the J_mon weight."""

from __future__ import annotations

import itertools
from datetime import UTC, datetime

import numpy as np
import pytest
from pydantic import ValidationError

from services.controller.cycle import ORACLE_PASSES_KEY, Controller
from services.controller.fakes import FakeGateway, FakeOracle, FakeRecorder
from services.controller.solving import OcpPool
from services.orchestrator.study.records import result_digest
from shared.building import Building
from shared.errors import InvalidInput, Unavailable
from shared.schemas.controller import ORACLE_MODEL_NAME, CycleRequest, EpsSource

HORIZON = 8


def make(building: Building, pool: OcpPool, *, oracle: bool = True):
    extra = np.linspace(-0.08, 0.12, building.n_zones)
    gw = FakeGateway(building, extra_eps_k=extra, start_utc=datetime(2023, 1, 10, tzinfo=UTC))
    orc = FakeOracle(gw) if oracle else None
    rec = FakeRecorder()
    rec.add_run("r1")
    ctl = Controller(building, gw, None, rec, pool=pool, horizon_steps=HORIZON, oracle=orc)
    return gw, orc, rec, ctl, extra


def req(step: int, **kw) -> CycleRequest:
    return CycleRequest(run_id="r1", simulation_id="sim-1", step=step,
                        eps_source=EpsSource.oracle, **kw)


def test_oracle_eps_is_recorded_and_predicts_the_next_state(building, pool) -> None:
    gw, orc, _rec, ctl, extra = make(building, pool)
    records = []
    for k in range(4):
        out = ctl.run_cycle(req(k))
        assert out.degraded == [] and out.record.solver_status == "optimal"
        records.append(out.record)
        gw.advance()
    for r in records:
        assert r.model_name == ORACLE_MODEL_NAME and r.model_version is None
        assert r.cost_terms[ORACLE_PASSES_KEY] == 2.0
        np.testing.assert_array_equal(r.eps_tilde_horizon, np.tile(extra, (HORIZON, 1)))
    # the plan was made knowing the building's true residual: x̂(1|k) is what came
    for r, nxt in itertools.pairwise(records):
        np.testing.assert_allclose(r.x_hat_next_degc, nxt.theta_degc, atol=1e-9)
        np.testing.assert_allclose(nxt.residual_prev, r.eps_tilde_0, atol=1e-9)
    assert len(orc.calls) == 2 * 4


def test_the_oracle_is_asked_along_plans_the_record_determines(building, pool) -> None:
    """Pass 1 at step k asks along a plan solved with step k−1's recorded ε̃ shifted by one
    step; pass 2 along the plan pass 1 made, which starts with the applied move."""
    gw, orc, _, ctl, _ = make(building, pool)
    first = ctl.run_cycle(req(0))
    gw.advance()
    second = ctl.run_cycle(req(1))
    (s0a, qh0a, _), (s0b, qh0b, _), (s1a, _, _), (s1b, qh1b, _) = orc.calls
    assert (s0a, s0b, s1a, s1b) == (0, 0, 1, 1)
    np.testing.assert_allclose(qh0b[0], first.record.q_heat_kw, atol=1e-12)
    np.testing.assert_allclose(qh1b[0], second.record.q_heat_kw, atol=1e-12)
    assert qh0a.shape == (HORIZON, len(building.building_idx))


def test_two_workers_alternating_give_the_records_of_one(building, pool) -> None:
    """No plan is kept in the process: cycles served by two controllers in turn (two workers,
    or a restart) record exactly what one controller records."""
    gw, _, rec, ctl, _ = make(building, pool)
    other = Controller(building, gw, None, rec, pool=OcpPool(building), horizon_steps=HORIZON,
                       oracle=FakeOracle(gw))
    alternating = []
    for k in range(4):
        alternating.append((ctl if k % 2 == 0 else other).run_cycle(req(k)).record)
        gw.advance()
    gw1, _, _, one, _ = make(building, pool)
    single = []
    for k in range(4):
        single.append(one.run_cycle(req(k)).record)
        gw1.advance()
    for a, b in zip(alternating, single, strict=True):
        assert result_digest(a) == result_digest(b)


def test_the_number_of_passes_is_configurable(building, pool) -> None:
    gw, orc, _, ctl, _ = make(building, pool)
    for k, passes in enumerate((1, 3)):
        out = ctl.run_cycle(req(k, oracle_passes=passes))
        assert out.record.cost_terms[ORACLE_PASSES_KEY] == passes
        gw.advance()
    assert len(orc.calls) == 1 + 3


def test_a_controller_without_an_oracle_refuses_and_records_nothing(building, pool) -> None:
    gw, _, rec, ctl, _ = make(building, pool, oracle=False)
    with pytest.raises(InvalidInput, match="real building"):
        ctl.run_cycle(req(0))
    assert rec.steps["r1"] == {} and gw.put_calls == 0


def test_an_unreachable_oracle_degrades_to_zero_eps(building, pool) -> None:
    gw, orc, _, ctl, _ = make(building, pool)
    orc.down = True
    out = ctl.run_cycle(req(0))
    assert any(d.startswith("oracle_unavailable") for d in out.degraded)
    assert out.record.cost_terms[ORACLE_PASSES_KEY] == 0.0
    assert np.all(np.array(out.record.eps_tilde_horizon) == 0.0)
    assert out.record.solver_status == "optimal" and gw.put_calls == 1


def test_a_strict_cycle_with_an_unreachable_oracle_is_503_naming_the_twin(building,
                                                                         pool) -> None:
    gw, orc, rec, ctl, _ = make(building, pool)
    orc.down = True
    with pytest.raises(Unavailable, match="oracle") as err:
        ctl.run_cycle(req(0, strict=True))
    assert err.value.extra["service"] == "twin"
    assert rec.steps["r1"] == {} and gw.put_calls == 0


def test_a_model_name_does_not_go_with_the_oracle() -> None:
    with pytest.raises(ValidationError, match="takes no model_name"):
        req(0, model_name="r1")


def test_the_runs_monetary_weight_reaches_the_ocp(building, pool) -> None:
    _gw, _, _, ctl, _ = make(building, pool)
    comfort_only = ctl.run_cycle(req(0, weight_monetary=0.0)).record
    assert comfort_only.cost_terms["monetary_weighted"] == 0.0
    assert comfort_only.cost_terms["monetary_eur"] != 0.0
    _gw2, _, _, ctl2, _ = make(building, pool)
    default = ctl2.run_cycle(req(0)).record
    assert default.cost_terms["monetary_weighted"] == pytest.approx(
        building.ocp.weight_monetary * default.cost_terms["monetary_eur"])
    assert comfort_only.cost_terms["comfort_k2"] < default.cost_terms["comfort_k2"]
