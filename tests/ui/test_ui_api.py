"""Every endpoint the operator's page reads, against a seeded stack of real services.

(The page's API is fuzzed in-process, over the same real apps, by
tests/integration/test_fuzz_openapi.py.)

The numbers are checked against what the datastore, the estimator and the report files hold,
read here independently of the ui (the datastore's own columns, the CSV files).
"""

from __future__ import annotations

import csv
import json
import math
import typing
from datetime import datetime

import httpx
import numpy as np
import pytest

from services.ui import app as ui_app
from services.ui.app import SESSION_COOKIE
from services.ui.views import HISTORY_GROUPS
from shared.schemas.datastore import RunStatus

from ui_stack import (  # isort: skip
    BUILDING, FEB_1_STEP, LIVE_STEPS, RUN_LIVE, RUN_YEAR, STUDY, YEAR_STEPS, UiStack)

pytestmark = pytest.mark.slow

READS = [("/api/overview", {}), ("/api/now", {"run_id": RUN_LIVE}),
         ("/api/plan", {"run_id": RUN_LIVE}), ("/api/history", {"run_id": RUN_LIVE}),
         ("/api/models", {}), ("/api/model-usage", {"run_id": RUN_LIVE}),
         ("/api/studies", {}), (f"/api/studies/{STUDY}", {}),
         (f"/api/studies/{STUDY}/files/summary.csv", {}), ("/api/events", {"limit": 1}),
         ("/api/energy", {"run_id": RUN_LIVE})]
"""Every read the page makes (one of each)."""


def test_history_groups_are_the_schema_enum() -> None:
    assert set(typing.get_args(ui_app.HistoryGroup)) == set(HISTORY_GROUPS)


@pytest.fixture(scope="module")
def ui(ui_stack: UiStack) -> httpx.Client:
    with httpx.Client(base_url=ui_stack.ui_url, timeout=60,
                      headers={"Authorization": f"Bearer {ui_stack.token}"}) as c:
        yield c


@pytest.fixture(scope="module")
def anon(ui_stack: UiStack) -> httpx.Client:
    with httpx.Client(base_url=ui_stack.ui_url, timeout=60) as c:
        yield c


# --- auth ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("path", "params"), READS)
def test_reads_need_the_token(anon: httpx.Client, path: str, params: dict) -> None:
    r = anon.get(path, params=params)
    assert r.status_code == 401
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["code"] == "unauthorized"


def test_page_and_static_files_load_without_token(anon: httpx.Client) -> None:
    page = anon.get("/")
    assert page.status_code == 200 and "uPlot.iife.min.js" in page.text
    lib = anon.get("/static/vendor/uPlot.iife.min.js")
    assert lib.status_code == 200 and len(lib.content) > 40_000 and b"uPlot" in lib.content
    assert anon.get("/api/session").json() == {"auth_required": True, "authenticated": False}


def test_login_sets_a_session_cookie(ui_stack: UiStack) -> None:
    with httpx.Client(base_url=ui_stack.ui_url, timeout=60) as c:
        bad = c.post("/api/session", json={}, headers={"Authorization": "Bearer wrong"})
        assert bad.status_code == 401 and SESSION_COOKIE not in c.cookies
        assert c.post("/api/session", json={}).status_code == 401
        ok = c.post("/api/session", json={}, headers={"Authorization": f"Bearer {ui_stack.token}"})
        assert ok.status_code == 204
        cookie = ok.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie
        assert ui_stack.token not in cookie
        assert c.get("/api/session").json() == {"auth_required": True, "authenticated": True}
        assert c.get("/api/overview").status_code == 200          # the cookie alone reads
        c.cookies.set(SESSION_COOKIE, "9999999999." + "0" * 64)   # a forged one does not
        assert c.get("/api/overview").status_code == 401


