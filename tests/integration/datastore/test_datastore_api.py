"""The datastore API against SQLite and PostgreSQL: runs, steps, idempotence, columns."""

from __future__ import annotations

import math
from datetime import timedelta

import numpy as np
import pandas as pd
import pytest

from services.datastore.synthetic import synthetic_steps
from shared.errors import Conflict, InvalidInput, NotFound
from shared.schemas.datastore import RunCreate, RunStatus, RunUpdate, StepRecord


def _body(tag: str, run_id: str, **kw) -> RunCreate:
    base = dict(run_id=run_id, scenario=tag, year=2022, dataset="d", building_fingerprint="f",
                code_version="v", config={"seed": 1})
    return RunCreate(**{**base, **kw})


def test_runs_create_idempotent_conflict_list_update(client, http, tag):
    body = _body(tag, f"{tag}-a")
    r1 = http.post("/runs", json=body.model_dump(mode="json"))
    assert r1.status_code == 201
    r2 = http.post("/runs", json=body.model_dump(mode="json"))
    assert r2.status_code == 200
    assert r2.json() == r1.json()
    with pytest.raises(Conflict):
        client.create_run(_body(tag, f"{tag}-a", config={"seed": 2}))
    client.create_run(_body(tag, f"{tag}-b", year=2023))
    generated = client.create_run(_body(tag, None, year=2023))
    assert generated.run_id.startswith(f"{tag}-2023-")

    assert [r.run_id for r in client.list_runs(scenario=tag)] == [
        f"{tag}-a", f"{tag}-b", generated.run_id]
    assert {r.run_id for r in client.list_runs(scenario=tag, year=2023)} == {
        f"{tag}-b", generated.run_id}

    updated = client.update_run(f"{tag}-a", RunUpdate(status=RunStatus.running,
                                                      config={"seed": 1, "note": "x"}))
    assert updated.status is RunStatus.running and updated.config["note"] == "x"
    assert [r.run_id for r in client.list_runs(scenario=tag, status=RunStatus.running)] == [
        f"{tag}-a"]
    # the creation content is what a repeated POST compares against
    assert client.create_run(body).config == {"seed": 1, "note": "x"}
    with pytest.raises(NotFound):
        client.get_run(f"{tag}-none")
    with pytest.raises(NotFound):
        client.update_run(f"{tag}-none", RunUpdate(status=RunStatus.failed))
    with pytest.raises(NotFound):
        client.run_status(f"{tag}-none")


def test_steps_round_trip_by_step_and_time(client, make_run):
    run = make_run()
    recs = synthetic_steps(40, seed=3)
    res = client.write_steps(run, recs)
    assert (res.written, res.unchanged, res.last_step) == (40, 0, 39)
    assert client.get_step(run, 7) == recs[7]
    assert client.get_step(run, 40) is None
    with pytest.raises(NotFound):
        client.get_step("no-such-run", 0)
    assert client.read_steps(run) == recs
    assert client.read_steps(run, 5, 9) == recs[5:9]
    t0 = recs[10].time_utc
    got = client.read_steps(run, start_utc=t0, end_utc=t0 + timedelta(hours=2))
    assert [r.step for r in got] == [10, 11, 12, 13]
    assert client.read_steps(run, start_step=3, end_step=20, page_steps=4) == recs[3:20]
    st = client.run_status(run)
    assert (st.status, st.last_step, st.n_steps) == (RunStatus.created, 39, 40)
    assert client.get_run(run).last_step == 39


