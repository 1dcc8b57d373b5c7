"""Concurrent writers lose nothing; a killed datastore process loses no committed step.

Runs against an SQLite file and PostgreSQL, with threads in one app and with several
uvicorn processes on one database.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime

import httpx
import pytest

from services.datastore import codec
from services.datastore.settings import DatastoreSettings
from services.datastore.synthetic import synthetic_steps
from services.datastore.tables import steps
from services.orchestrator.stack.processes import free_ports
from shared.clients.datastore import DatastoreClient
from shared.errors import Unavailable
from shared.schemas.datastore import RunCreate, RunStatus, RunUpdate, StepRecord

STARTUP_TIMEOUT_S = 120.0   # a service process starting on a busy machine


@contextmanager
def datastore_process(settings: DatastoreSettings) -> Iterator[tuple[subprocess.Popen, str]]:
    """A uvicorn datastore process on the given database; yields (process, base URL)."""
    port = free_ports(1)[0]
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_")}
    env.update(EMS_DATA_DIR=str(settings.data_dir),
               EMS_DATABASE_URL=settings.resolved_database_url())
    if settings.db_schema:
        env["EMS_DB_SCHEMA"] = settings.db_schema
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "services.datastore.app:create_app",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"datastore exited: {proc.stderr.read().decode()[-2000:]}")
            try:
                if httpx.get(f"{url}/ready", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("datastore did not become ready")
            time.sleep(0.1)
        yield proc, url
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stderr.close()


def _create(client: DatastoreClient, run_id: str, tag: str) -> str:
    return client.create_run(RunCreate(run_id=run_id, scenario=tag, year=2022, dataset="d",
                                       building_fingerprint="f", code_version="v")).run_id


def _write_one_by_one(client: DatastoreClient, run_id: str, recs: list[StepRecord],
                      errors: list[BaseException]) -> None:
    try:
        for rec in recs:
            client.write_steps(run_id, [rec])
    except BaseException as exc:  # reported by the test thread
        errors.append(exc)


def _write_batches(client: DatastoreClient, run_id: str, recs: list[StepRecord],
                   size: int, errors: list[BaseException]) -> None:
    try:
        for i in range(0, len(recs), size):
            client.write_steps(run_id, recs[i:i + size])
    except BaseException as exc:
        errors.append(exc)


def _run_threads(targets: list[tuple]) -> list[BaseException]:
    errors: list[BaseException] = []
    threads = [threading.Thread(target=f, args=(*args, errors)) for f, *args in targets]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    return errors


def test_concurrent_threads_lose_nothing(client, tag):
    a, b, c = (_create(client, f"{tag}-{x}", tag) for x in "abc")
    recs = synthetic_steps(120, seed=21, horizon=4)
    errors = _run_threads([
        (_write_one_by_one, client, a, recs[:60]),
        (_write_batches, client, b, recs, 7),
        # two writers of the same run with overlapping steps: idempotent, no error
        (_write_batches, client, c, recs[:90], 9),
        (_write_batches, client, c, recs[30:], 11),
        (_write_one_by_one, client, a, recs[40:120]),
    ])
    assert errors == []
    for run_id in (a, b, c):
        assert client.read_steps(run_id) == recs
        assert client.run_status(run_id).last_step == 119


def test_two_service_processes_share_one_database(settings, tag):
    recs = synthetic_steps(80, seed=22, horizon=4)
    with datastore_process(settings) as (_, url1), datastore_process(settings) as (_, url2):
        c1, c2 = DatastoreClient(url1), DatastoreClient(url2)
        a, b = _create(c1, f"{tag}-a", tag), _create(c2, f"{tag}-b", tag)
        assert _create(c2, a, tag) == a  # the other process sees it: same run, no conflict
        errors = _run_threads([
            (_write_one_by_one, c1, a, recs[:50]),
            (_write_one_by_one, c2, b, recs),
            (_write_batches, c2, a, recs[20:], 5),
            (_write_batches, c1, b, recs[::-1], 13),
        ])
        assert errors == []
        for run_id in (a, b):
            assert c1.read_steps(run_id) == recs
            assert c2.run_status(run_id).last_step == 79
        c1.close()
        c2.close()


def test_killed_process_loses_no_committed_step(settings, tag):
    recs = synthetic_steps(400, seed=23, horizon=48)
    acked: list[int] = []
    stop = threading.Event()
    with datastore_process(settings) as (proc, url):
        client = DatastoreClient(url, timeout_s=10)
        run = _create(client, f"{tag}-k", tag)

        def writer() -> None:
            for rec in recs:
                if stop.is_set():
                    return
                try:
                    client.write_steps(run, [rec])
                except Unavailable:
                    return
                acked.append(rec.step)

        t = threading.Thread(target=writer)
        t.start()
        while len(acked) < 40:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)  # kill -9 while the writer is mid-stream
        proc.wait(10)
        stop.set()
        t.join(30)
        client.close()
    assert 40 <= len(acked) < len(recs)
    with datastore_process(settings) as (_, url):
        client = DatastoreClient(url)
        stored = client.read_steps(run)
        n = len(stored)
        assert n >= len(acked)  # an unacknowledged in-flight write may also have committed
        assert stored == recs[:n]
        assert client.run_status(run).last_step == n - 1
        # resume: rewriting everything is a no-op for what is stored
        res = client.write_steps(run, recs)
        assert (res.unchanged, res.written, res.last_step) == (n, len(recs) - n, len(recs) - 1)
        client.close()


# ---- issue #11: what a fuzzer with the token wrote, and what it may no longer write --------

def _post_steps(http, run: str, records: list[dict]) -> httpx.Response:
    return http.post(f"/runs/{run}/steps", content=json.dumps({"steps": records}),
                     headers={"Content-Type": "application/json"})


def _as_dict(rec: StepRecord, **changes) -> dict:
    return {**json.loads(rec.model_dump_json()), **changes}


def _problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    return r.json()


@pytest.mark.parametrize("changes", [
    {"model_version": 10**30},                        # was an OverflowError (SQLite INTEGER)
    {"solver_iterations": 10**20},
    {"p_grid_kw": 1.7976931348623157e308},            # finite, absurd
    {"objective": 1e300},
    {"cost_terms": {"energy_eur": 1e300}},
    {"delivered": {"q_aux_kw": 10**400}},             # a number no float holds
    {"delivered": {"q_aux_kw": ["a"]}},               # was a ValueError reading /columns
    {"delivered": {"p_grid_kw": [1.0, 2.0]}},         # a known key with the wrong shape
    {"x_hat_next_degc": [6.8e299] * 9},
    {"theta_degc": [21.0] * 8},                        # the building has 9 zones
    {"q_heat_kw": [0.0] * 9},                          # and 7 heated ones
    {"e_bat_kwh": 150.0},                              # beyond the 98 kWh capacity
    {"warmup": 0},
    {"step": True},
])
def test_huge_or_impossible_values_are_422_never_500(client, http, make_run, changes):
    run = make_run()
    good = synthetic_steps(2, seed=31, horizon=4)
    client.write_steps(run, good[:1])
    problem = _problem(_post_steps(http, run, [_as_dict(good[1], **changes)]), 422)
    assert problem["code"] == "invalid_input"
    named = problem.get("field") or problem["detail"]
    assert any(key in named for key in changes), problem      # the field is named
    st = client.run_status(run)
    assert (st.n_steps, st.last_step) == (1, 0)
    cols = http.get(f"/runs/{run}/columns")
    assert cols.status_code == 200 and cols.json()["n_rows"] == 1


def test_negative_steps_with_year_130_times_into_a_finished_run_are_refused(client, http,
                                                                              make_run):
    """The quick study's S0-2023 reported last_step −99999 after such a write."""
    run = make_run()
    recs = synthetic_steps(6, seed=32, horizon=4)
    client.write_steps(run, recs)
    client.update_run(run, RunUpdate(status=RunStatus.running))
    client.update_run(run, RunUpdate(status=RunStatus.finished))
    junk = _as_dict(recs[0], step=-99999, time_utc="0130-06-01T00:00:00Z")
    assert _problem(_post_steps(http, run, [junk]), 422)["code"] == "invalid_input"
    late = synthetic_steps(1, seed=33, first_step=6, horizon=4)[0]   # on the time axis
    problem = _problem(_post_steps(http, run, [_as_dict(late)]), 409)
    assert problem["field"] == "status" and "finished" in problem["detail"]
    assert client.write_steps(run, recs).unchanged == 6               # a repeat is a no-op
    st = client.run_status(run)
    assert (st.status, st.n_steps, st.last_step) == (RunStatus.finished, 6, 5)
    assert client.read_steps(run) == recs