def test_openapi_declares_401_on_every_read(ui: httpx.Client) -> None:
    doc = ui.get("/openapi.json").json()
    for path, item in doc["paths"].items():
        # /api/logout (issue 28) has no read; it needs no token
        if path.startswith("/api/") and path not in ("/api/session", "/api/logout"):
            for method, op in item.items():   # the alarm's acknowledgement is a POST
                assert "401" in op["responses"], (method, path)


# --- views ---------------------------------------------------------------------------------

def test_overview(ui: httpx.Client, ui_stack: UiStack) -> None:
    body = ui.get("/api/overview").json()
    assert body["services"] == {"datastore": True, "estimator": True, "controller": True,
                                "twin": True}
    runs = {r["run_id"]: r for r in body["runs"]}
    assert runs[RUN_LIVE]["last_step"] == LIVE_STEPS - 1
    assert runs[RUN_YEAR]["last_step"] == YEAR_STEPS - 1
    assert body["building"]["zones"] == BUILDING.zone_names


def test_now_is_the_last_record(ui: httpx.Client, ui_stack: UiStack) -> None:
    body = ui.get("/api/now", params={"run_id": RUN_LIVE}).json()
    status = ui_stack.clients.datastore.run_status(RUN_LIVE)
    rec = ui_stack.clients.datastore.get_step(RUN_LIVE, status.last_step)
    assert rec is not None and body["step"] == rec.step == LIVE_STEPS - 1
    assert [z["theta_degc"] for z in body["zones"]] == rec.theta_degc
    assert [z["zone"] for z in body["zones"]] == BUILDING.zone_names
    ref = BUILDING.ocp.theta_set_degc
    for z, theta in zip(body["zones"][:7], rec.theta_degc, strict=False):
        assert z["deviation_k"] == pytest.approx(theta - ref)
    assert body["battery"]["e_bat_kwh"] == rec.e_bat_kwh
    assert body["cycle"]["model_version"] == 1 and body["cycle"]["degraded"] == rec.degraded
    # this month's peak: the grid imports of the month's steps so far, from the columns
    cols = ui_stack.clients.datastore.read_columns(RUN_LIVE, ["time_utc", "delivered"],
                                                   start_step=FEB_1_STEP)
    delivered = [v for v in cols["delivered_p_grid_kw"][1:] if v is not None]
    # delivered over step j is reported at j+1: the imports over FEB_1 .. k−1
    assert body["grid"]["month_peak_before_kw"] == pytest.approx(max(0.0, *delivered))
    # the last day of temperatures: 48 steps, each zone
    assert body["recent"]["n_steps"] == 48 + 1
    assert body["recent"]["series"]["theta_degc_3"][-1] == rec.theta_degc[2]
    q = body["qualities"]
    assert q["available"] and q["step"] == LIVE_STEPS and q["n_points"] > 0
    assert q["n_good"] == q["n_points"] and not q["not_good"]   # the twin's are all good


def test_plan_reproduces_the_last_cycle(ui: httpx.Client, ui_stack: UiStack) -> None:
    body = ui.get("/api/plan", params={"run_id": RUN_LIVE}).json()
    k = LIVE_STEPS - 1
    rec = ui_stack.clients.datastore.get_step(RUN_LIVE, k)
    assert rec is not None and body["step"] == k
    assert "live forecast" in body["forecast_source"]   # the twin stands at k+1
    plan, n, ts_h = body["plan"], BUILDING.ocp.horizon_steps, BUILDING.ocp.ts_h
    # the re-solved plan's first move is the move the cycle recorded and applied
    assert body["first_move_max_abs_diff_kw"] < 1e-6
    np.testing.assert_allclose(plan["q_heat_kw"][0], rec.q_heat_kw, atol=1e-6)
    np.testing.assert_allclose(plan["theta_degc"][1], rec.x_hat_next_degc, atol=1e-6)
    assert len(plan["p_bat_kw"]) == n and len(plan["theta_degc"]) == n + 1
    assert len(body["x_time_s"]) == n + 1
    np.testing.assert_allclose(plan["theta_degc"][0], rec.theta_degc)
    # the battery equation by hand: E(n+1) = E(n) + P_bat(n)·T_s
    e, p = np.array(plan["e_bat_kwh"]), np.array(plan["p_bat_kw"])
    np.testing.assert_allclose(e[1:], e[:-1] + p * ts_h, atol=1e-6)
    assert body["eps_tilde_k"] == rec.eps_tilde_horizon