def test_write_idempotent_and_conflict_all_or_nothing(client, http, make_run):
    run = make_run()
    recs = synthetic_steps(20, seed=4)
    client.write_steps(run, recs[:10])
    again = client.write_steps(run, recs[:10])
    assert (again.written, again.unchanged, again.last_step) == (0, 10, 9)
    # same instant written with another UTC offset is the same content
    shifted = recs[3].model_copy(update={"time_utc": recs[3].time_utc.astimezone(
        __import__("zoneinfo").ZoneInfo("Europe/Berlin"))})
    assert client.write_steps(run, [shifted]).unchanged == 1

    changed = recs[4].model_copy(update={"p_grid_kw": recs[4].p_grid_kw + 1e-9})
    r = http.post(f"/runs/{run}/steps", content='{"steps":[' + ",".join(
        x.model_dump_json() for x in [*recs[10:15], changed]) + "]}",
                  headers={"Content-Type": "application/json"})
    assert r.status_code == 409
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["steps"] == [4] and "step 4" in r.json()["detail"]
    st = client.run_status(run)
    assert (st.n_steps, st.last_step) == (10, 9)  # the new steps 10..14 were not written
    assert client.get_step(run, 4) == recs[4]

    dup = recs[12].model_copy(update={"p_bat_kw": 0.123})
    with pytest.raises(Conflict):
        client.write_steps(run, [recs[12], dup])
    assert client.run_status(run).n_steps == 10
    mixed = client.write_steps(run, [*recs[5:15], recs[12]])
    assert (mixed.written, mixed.unchanged, mixed.last_step) == (5, 5, 14)


def test_last_step_is_end_of_contiguous_steps(client, make_run):
    run = make_run()
    recs = synthetic_steps(30, seed=5)
    assert client.write_steps(run, recs[0:10]).last_step == 9
    assert client.write_steps(run, recs[15:20]).last_step == 9
    assert client.write_steps(run, recs[10:14]).last_step == 13
    assert client.write_steps(run, recs[14:15]).last_step == 19
    assert client.write_steps(run, recs[25:30]).last_step == 19
    other = make_run()
    assert client.write_steps(other, recs[5:8]).last_step == 7
    assert client.write_steps(other, recs[0:4]).last_step == 3  # recount from the new first
    assert client.write_steps(other, recs[4:5]).last_step == 7
    assert client.write_steps(other, []).last_step == 7


def test_columns_json_and_parquet(client, make_run):
    run = make_run()
    recs = synthetic_steps(25, seed=6)
    client.write_steps(run, recs)
    fields = ["time_utc", "theta_degc", "residual_prev", "p_dem_kw", "warmup", "dow",
              "degraded", "cost_terms", "solver", "objective"]
    cols = client.read_columns(run, fields)
    assert cols["step"] == list(range(25))
    for i in range(9):
        assert cols[f"theta_degc_{i + 1}"] == [r.theta_degc[i] for r in recs]
        assert cols[f"residual_prev_{i + 1}"][0] is None
        assert cols[f"residual_prev_{i + 1}"][1:] == [r.residual_prev[i] for r in recs[1:]]
    assert "theta_degc_10" not in cols
    assert cols["p_dem_kw"] == [r.p_dem_kw for r in recs]
    assert cols["time_utc"][3] == recs[3].model_dump(mode="json")["time_utc"]
    assert cols["degraded"] == [r.degraded for r in recs]
    assert cols["cost_terms"] == [r.cost_terms for r in recs]
    assert cols["warmup"] == [True] * 25 and cols["dow"] == [r.dow for r in recs]

    part = client.read_columns(run, ["p_server_kw"], 20, 25)
    assert part["step"] == [20, 21, 22, 23, 24]
    assert part["p_server_kw_2"] == [r.p_server_kw[1] for r in recs[20:]]

    frame = client.read_columns_frame(run, fields)
    assert isinstance(frame, pd.DataFrame) and len(frame) == 25
    np.testing.assert_array_equal(frame["theta_degc_9"], [r.theta_degc[8] for r in recs])
    assert math.isnan(frame["residual_prev_1"].iloc[0])
    np.testing.assert_array_equal(frame["residual_prev_1"].iloc[1:],
                                  [r.residual_prev[0] for r in recs[1:]])
    assert frame["time_utc"].iloc[5] == pd.Timestamp(recs[5].time_utc)
    assert list(frame["degraded"].iloc[0]) == recs[0].degraded

    with pytest.raises(InvalidInput):
        client.read_columns(run, ["eps_tilde_horizon"])
    with pytest.raises(InvalidInput):
        client.read_columns(run, ["nope"])
    with pytest.raises(NotFound):
        client.read_columns("no-such-run", ["p_dem_kw"])
    empty = client.read_columns(run, ["theta_degc"], 100, 200)
    assert empty == {"step": []}


