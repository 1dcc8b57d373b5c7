"""History an operator can use (issue 30, item 4), against the seeded stack of real services:
range presets ending with the run's last step, the warm-up's spans, and the CSV export of what
is shown (the JSON answer's numbers, read back with pandas) and of every step of the period
(the datastore's own columns), bounded.
"""

from __future__ import annotations

import io
from datetime import timedelta

import httpx
import numpy as np
import pandas as pd
import pytest

from services.ui.views import UiBackend, UiPorts
from shared.errors import InvalidInput

from ui_stack import (  # isort: skip
    BUILDING, LIVE_STEPS, RUN_LIVE, RUN_YEAR, YEAR_STEPS, UiStack)

pytestmark = pytest.mark.slow

TS = timedelta(seconds=BUILDING.ocp.ts_s)


@pytest.fixture(scope="module")
def ui(ui_stack: UiStack) -> httpx.Client:
    with httpx.Client(base_url=ui_stack.ui_url, timeout=60,
                      headers={"Authorization": f"Bearer {ui_stack.token}"}) as c:
        yield c


def _csv(ui: httpx.Client, params: dict) -> pd.DataFrame:
    r = ui.get("/api/history.csv", params=params)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"].startswith("attachment; filename=")
    return pd.read_csv(io.StringIO(r.text))


@pytest.mark.parametrize(("hours", "steps"), [(24, 48), (24 * 7, 336), (24 * 30, 1440)])
def test_a_preset_ends_with_the_runs_last_step(ui: httpx.Client, ui_stack: UiStack,
                                               hours: int, steps: int) -> None:
    body = ui.get("/api/history", params={"run_id": RUN_YEAR, "last_hours": hours,
                                          "points": 4000}).json()
    last = ui_stack.clients.datastore.get_step(RUN_YEAR, YEAR_STEPS - 1)
    assert body["n_steps"] == steps and body["bucket_steps"] == 1
    assert body["run_last_utc"] == last.time_utc.isoformat()
    assert body["x_time_s"][-1] == last.time_utc.timestamp()
    assert body["x_time_s"][0] == (last.time_utc + TS - timedelta(hours=hours)).timestamp()


def test_the_year_preset_is_the_whole_synthetic_year(ui: httpx.Client) -> None:
    body = ui.get("/api/history", params={"run_id": RUN_YEAR, "last_hours": 24 * 365}).json()
    assert body["n_steps"] == YEAR_STEPS


def test_a_zoomed_range_gets_finer_buckets(ui: httpx.Client, ui_stack: UiStack) -> None:
    """What the page asks on a zoom: the zoomed range at the chart's width in pixels."""
    year = ui.get("/api/history", params={"run_id": RUN_YEAR, "points": 600}).json()
    first = ui_stack.clients.datastore.get_step(RUN_YEAR, 0).time_utc
    start, end = first + timedelta(days=100), first + timedelta(days=107)
    week = ui.get("/api/history", params={"run_id": RUN_YEAR, "points": 600,
                                          "start_utc": start.isoformat(),
                                          "end_utc": end.isoformat()}).json()
    assert year["bucket_steps"] == 59 and week["n_steps"] == 7 * 48
    assert week["bucket_steps"] == 1 and len(week["x_time_s"]) == 7 * 48
    assert week["x_time_s"][0] == start.timestamp()
    full = ui_stack.clients.datastore.read_columns(RUN_YEAR, ["theta_degc"], start_utc=start,
                                                   end_utc=end)
    assert max(week["series"]["theta_degc_2"]) == max(full["theta_degc_2"])
    assert min(week["series"]["theta_degc_2"]) == min(full["theta_degc_2"])


def test_the_warmup_spans_are_the_recorded_warmup_steps(ui: httpx.Client,
                                                        ui_stack: UiStack) -> None:
    body = ui.get("/api/history", params={"run_id": RUN_LIVE}).json()
    rows = ui_stack.clients.datastore.read_steps(RUN_LIVE)
    warm = [r for r in rows if r.warmup]
    assert warm and warm[0].step == 0 and not rows[len(warm)].warmup
    assert body["warmup_spans_s"] == [[warm[0].time_utc.timestamp(),
                                       (warm[-1].time_utc + TS).timestamp()]]
    after = ui.get("/api/history", params={"run_id": RUN_LIVE,
                                           "start_utc": rows[len(warm)].time_utc.isoformat()})
    assert after.json()["warmup_spans_s"] == []