def test_a_step_off_the_runs_time_axis_is_409_naming_time_utc(client, http, make_run):
    run = make_run()
    recs = synthetic_steps(4, seed=34, horizon=4)
    client.write_steps(run, recs[2:3])            # the first stored step fixes the start
    shifted = _as_dict(recs[3], time_utc="2022-12-25T00:31:00Z")   # 1 min off 00:30
    problem = _problem(_post_steps(http, run, [_as_dict(recs[0]), shifted]), 409)
    assert problem["field"] == "time_utc" and problem["step"] == 3
    assert problem["expected_time_utc"] == "2022-12-25T00:30:00Z"
    assert client.run_status(run).n_steps == 1    # the batch's good step 0 was not written
    other = make_run()                            # a run without steps: the batch's first
    problem = _problem(_post_steps(http, other, [_as_dict(recs[1]), shifted]), 409)
    assert problem["field"] == "time_utc"
    assert client.run_status(other).n_steps == 0
    assert client.write_steps(run, recs).written == 3      # the right times are accepted


@pytest.mark.parametrize(("path", "refused"), [
    (["running", "finished"], ["created", "running", "failed"]),   # finished is final
    (["running", "failed"], ["created", "finished"]),
    (["running"], ["created"]),
    ([], ["finished", "failed"]),                                  # created must run first
])
def test_status_only_moves_forward(client, http, make_run, path, refused):
    run = make_run()
    client.write_steps(run, synthetic_steps(1, seed=36, horizon=None))  # finished needs a step
    for status in path:
        assert client.update_run(run, RunUpdate(status=RunStatus(status))).status.value == status
    before = client.get_run(run)
    for status in refused:
        problem = _problem(http.patch(f"/runs/{run}", json={"status": status}), 409)
        assert problem["field"] == "status" and problem["status_now"] == before.status.value
        assert client.get_run(run) == before          # nothing changed, updated_utc included
    again = client.update_run(run, RunUpdate(status=before.status))     # a retry: a no-op
    assert again == before