def test_delivered_is_flattened_into_columns(client, make_run):
    run = make_run()
    recs = synthetic_steps(6, seed=8)
    recs[2] = recs[2].model_copy(update={"delivered": None})
    recs[3] = recs[3].model_copy(update={"delivered": {"p_grid_kw": 12.5, "q_aux_kw": [1.0, 2.0]}})
    client.write_steps(run, recs)
    cols = client.read_columns(run, ["delivered"])
    for k, rec in enumerate(recs):
        d = rec.delivered or {}
        for key, val in d.items():
            if isinstance(val, list):
                for i, v in enumerate(val, start=1):
                    assert cols[f"delivered_{key}_{i}"][k] == v
            elif isinstance(val, float):
                assert cols[f"delivered_{key}"][k] == val
    assert all(v is None for key, vals in cols.items() if key != "step" for v in [vals[2]])
    assert cols["delivered_p_grid_kw"][3] == 12.5 and cols["delivered_q_heat_kw_3"][3] is None
    frame = client.read_columns_frame(run, ["delivered"])
    assert math.isnan(frame["delivered_q_heat_kw_1"].iloc[2])


def test_unknown_run_is_404_and_writes_nothing(client, http, make_run):
    with pytest.raises(NotFound):
        client.write_steps("no-such-run", synthetic_steps(2, seed=1))
    r = http.get("/runs/no-such-run/steps")
    assert r.status_code == 404 and r.json()["code"] == "not_found"


def _raw_step(rec: StepRecord) -> str:
    return rec.model_dump_json()