def test_plan_of_an_earlier_step_from_the_recorded_boundary(ui: httpx.Client,
                                                            ui_stack: UiStack) -> None:
    body = ui.get("/api/plan", params={"run_id": RUN_LIVE, "step": 30}).json()
    assert body["forecast_source"].startswith("recorded boundary")
    assert body["first_move_max_abs_diff_kw"] < 1e-6
    cols = ui_stack.clients.datastore.read_columns(RUN_LIVE, ["p_pv_kw"], start_step=30,
                                                   end_step=30 + BUILDING.ocp.horizon_steps)
    assert body["boundary"]["p_pv_kw"] == cols["p_pv_kw"]


def test_plan_refusals(ui: httpx.Client) -> None:
    r = ui.get("/api/plan", params={"run_id": "no-such-run"})
    assert r.status_code == 404 and r.headers["content-type"].startswith("application/problem")
    assert ui.get("/api/plan", params={"run_id": RUN_LIVE, "step": 10**6}).status_code == 404
    assert ui.get("/api/plan", params={"run_id": RUN_LIVE, "step": -1}).status_code == 422
    assert ui.get("/api/plan", params={"run_id": "bad id!"}).status_code == 422


def test_year_history_is_downsampled_keeping_extremes(ui: httpx.Client,
                                                      ui_stack: UiStack) -> None:
    body = ui.get("/api/history", params={"run_id": RUN_YEAR}).json()
    assert body["n_steps"] == YEAR_STEPS
    assert len(body["x_time_s"]) <= 1000 and body["bucket_steps"] == math.ceil(YEAR_STEPS / 500)
    full = ui_stack.clients.datastore.read_columns(RUN_YEAR, ["theta_degc", "theta_air_degc"])
    for name in ("theta_degc_1", "theta_degc_9", "theta_air_degc"):
        assert max(body["series"][name]) == max(full[name])
        assert min(body["series"][name]) == min(full[name])
    small = ui.get("/api/history", params={"run_id": RUN_YEAR, "group": "residuals",
                                           "points": 100}).json()
    assert len(small["x_time_s"]) <= 100 and "residual_prev_9" in small["series"]


def test_history_of_a_period(ui: httpx.Client, ui_stack: UiStack) -> None:
    params = {"run_id": RUN_LIVE, "group": "inputs", "start_utc": "2023-01-31T12:00:00Z",
              "end_utc": "2023-02-01T00:00:00Z"}
    body = ui.get("/api/history", params=params).json()
    assert body["n_steps"] == 24 and body["bucket_steps"] == 1
    rows = ui_stack.clients.datastore.read_steps(RUN_LIVE)
    window = [r for r in rows if "2023-01-31T12:00" <= r.time_utc.isoformat()[:16] < "2023-02-01T00:00"]
    assert body["series"]["p_chp_kw"] == [r.p_chp_kw for r in window]
    assert body["series"]["q_heat_kw_1"] == [r.q_heat_kw[0] for r in window]


def test_history_refusals(ui: httpx.Client) -> None:
    assert ui.get("/api/history", params={"run_id": RUN_LIVE, "group": "nope"}).status_code == 422
    assert ui.get("/api/history", params={"run_id": RUN_LIVE, "start_utc": "2023-02-02T00:00:00Z",
                                          "end_utc": "2023-02-01T00:00:00Z"}).status_code == 422
    assert ui.get("/api/history", params={"run_id": RUN_LIVE, "points": 3}).status_code == 422
    assert ui.get("/api/history", params={"run_id": RUN_LIVE,
                                          "start_utc": "1675209600"}).status_code == 422
    assert ui.get("/api/history", params={"run_id": "no-such-run"}).status_code == 404