def test_history_refusals(ui: httpx.Client) -> None:
    for path in ("/api/history", "/api/history.csv"):
        both = ui.get(path, params={"run_id": RUN_LIVE, "last_hours": 24,
                                    "start_utc": "2023-02-01T00:00:00Z"})
        assert both.status_code == 422 and both.json()["field"] == "last_hours"
        assert both.headers["content-type"].startswith("application/problem+json")
        for bad in ("0", "-1", "nan", "inf", "1e9"):
            assert ui.get(path, params={"run_id": RUN_LIVE, "last_hours": bad}).status_code == 422
        assert ui.get(path, params={"run_id": "no-such-run"}).status_code == 404
        assert ui.get(path, params={"run_id": RUN_LIVE, "start_utc": "2023-02-02T00:00:00Z",
                                    "end_utc": "2023-02-01T00:00:00Z"}).status_code == 422
    assert ui.get("/api/history.csv", params={"run_id": RUN_LIVE,
                                              "resolution": "every"}).status_code == 422


@pytest.mark.parametrize(("run_id", "group", "extra"), [
    (RUN_YEAR, "temperatures", {"points": 500}),
    (RUN_LIVE, "inputs", {"last_hours": 24}),
    (RUN_LIVE, "residuals", {}),
])
def test_the_csv_of_what_is_shown_is_the_json_answer(ui: httpx.Client, run_id: str,
                                                     group: str, extra: dict) -> None:
    params = {"run_id": run_id, "group": group, **extra}
    body = ui.get("/api/history", params=params).json()
    frame = _csv(ui, params)
    assert list(frame.columns) == ["time_utc", *body["series"]]
    assert len(frame) == len(body["x_time_s"])
    times = pd.to_datetime(frame["time_utc"], utc=True)
    assert [t.timestamp() for t in times] == body["x_time_s"]
    for name, values in body["series"].items():
        expected = np.array([np.nan if v is None else v for v in values], dtype=float)
        np.testing.assert_array_equal(frame[name].to_numpy(dtype=float), expected,
                                      err_msg=name)


def test_the_full_resolution_csv_is_every_recorded_step(ui: httpx.Client,
                                                        ui_stack: UiStack) -> None:
    frame = _csv(ui, {"run_id": RUN_LIVE, "group": "inputs", "resolution": "full",
                      "points": 16})
    cols = ui_stack.clients.datastore.read_columns(RUN_LIVE, ["time_utc", "q_heat_kw",
                                                              "p_grid_kw", "e_bat_kwh"])
    assert len(frame) == LIVE_STEPS and frame["step"].tolist() == cols["step"]
    assert (pd.to_datetime(frame["time_utc"], utc=True)
            == pd.to_datetime(pd.Series(cols["time_utc"]), utc=True)).all()
    for name in ("q_heat_kw_1", "q_heat_kw_7", "p_grid_kw", "e_bat_kwh"):
        assert frame[name].tolist() == cols[name], name


def test_the_full_resolution_csv_is_bounded(ui_stack: UiStack) -> None:
    """Above the maximum of rows a full-resolution CSV is refused before anything is sent;
    the ui's backend over the stack's real services, with a maximum of 50 rows."""
    s = ui_stack.settings
    ports = UiPorts(datastore=ui_stack.clients.datastore, estimator=ui_stack.clients.estimator,
                    controller=ui_stack.clients.controller,
                    gateway=ui_stack.clients.twin)
    backend = UiBackend(BUILDING, ports, s.data_dir, 1000)
    with pytest.raises(InvalidInput, match=f"the period holds {LIVE_STEPS} steps"):
        backend.history_csv(RUN_LIVE, "inputs", None, None, None, full=True, max_rows=50)
    first = ui_stack.clients.datastore.get_step(RUN_LIVE, 0).time_utc
    text = "".join(backend.history_csv(RUN_LIVE, "inputs", first, first + 50 * TS, None,
                                       full=True, max_rows=50))
    assert len(text.splitlines()) == 1 + 50
    # the shown buckets are never more than the points asked for: no bound needed
    shown = "".join(backend.history_csv(RUN_YEAR, "inputs", None, None, 200, max_rows=50))
    assert len(shown.splitlines()) <= 1 + 200