def test_a_failed_run_resumes_and_a_finished_runs_config_is_final(client, http, make_run):
    run = make_run(config={"seed": 1})
    client.write_steps(run, synthetic_steps(1, seed=37, horizon=None))  # finished needs a step
    for status in ("running", "failed", "running", "running", "finished"):
        assert client.update_run(run, RunUpdate(status=RunStatus(status))).status.value == status
    problem = _problem(http.patch(f"/runs/{run}", json={"config": {"seed": 2}}), 409)
    assert problem["field"] == "config"
    assert client.get_run(run).config == {"seed": 1}
    assert client.update_run(run, RunUpdate(config={"seed": 1})).config == {"seed": 1}


def test_columns_of_rows_stored_before_the_rules_read_as_null(client, http, make_run):
    """Rows with junk in ``delivered`` (written before this datastore checked it) are read,
    not a 500: what is not a number is null."""
    run = make_run()
    rec = synthetic_steps(1, seed=35, horizon=None)[0]
    junk = StepRecord.model_construct(**{**dict(rec), "delivered": {"q_aux_kw": ["a", 2.0],
                                                                     "big": 10**400}})
    store = http.app.state.store
    row = codec.record_to_row(run, junk)
    store._write_rows(run, [row], {rec.step: row["content_hash"]})
    cols = http.get(f"/runs/{run}/columns", params={"fields": "delivered"}).json()["columns"]
    assert cols["delivered_q_aux_kw_1"] == [None] and cols["delivered_q_aux_kw_2"] == [2.0]
    assert cols["delivered_big"] == [None]


# ---- issue #26: a run's period and its steps -------------------------------------------------


def _period_run(make_run, n_steps: int, start: str = "2022-12-24T23:00:00+00:00") -> str:
    """A run whose config states its period, as `ems run` / `ems study` create one."""
    return make_run(year=2023, config={"sim_start_utc": start, "n_steps": n_steps, "seed": 1})


def test_a_simulated_runs_steps_lie_in_its_period(client, http, make_run):
    run = _period_run(make_run, 4)
    recs = synthetic_steps(5, seed=40, horizon=None)       # start 2022-12-24T23:00Z, as the run
    problem = _problem(_post_steps(http, run, [_as_dict(recs[4])]), 409)
    assert problem["field"] == "step" and problem["step"] == 4      # n_steps 4: steps 0..3
    # the config's start fixes the axis, even for a first write that is not step 0
    shifted = synthetic_steps(1, seed=41, first_step=2, horizon=None,
                              start_utc=datetime(2022, 12, 25, tzinfo=UTC))[0]
    problem = _problem(_post_steps(http, run, [_as_dict(shifted)]), 409)
    assert problem["field"] == "time_utc"
    assert problem["expected_time_utc"] == "2022-12-25T00:00:00Z"
    assert client.run_status(run).n_steps == 0
    assert client.write_steps(run, recs[:4]).written == 4


def test_a_run_is_finished_only_with_its_steps(client, http, make_run):
    run = _period_run(make_run, 3)
    client.update_run(run, RunUpdate(status=RunStatus.running))
    client.write_steps(run, synthetic_steps(2, seed=42, horizon=None))
    problem = _problem(http.patch(f"/runs/{run}", json={"status": "finished"}), 409)
    assert problem["field"] == "status" and (problem["n_steps"], problem["needed_steps"]) == (2, 3)
    assert client.get_run(run).status is RunStatus.running
    client.write_steps(run, synthetic_steps(1, seed=43, first_step=2, horizon=None))
    assert client.update_run(run, RunUpdate(status=RunStatus.finished)).status.value == "finished"
    empty = make_run()                                   # no period: at least one step
    client.update_run(empty, RunUpdate(status=RunStatus.running))
    problem = _problem(http.patch(f"/runs/{empty}", json={"status": "finished"}), 409)
    assert problem["field"] == "status" and problem["needed_steps"] == 1


