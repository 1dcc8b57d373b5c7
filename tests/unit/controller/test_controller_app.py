"""The controller app over HTTP in-process: /solve, /cycles, problem details, no state change."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.controller.app import ControllerPorts, create_app
from services.controller.fakes import FakeEstimator, FakeGateway, FakeRecorder
from services.controller.settings import ControllerSettings
from shared.building import load_building
from shared.clients.controller import ControllerClient
from shared.errors import Conflict, InvalidInput, NotFound
from shared.schemas.controller import CycleRequest, SolveRequest

N = 6


@pytest.fixture(scope="module")
def env():
    b = load_building()
    ports = ControllerPorts(building=b, gateway=FakeGateway(b),
                            estimator=FakeEstimator(np.zeros(9)), recorder=FakeRecorder())
    ports.recorder.add_run("r1")
    app = create_app(ControllerSettings(horizon_steps=N), ports=ports)
    with TestClient(app) as tc:
        yield b, ports, tc, ControllerClient(http=tc)


def body(**over):
    base = {"theta_degc": [21.0] * 9, "e_bat_kwh": 50.0, "theta_air_degc": [3.0] * N,
            "p_dem_kw": [-250.0] * N, "p_pv_kw": [0.0] * N}
    return base | over


def test_solve_returns_plan_costs_and_diagnostics(env) -> None:
    _, _, _, client = env
    res = client.solve(SolveRequest(**body(month_peak_kw=100.0)))
    assert res.ok and res.diagnostics.status == "optimal" and res.diagnostics.iterations > 0
    assert len(res.plan.theta_degc) == N + 1 and len(res.plan.q_heat_kw[0]) == 7
    assert res.x_hat_next_degc == res.plan.theta_degc[1]
    assert res.first_move.p_grid_kw == res.plan.p_grid_kw[0]
    for key in ("comfort_k2", "server_k", "gas_boiler_eur", "gas_chp_eur", "import_eur",
                "export_credit_eur", "peak_eur", "comfort_weighted", "monetary_weighted"):
        assert key in res.cost_terms
    assert res.diagnostics.max_balance_error_kw < 1e-6


def test_solver_and_price_override(env) -> None:
    _, _, _, client = env
    cheap = client.solve(SolveRequest(**body(prices={"c_buy_eur_per_kwh": 0.0,
                                                     "c_sell_eur_per_kwh": 0.0})))
    assert cheap.cost_terms["import_eur"] == 0.0
    clar = client.solve(SolveRequest(**body(solver="clarabel")))
    piqp = client.solve(SolveRequest(**body(solver="PIQP")))
    assert clar.diagnostics.solver == "CLARABEL"
    assert clar.objective == pytest.approx(piqp.objective, rel=1e-4)


@pytest.mark.parametrize("over", [
    {"theta_degc": [21.0] * 8},                       # wrong zone count
    {"p_pv_kw": [0.0] * (N - 1)},                     # lengths differ
    {"p_dem_kw": [250.0] * N},                        # positive load
    {"p_pv_kw": [-1.0] * N},                          # negative PV
    {"theta_air_degc": [-60.0] * N},                  # impossible ambient
    {"theta_degc": [90.0] * 9},                       # impossible zone temperature
    {"e_bat_kwh": 95.0},                              # battery above its limit
    {"eps_tilde_k": [[0.0] * 9] * (N - 1)},           # ε̃ rows ≠ N
    {"solver": "NOPE"},
    {"prices": {"c_sell_eur_per_kwh": 1.0}},          # c_sell > c_buy: not convex
    {"unknown_field": 1},
])
def test_bad_solve_input_is_422_problem_details(env, over) -> None:
    _, _, tc, _ = env
    resp = tc.post("/solve", json=body(**over))
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert resp.json()["code"] == "invalid_input"


def test_nan_is_422(env) -> None:
    _, _, tc, _ = env
    raw = ('{"theta_degc": [NaN,21,21,21,21,21,21,21,21], "e_bat_kwh": 50, '
           '"theta_air_degc": [3,3,3,3,3,3], "p_dem_kw": [-1,-1,-1,-1,-1,-1], '
           '"p_pv_kw": [0,0,0,0,0,0]}')
    resp = tc.post("/solve", content=raw, headers={"Content-Type": "application/json"})
    assert resp.status_code == 422


def test_cycles_over_http_and_idempotent(env) -> None:
    _, ports, _, client = env
    out = client.cycle(CycleRequest(run_id="r1", simulation_id="sim-1", step=0))
    assert not out.replayed and out.record.step == 0
    again = client.cycle(CycleRequest(run_id="r1", simulation_id="sim-1", step=0))
    assert again.replayed and again.record == out.record
    assert ports.recorder.writes == 1


def test_a_cycle_answers_without_its_record_when_asked(env) -> None:
    """``record=false`` (what the orchestrator asks): the same cycle, the record only stored."""
    _, ports, tc, client = env
    ports.recorder.add_run("r-lean")
    writes = ports.recorder.writes
    req = CycleRequest(run_id="r-lean", simulation_id="sim-1", step=0)
    out = client.cycle(req, record=False)
    assert not out.replayed and out.record is None
    stored = ports.recorder.get_step("r-lean", 0)
    assert stored is not None and out.inputs.q_cool_kw == stored.q_cool_kw
    again = client.cycle(req, record=False)
    assert again.replayed and again.record is None and again.inputs == out.inputs
    assert ports.recorder.writes == writes + 1
    params = tc.get("/openapi.json").json()["paths"]["/cycles"]["post"]["parameters"]
    assert [(q["name"], q["in"]) for q in params] == [("record", "query")]


def test_cycle_errors_change_nothing(env) -> None:
    _, ports, tc, client = env
    before = (ports.recorder.writes, ports.gateway.put_calls)
    with pytest.raises(Conflict):
        client.cycle(CycleRequest(run_id="r1", simulation_id="sim-1", step=7))
    with pytest.raises(NotFound):
        client.cycle(CycleRequest(run_id="r1", simulation_id="nope", step=1))
    with pytest.raises(NotFound):
        client.cycle(CycleRequest(run_id="nope", simulation_id="sim-1", step=0))
    with pytest.raises(InvalidInput):
        client.cycle(CycleRequest.model_construct(run_id="r 1", simulation_id="sim-1", step=0))
    assert tc.post("/cycles", json={"run_id": "r1", "simulation_id": "sim-1",
                                    "step": 0, "model_alias": "x"}).status_code == 422
    assert (ports.recorder.writes, ports.gateway.put_calls) == before


def test_openapi_documents_the_routes(env) -> None:
    _, _, tc, client = env
    spec = tc.get("/openapi.json").json()
    assert {"/solve", "/cycles", "/solvers"} <= set(spec["paths"])
    assert "SolveRequest" in spec["components"]["schemas"]
    assert client.solvers()["default"] == "PIQP"