def test_models_and_which_version_decided(ui: httpx.Client, ui_stack: UiStack) -> None:
    models = {m["name"]: m for m in ui.get("/api/models").json()}
    m = models[RUN_LIVE]
    assert m["aliases"] == {"active": 1} and [v["version"] for v in m["versions"]] == [1]
    v1 = m["versions"][0]
    lineage = ui_stack.clients.estimator.version(RUN_LIVE, 1)
    assert v1["aliases"] == ["active"] and v1["n_rows"] == lineage.n_rows
    assert v1["data_fingerprint_sha256"] == lineage.data_fingerprint_sha256
    usage = ui.get("/api/model-usage", params={"run_id": RUN_LIVE}).json()["segments"]
    assert [(s["model_version"], s["first_step"], s["last_step"]) for s in usage] == [
        (None, 0, FEB_1_STEP - 1), (1, FEB_1_STEP, LIVE_STEPS - 1)]


def test_the_models_note_where_its_version_is_shown(ui: httpx.Client,
                                                   ui_stack: UiStack) -> None:
    """Issue 30, item 6: the registry's note of a version (the orchestrator writes why it
    trained: scenario, year, step) in the models list and on the last cycle's card."""
    note = ui_stack.clients.estimator.version(RUN_LIVE, 1).note
    assert note and "S1 2023" in note
    models = {m["name"]: m for m in ui.get("/api/models").json()}
    assert models[RUN_LIVE]["versions"][0]["note"] == note
    now = ui.get("/api/now", params={"run_id": RUN_LIVE}).json()
    assert now["cycle"]["model_version"] == 1 and now["cycle"]["model_note"] == note
    # a version the registry does not hold (the synthetic year's run-x v1) has no note
    year = ui.get("/api/now", params={"run_id": RUN_YEAR}).json()
    assert year["cycle"]["model_note"] is None