def test_a_runs_period_is_checked_and_fixed(client, http, make_run, tag):
    body = {"run_id": f"{tag}-p", "scenario": tag, "year": 1990, "dataset": "d",
            "building_fingerprint": "f", "code_version": "v"}
    for config, field in [({"sim_start_utc": "2023-01-01T00:00:00Z", "n_steps": 4},
                           "config.sim_start_utc"),                 # outside 1990 ± 1
                          ({"sim_start_utc": "0635-01-01T00:00:00Z"}, "config.sim_start_utc"),
                          ({"n_steps": True}, "config.n_steps"), ({"n_steps": 0}, "config.n_steps")]:
        problem = _problem(http.post("/runs", json={**body, "config": config}), 422)
        assert problem["field"] == field, problem
    assert http.get(f"/runs/{tag}-p").status_code == 404
    run = _period_run(make_run, 4)
    for change in ({"n_steps": 5}, {"sim_start_utc": "2022-12-25T00:00:00+00:00"}, {}):
        config = {"sim_start_utc": "2022-12-24T23:00:00+00:00", "n_steps": 4, "seed": 1, **change}
        if not change:
            config.pop("n_steps")
        problem = _problem(http.patch(f"/runs/{run}", json={"config": config}), 409)
        assert problem["field"].startswith("config."), problem
    assert client.update_run(run, RunUpdate(config={"sim_start_utc": "2022-12-24T23:00:00+00:00",
                                                    "n_steps": 4, "seed": 2})).config["seed"] == 2


def test_step_0_of_a_run_without_a_period_lies_in_its_year(client, http, make_run):
    """The fuzzer stored a step of a 1990 run dated year 0635 (now outside the API's years)."""
    run = make_run(year=1990)
    rec = synthetic_steps(1, seed=44, horizon=None)[0]      # 2022-12-24: not 1990 ± 1
    problem = _problem(_post_steps(http, run, [_as_dict(rec)]), 409)
    assert problem["field"] == "time_utc" and "1990" in problem["detail"]
    problem = _problem(_post_steps(http, run, [_as_dict(rec, time_utc="0635-01-01T00:00:00Z")]),
                       422)
    assert "time_utc" in problem["detail"]
    assert client.run_status(run).n_steps == 0
    late = make_run(year=2021)                                # step 0 in 2022: within 2021 ± 1
    assert client.write_steps(late, [rec]).written == 1


def test_training_data_names_the_as_of_and_the_time_zone(client, http, make_run):
    run = make_run()
    client.write_steps(run, synthetic_steps(4, seed=45, horizon=None))
    sel = {"run_id": run, "last_months": 41}
    problem = _problem(http.post("/training-data", json={
        "selections": [sel], "as_of_utc": "0001-01-02T00:00:00Z"}), 422)
    assert "as_of_utc" in problem["detail"] and "timezone" not in problem["detail"]
    problem = _problem(http.post("/training-data", json={
        "selections": [sel], "as_of_utc": "1903-01-01T00:00:00Z"}), 422)
    assert problem["field"] == "selections.last_months"            # 1899-08: before 1900
    for zone in ("Europe", "Mars/Olympus", "../etc/passwd", "x" * 300):
        problem = _problem(http.post("/training-data", json={
            "selections": [sel], "as_of_utc": "2023-01-01T00:00:00Z", "timezone": zone}), 422)
        assert problem["field"] == "timezone"


def test_a_record_stored_before_the_rules_reads_back(client, http, make_run):
    """What a fuzzer stored before the bounds meant something (year 0635, −82.6 °C) is read
    as stored, one step or many: never a 500."""
    run = make_run(year=1990)
    rec = synthetic_steps(1, seed=46, horizon=None)[0]
    junk = StepRecord.model_construct(**{**dict(rec), "time_utc": datetime(635, 1, 1, tzinfo=UTC),
                                         "theta_degc": [-82.6] * 9})
    row = codec.record_to_row(run, junk)
    with http.app.state.store.db.write() as conn:   # as an older datastore wrote it
        conn.execute(steps.insert(), {k: v for k, v in row.items()
                                      if not k.startswith("eps_tilde_horizon")})
    one = http.get(f"/runs/{run}/steps/0")
    assert one.status_code == 200 and one.json()["time_utc"].startswith("0635-01-01")
    assert http.get(f"/runs/{run}/steps").json()[0]["theta_degc"][0] == -82.6