@pytest.mark.parametrize("mutate", [
    lambda s: s.replace('"p_dem_kw":', '"p_dem_kw":NaN,"x":', 1),     # NaN literal
    lambda s: s.replace('"p_grid_kw":', '"p_grid_kw":Infinity,"y":', 1),
    lambda s: s.replace('"e_bat_kwh":', '"unknown_field":1,"e_bat_kwh":', 1),
    lambda s: s.replace('"tod_h":', '"tod_h":25.0,"z":', 1),
    lambda s: s.replace('"ok":true', '"ok":NaN', 1),                    # NaN nested in JSON
    lambda s: s[:-5],                                                   # truncated JSON
    lambda s: s.replace('"time_utc":"2022-12-24T23:', '"time_utc":"2022-12-24T23:', 1)
                .replace("Z\"", "\"", 1),                               # naive timestamp
])
def test_bad_step_payloads_are_422_and_change_nothing(client, http, make_run, mutate):
    run = make_run()
    good = synthetic_steps(3, seed=7)
    client.write_steps(run, good[:1])
    bad = mutate(_raw_step(good[2]))
    body = '{"steps":[' + _raw_step(good[1]) + "," + bad + "]}"
    r = http.post(f"/runs/{run}/steps", content=body,
                  headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    st = client.run_status(run)
    assert (st.n_steps, st.last_step) == (1, 0)


def test_oversized_payload_is_413_and_changes_nothing(client, http, make_run, settings):
    run = make_run()
    recs = synthetic_steps(1, seed=8)
    filler = '{"steps":[' + ",".join([recs[0].model_dump_json()] * 1) + "]"
    body = filler + " " * (settings.max_body_bytes + 1 - len(filler)) + "}"
    r = http.post(f"/runs/{run}/steps", content=body,
                  headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert client.run_status(run).n_steps == 0


def test_bad_runs_are_422_and_change_nothing(client, http, make_run, tag):
    run = make_run()
    base = ('{"run_id":"%s","scenario":"%s","year":2022,"dataset":"d",'
            '"building_fingerprint":"f","code_version":"v","config":%s}')
    for config in ('{"a":NaN}', '{"a":[1,{"b":-Infinity}]}', '[1]'):
        r = http.post("/runs", content=base % (f"{tag}-bad", tag, config),
                      headers={"Content-Type": "application/json"})
        assert r.status_code == 422, r.text
    assert client.list_runs(scenario=tag) == [client.get_run(run)]
    r = http.patch(f"/runs/{run}", content='{"config":{"x":NaN}}',
                   headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert client.get_run(run).config == {}
    assert http.post("/runs", content=base % ("bad id!", tag, "{}"),
                     headers={"Content-Type": "application/json"}).status_code == 422


def test_bad_queries_are_4xx(http, make_run):
    run = make_run()
    assert http.get(f"/runs/{run}/steps", params={"start_step": "x"}).status_code == 422
    assert http.get(f"/runs/{run}/steps", params={"start_utc": "2022-01-01T00:00"}
                    ).status_code == 422  # naive time
    assert http.get(f"/runs/{run}/steps", params={"start_step": 5, "end_step": 2}
                    ).status_code == 422
    assert http.get(f"/runs/{run}/columns", params={"format": "xml"}).status_code == 422
    assert http.get("/runs", params={"year": 3000}).status_code == 422
    assert http.post("/runs", content='{"scenario":"S0"}').status_code == 422
    assert http.patch(f"/runs/{run}", json={"status": "weird"}).status_code == 422
    assert http.post("/training-data", json={"selections": []}).status_code == 422


def test_ready_and_openapi(http):
    assert http.get("/ready").json()["ready"] is True
    paths = http.get("/openapi.json").json()["paths"]
    for p in ["/runs", "/runs/{run_id}", "/runs/{run_id}/steps", "/runs/{run_id}/steps/{step}",
              "/runs/{run_id}/columns", "/runs/{run_id}/status", "/training-data"]:
        assert p in paths


def _reference_last_step(stored: set[int]) -> int | None:
    """The end of the consecutive steps from the run's first stored step (a plain model)."""
    if not stored:
        return None
    last = min(stored)
    while last + 1 in stored:
        last += 1
    return last


def test_batches_in_any_order_keep_last_step_and_time_axis(client, make_run):
    """Random batches — appends, gaps, steps before the first, repeats, records off the time
    axis — against a reference of the stored set: the write path's shortcuts for appending
    (one read of the steps from the batch on, the run's start kept per run) change nothing."""
    recs = synthetic_steps(40, seed=11)
    rng = np.random.default_rng(7)
    for _ in range(3):
        run, stored = make_run(), set()
        for _ in range(25):
            if rng.random() < 0.5 and stored:   # mostly appends just after the stored end
                lo = (_reference_last_step(stored) or 0) + 1 + int(rng.integers(0, 3))
                steps = list(range(lo, min(lo + int(rng.integers(1, 4)), 40)))
            else:
                steps = sorted(set(rng.integers(0, 40, int(rng.integers(1, 6))).tolist()))
            if not steps:
                continue
            batch = [recs[k] for k in steps]
            if rng.random() < 0.15 and (stored or len(batch) > 1):
                # one record off the run's time axis: nothing of the batch is written
                bad = batch[-1].model_copy(update={"time_utc": batch[-1].time_utc
                                                   + timedelta(seconds=60)})
                with pytest.raises(Conflict):
                    client.write_steps(run, [*batch[:-1], bad])
                assert client.run_status(run).n_steps == len(stored)
                continue
            res = client.write_steps(run, batch)
            assert res.written == len(set(steps) - stored)
            stored |= set(steps)
            assert res.last_step == _reference_last_step(stored)
            st = client.run_status(run)
            assert (st.last_step, st.n_steps) == (_reference_last_step(stored), len(stored))