def test_studies(ui: httpx.Client, ui_stack: UiStack) -> None:
    assert [s["study"] for s in ui.get("/api/studies").json()] == [STUDY]
    body = ui.get(f"/api/studies/{STUDY}").json()
    summary = next(t for t in body["tables"] if t["file"] == "summary.csv")
    with (ui_stack.settings.data_dir / "reports" / STUDY / "summary.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert [summary["header"], *summary["rows"]] == rows
    assert set(body["figures"]) == {"monthly_metrics.png", "ware_boxen.png"}
    png = ui.get(f"/api/studies/{STUDY}/files/ware_boxen.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert ui.get("/api/studies/nope").status_code == 404
    assert ui.get(f"/api/studies/{STUDY}/files/..%2F..%2Fems-up.json").status_code in (404, 422)
    assert ui.get(f"/api/studies/{STUDY}/files/nothing.png").status_code == 404
    assert ui.get("/api/studies/bad%20name").status_code == 422


def test_events_stream_the_runs(ui: httpx.Client, ui_stack: UiStack) -> None:
    with ui.stream("GET", "/api/events", params={"limit": 1}) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        text = r.read().decode()
    event, data = text.strip().split("\n")[:2]
    assert event == "event: runs"
    marks = json.loads(data.removeprefix("data: "))["runs"]
    status = ui_stack.clients.datastore.run_status(RUN_LIVE)
    assert marks[RUN_LIVE] == [RunStatus.running.value, status.last_step]


def test_plan_of_a_held_step_starts_from_the_predicted_state(ui: httpx.Client,
                                                             ui_stack: UiStack) -> None:
    """A held step acted on x̂(k|k−1), Ê(k|k−1) of the previous plan; a released one had none."""
    from services.datastore.synthetic import synthetic_steps
    from shared.schemas.datastore import RunCreate

    run_id, held, released = "held-synthetic", 5, 7
    steps = synthetic_steps(60, seed=5, horizon=BUILDING.ocp.horizon_steps)
    steps[held] = steps[held].model_copy(update={
        "cost_terms": {**steps[held].cost_terms, "state_not_good": 1.0, "held_since_step": 4.0},
        "degraded": ["held_previous_plan: test"]})
    steps[released] = steps[released].model_copy(update={
        "solver_status": "released", "cost_terms": {"released": 1.0, "state_not_good": 1.0}})
    ds = ui_stack.clients.datastore
    ds.create_run(RunCreate(run_id=run_id, scenario="S0", year=2023, dataset="synthetic-seed42",
                            building_fingerprint=BUILDING.fingerprint(), code_version="synthetic"))
    ds.write_steps(run_id, steps)
    body = ui.get("/api/plan", params={"run_id": run_id, "step": held}).json()
    prev = steps[held - 1]
    assert body["state_from"].startswith("held")
    np.testing.assert_allclose(body["plan"]["theta_degc"][0], prev.x_hat_next_degc)
    e_next = prev.e_bat_kwh + prev.p_bat_kw * BUILDING.ocp.ts_h   # the battery equation by hand
    e_next = min(max(e_next, BUILDING.plant.e_bat_min_kwh), BUILDING.plant.e_bat_max_kwh)
    assert body["plan"]["e_bat_kwh"][0] == pytest.approx(e_next)
    assert body["recorded_degraded"] == ["held_previous_plan: test"]
    r = ui.get("/api/plan", params={"run_id": run_id, "step": released})
    assert r.status_code == 409 and "released" in r.json()["detail"]


def test_the_page_session_cannot_read_the_state_file(ui_stack: UiStack) -> None:
    """Issue 28: with a report.md at the data directory's root, ``%2E%2E`` was a study and
    its ``ems-up.json`` (the token) a file of it, for the page's session cookie alone."""
    data_dir = ui_stack.settings.data_dir
    planted = data_dir / "report.md"
    planted.write_text("planted by the test")
    try:
        with httpx.Client(base_url=ui_stack.ui_url, timeout=60) as c:
            assert c.post("/api/session", json={}, headers={
                "Authorization": f"Bearer {ui_stack.token}"}).status_code == 204
            for path in ("/api/studies/%2E%2E/files/ems-up.json", "/api/studies/%2E%2E",
                         "/api/studies/%2E%2E/files/report.md"):
                r = c.get(path)
                assert b"%2E%2E" in r.request.url.raw_path     # sent as the finding did
                assert r.status_code in (404, 422), (path, r.status_code)
                assert r.headers["content-type"].startswith("application/problem+json")
                assert ui_stack.token not in r.text and "planted" not in r.text
                assert str(data_dir.resolve()) not in r.text
            assert c.post("/api/logout").status_code == 204
            assert c.get(f"/api/studies/{STUDY}").status_code == 401
    finally:
        planted.unlink()


def test_plan_of_a_step_past_the_live_forecast_from_the_data_set(ui: httpx.Client,
                                                                 ui_stack: UiStack) -> None:
    """Steps k..k+N−1 not all recorded and the twin past k+1 (a finished run's last steps,
    or a live run that moved on): the forecast is the run's data set, the twin's own source,
    so the re-solve gives the recorded first move again (it was a 409 before issue 30)."""
    k = LIVE_STEPS - 5
    body = ui.get("/api/plan", params={"run_id": RUN_LIVE, "step": k}).json()
    assert body["step"] == k and body["forecast_source"].startswith("data set ")
    assert body["first_move_max_abs_diff_kw"] < 1e-6
    n = BUILDING.ocp.horizon_steps
    assert len(body["forecast_time_utc"]) == n and len(body["boundary"]["p_dem_kw"]) == n
    # the data set's rows for the recorded steps are the recorded boundary
    cols = ui_stack.clients.datastore.read_columns(
        RUN_LIVE, ["time_utc", "theta_air_degc", "p_dem_kw", "p_pv_kw"], start_step=k,
        end_step=k + n)
    m = len(cols["step"])
    assert m == LIVE_STEPS - k
    for f in ("theta_air_degc", "p_dem_kw", "p_pv_kw"):
        np.testing.assert_allclose(body["boundary"][f][:m], cols[f])
    assert [datetime.fromisoformat(t) for t in body["forecast_time_utc"][:m]] == [
        datetime.fromisoformat(t) if isinstance(t, str) else t for t in cols["time_utc"]]


def test_energy_per_month_is_the_reports_kpis(ui: httpx.Client, ui_stack: UiStack) -> None:
    """Issue 30, item 5: the page's monthly energy and cost are the report's numbers for the
    same run (``ems report``'s own reading and tables: monthly_energy.csv and kpis.csv); the
    days add up to the months; PV and the battery by hand from the recorded columns."""
    from services.orchestrator.study.datastore_io import read_study_inputs
    from services.orchestrator.study.report import study_tables

    runs, frames = read_study_inputs(ui_stack.clients.datastore, [RUN_LIVE], BUILDING,
                                     delivered=True)
    tables = study_tables(runs, frames, BUILDING)
    month = ui.get("/api/energy", params={"run_id": RUN_LIVE, "period": "month"}).json()
    ref = tables.monthly_energy.set_index("month")
    assert [r["month"] for r in month["rows"]] == list(ref.index) == ["2023-01", "2023-02"]
    for row in month["rows"]:
        for col in ("grid_import_kwh", "grid_export_kwh", "gas_boiler_kwh", "gas_chp_kwh",
                    "gas_total_kwh", "chp_electricity_kwh", "energy_cost_eur",
                    "peak_import_kw", "peak_cost_eur", "total_cost_eur", "n_steps"):
            assert row[col] == pytest.approx(float(ref.loc[row["month"], col]), rel=1e-12), col
    kpis = tables.kpis.iloc[0]
    for col in ("grid_import_kwh", "gas_total_kwh", "total_cost_eur", "peak_import_kw"):
        assert month["totals"][col] == pytest.approx(float(kpis[col]), rel=1e-12), col
    assert month["totals"]["total_cost_eur"] == pytest.approx(
        sum(r["total_cost_eur"] for r in month["rows"]))
    day = ui.get("/api/energy", params={"run_id": RUN_LIVE, "period": "day"}).json()
    assert [r["day"] for r in day["rows"]][:2] == ["2023-01-31", "2023-02-01"]   # no warm-up
    for col in ("grid_import_kwh", "energy_cost_eur", "pv_kwh", "battery_charge_kwh"):
        assert sum(r[col] for r in day["rows"]) == pytest.approx(
            sum(r[col] for r in month["rows"])), col
    assert all(r["peak_cost_eur"] is None for r in day["rows"])
    # by hand: PV and battery throughput over the non-warm-up steps (the plan's P_bat where
    # the plant's delivered value of the next step is not recorded)
    recs = ui_stack.clients.datastore.read_steps(RUN_LIVE)
    ts_h, pv, charge, discharge = BUILDING.ocp.ts_h, 0.0, 0.0, 0.0
    for rec, nxt in zip(recs, [*recs[1:], None], strict=True):
        if rec.warmup:
            continue
        p_bat = None if nxt is None else (nxt.delivered or {}).get("p_bat_kw")
        p_bat = rec.p_bat_kw if p_bat is None else p_bat
        pv += rec.p_pv_kw * ts_h
        charge += max(p_bat, 0.0) * ts_h
        discharge += max(-p_bat, 0.0) * ts_h
    assert sum(r["pv_kwh"] for r in month["rows"]) == pytest.approx(pv)
    assert sum(r["battery_charge_kwh"] for r in month["rows"]) == pytest.approx(charge)
    assert sum(r["battery_discharge_kwh"] for r in month["rows"]) == pytest.approx(discharge)
    assert pv > 0 and charge + discharge > 0


def test_energy_refusals(ui: httpx.Client) -> None:
    r = ui.get("/api/energy", params={"run_id": "no-such-run"})
    assert r.status_code == 404 and r.headers["content-type"].startswith("application/problem")
    assert ui.get("/api/energy", params={"run_id": RUN_LIVE, "period": "week"}
                  ).status_code == 422
