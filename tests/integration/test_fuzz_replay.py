"""What schemathesis 4.32 found against a running stack (``--checks all --seed 99``, every
phase; issue 26, items 1 and 2), replayed against the real apps in-process: every case is a
4xx with problem details, and nothing was stored.

* Timestamps near year 1 or 9999 with a UTC offset overflowed the conversion to UTC: a 500 on
  seven endpoints. A selection's ``last_months`` before a year-1 ``as_of`` was a 500 (year −3);
  a year-1 ``as_of_utc`` was answered "unknown timezone".
* The gateway read ``{"expected_step": false}`` as step 0, the twin ``true`` as step 1.
* The datastore stored a step of a 1990 run dated year 0635, zone temperatures of −82.6 and
  +84.0 °C, heating of −128.7 kW, cooling of +24.7 kW, a server load of −2,628 kW,
  ``solver_iterations`` 8.4·10⁸, unknown keys in ``cost_terms`` and ``degraded``, and marked a
  run finished with no step.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import fuzz_apps
import httpx
import pytest
from fastapi.testclient import TestClient

from services.datastore.synthetic import synthetic_steps
from shared.building import load_building

AUTH = {"Authorization": f"Bearer {fuzz_apps.TOKEN}"}
YEAR_1 = "0001-01-01T00:00:00+01:00"
YEAR_9999 = "9999-12-31T23:59:59-01:00"
EDGES = [YEAR_1, YEAR_9999]
RUN = "replay-2023"
MODEL = "replay-model"


@pytest.fixture(scope="module")
def apps(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, TestClient]]:
    data_dir = tmp_path_factory.mktemp("replay")
    with TestClient(fuzz_apps.datastore(data_dir), headers=AUTH) as ds, \
            TestClient(fuzz_apps.twin(data_dir), headers=AUTH) as twin, \
            TestClient(fuzz_apps.estimator(data_dir, ds), headers=AUTH) as est:
        ports = fuzz_apps.controller_ports(twin, est, ds)
        with TestClient(fuzz_apps.controller(data_dir, ports), headers=AUTH) as ctl, \
                TestClient(fuzz_apps.ui(data_dir, datastore_tc=ds, estimator_tc=est,
                                        controller_tc=ctl, twin_tc=twin), headers=AUTH) as ui, \
                TestClient(fuzz_apps.gateway(), headers=AUTH) as gw:
            b = load_building()
            ds.post("/runs", json={"run_id": RUN, "scenario": "S0", "year": 2023,
                                   "dataset": "synthetic", "code_version": "replay",
                                   "building_fingerprint": b.fingerprint()}).raise_for_status()
            yield {"datastore": ds, "twin": twin, "estimator": est, "ui": ui, "gateway": gw}


def _refused(r: httpx.Response, status: int | None = None, *, names: str | None = None
             ) -> dict[str, Any]:
    """A 4xx (``status`` if given) with RFC 9457 problem details, naming ``names``."""
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    assert status is None or r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    problem = r.json()
    assert problem["status"] == r.status_code and problem["title"]
    if names is not None:
        assert names in json.dumps(problem), problem
    return problem


def _run_state(ds: TestClient, run: str = RUN) -> tuple[str, int, int | None]:
    st = ds.get(f"/runs/{run}/status").json()
    return st["status"], st["n_steps"], st["last_step"]


# ---- item 1: timestamps at the calendar's edges, on every endpoint that takes one ----------

@pytest.mark.parametrize("stamp", EDGES)
def test_datastore_timestamps(apps: dict[str, TestClient], stamp: str) -> None:
    ds = apps["datastore"]
    before = _run_state(ds)
    for params in ({"start_utc": stamp}, {"end_utc": stamp}):
        for path in (f"/runs/{RUN}/steps", f"/runs/{RUN}/columns"):
            _refused(ds.get(path, params=params), 422, names=next(iter(params)))
    record = json.loads(synthetic_steps(1, seed=1, horizon=None)[0].model_dump_json())
    r = ds.post(f"/runs/{RUN}/steps", json={"steps": [{**record, "time_utc": stamp}]})
    _refused(r, 422, names="time_utc")
    for body, name in (({"selections": [{"run_id": RUN, "start_utc": stamp}]}, "start_utc"),
                       ({"selections": [{"run_id": RUN, "end_utc": stamp}]}, "end_utc"),
                       ({"selections": [{"run_id": RUN, "last_months": 1}],
                         "as_of_utc": stamp}, "as_of_utc")):
        _refused(ds.post("/training-data", json=body), 422, names=name)
    assert _run_state(ds) == before


@pytest.mark.parametrize("stamp", EDGES)
def test_twin_estimator_and_ui_timestamps(apps: dict[str, TestClient], stamp: str) -> None:
    twin, est, ui = apps["twin"], apps["estimator"], apps["ui"]
    _refused(twin.post("/simulations", json={"dataset": "synthetic-seed42", "year": 2023,
                                             "start_utc": stamp}), 422, names="start_utc")
    assert twin.get("/simulations").json() == []
    for body, name in (({"selections": [{"run_id": RUN}], "as_of": stamp}, "as_of"),
                       ({"selections": [{"run_id": RUN, "start_utc": stamp}]}, "start_utc")):
        _refused(est.post(f"/models/{MODEL}/versions", json=body), 422, names=name)
    _refused(est.get(f"/models/{MODEL}/versions"), 404)
    for name in ("start_utc", "end_utc"):
        _refused(ui.get("/api/history", params={"run_id": RUN, name: stamp}), 422, names=name)


def test_a_selection_window_before_the_calendar(apps: dict[str, TestClient]) -> None:
    """{"selections":[{"run_id":"x","last_months":41}],"as_of":"0001-01-02T00:00:00Z"} was a
    500 (year −3); an as-of in the API's years whose window starts before 1900 is refused
    too, by the estimator and by the datastore."""
    est, ds = apps["estimator"], apps["datastore"]
    sel = [{"run_id": "x", "last_months": 41}]
    _refused(est.post(f"/models/{MODEL}/versions",
                      json={"selections": sel, "as_of": "0001-01-02T00:00:00Z"}), 422,
             names="as_of")
    _refused(est.post(f"/models/{MODEL}/versions",
                      json={"selections": sel, "as_of": "1903-01-01T00:00:00Z"}), 422,
             names="selections.last_months")
    _refused(est.get(f"/models/{MODEL}/versions"), 404)
    p = _refused(ds.post("/training-data", json={"selections": [{"run_id": RUN,
                                                                 "last_months": 41}],
                                                 "as_of_utc": "0001-01-02T00:00:00Z"}), 422)
    assert "as_of_utc" in p["detail"] and "timezone" not in p["detail"]


# ---- item 1: a flag is not a step ----------------------------------------------------------

def test_a_flag_is_not_a_step(apps: dict[str, TestClient]) -> None:
    gw, twin = apps["gateway"], apps["twin"]
    before = gw.get("/gateway/audit").json()
    for flag in (False, True):
        _refused(gw.post("/simulations/building/advance", json={"expected_step": flag}), 422,
                 names="expected_step")
        _refused(gw.put("/simulations/building/inputs", json={
            "step": flag, "q_heat_kw": [0.0] * 7, "q_cool_kw": [0.0] * 9, "p_bat_kw": 0.0,
            "p_chp_kw": 0.0}), 422, names="step")
        _refused(twin.post("/simulations/sim-1/advance", json={"expected_step": flag}), 422,
                 names="expected_step")
    assert gw.get("/gateway/audit").json() == before      # nothing was written
    assert gw.get("/simulations/building").json()["inputs_set"] is False
    assert twin.get("/simulations").json() == []


# ---- item 2: what the datastore stored -----------------------------------------------------

def _record(**changes: Any) -> dict[str, Any]:
    rec = json.loads(synthetic_steps(1, seed=2, horizon=None)[0].model_dump_json())
    for key, value in changes.items():
        if "." in key:
            field, index = key.split(".")
            rec[field][int(index)] = value
        else:
            rec[key] = value
    return rec


@pytest.mark.parametrize(("changes", "status", "names"), [
    ({"theta_degc.0": -82.6}, 422, "theta_degc[0]"),
    ({"theta_degc.3": 84.0}, 422, "theta_degc[3]"),
    ({"q_heat_kw.0": -128.7}, 422, "q_heat_kw[0]"),
    ({"q_cool_kw.0": 24.7}, 422, "q_cool_kw[0]"),
    ({"p_server_kw.0": -2628.0}, 422, "p_server_kw[0]"),
    ({"solver_iterations": 840_000_000}, 422, "solver_iterations"),
    ({"cost_terms": {"objective": 1.0, "bonus_eur": 2.0}}, 422, "cost_terms.bonus_eur"),
    ({"degraded": ["feeling_lucky: yes"]}, 422, "degraded[0]"),
    ({"time_utc": "0635-01-01T00:00:00Z"}, 422, "time_utc"),
], ids=["zone-82.6", "zone+84", "heat-128.7", "cool+24.7", "server-2628", "iterations",
        "cost-key", "degraded-flag", "year-0635"])
def test_datastore_refuses_what_it_stored(apps: dict[str, TestClient], changes: dict[str, Any],
                                          status: int, names: str) -> None:
    ds = apps["datastore"]
    before = _run_state(ds)
    _refused(ds.post(f"/runs/{RUN}/steps", json={"steps": [_record(**changes)]}), status,
             names=names)
    assert _run_state(ds) == before
    assert ds.get(f"/runs/{RUN}/columns").json()["n_rows"] == before[1]


def test_a_1990_run_takes_no_step_of_2022_and_is_not_finished_without_one(
        apps: dict[str, TestClient]) -> None:
    ds = apps["datastore"]
    ds.post("/runs", json={"run_id": "replay-1990", "scenario": "S0", "year": 1990,
                           "dataset": "d", "code_version": "v", "building_fingerprint": "f"}
            ).raise_for_status()
    _refused(ds.post("/runs/replay-1990/steps", json={"steps": [_record()]}), 409,
             names="time_utc")                     # 2022-12-24: not within 1990 ± 1
    assert ds.patch("/runs/replay-1990", json={"status": "running"}).status_code == 200
    _refused(ds.patch("/runs/replay-1990", json={"status": "finished"}), 409, names="status")
    assert _run_state(ds, "replay-1990") == ("running", 0, None)


def test_the_replayed_run_still_takes_good_records(apps: dict[str, TestClient]) -> None:
    """The refusals above changed nothing: the run takes its records and is then finished."""
    ds = apps["datastore"]
    recs = [json.loads(r.model_dump_json()) for r in synthetic_steps(3, seed=3, horizon=None)]
    assert ds.post(f"/runs/{RUN}/steps", json={"steps": recs}).json()["written"] == 3
    assert ds.patch(f"/runs/{RUN}", json={"status": "running"}).status_code == 200
    assert ds.patch(f"/runs/{RUN}", json={"status": "finished"}).json()["status"] == "finished"
