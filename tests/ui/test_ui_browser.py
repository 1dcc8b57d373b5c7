"""The operator's page in a real browser: headless Chromium driven by Playwright.

Every view loads with no console error and no Content-Security-Policy violation and plots
data of the seeded run; logging out ends the session (issue 28); a screenshot of each is saved — to ``$EMS_UI_SCREENSHOT_DIR`` when set (``docs/ui`` for the closing note), else to
the test's tmp dir. The year's history view measures its time to first render; History's
presets, zoom, reference lines, warm-up, live following and CSV links are tested at the end.

Needs the Debian package ``chromium`` (``/usr/bin/chromium``) and the ``playwright`` package
(in ``.[test]``); skipped with the reason when either is missing. Playwright's
own browser download (``playwright install``) is never used.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest

from services.datastore.synthetic import synthetic_steps
from shared.auth import TOKEN_STORE_NAME, Scope, create_token
from shared.schemas.datastore import RunCreate, RunStatus, RunUpdate, StepRecord

from ui_stack import (  # isort: skip
    BUILDING, DATASET, LIVE_STEPS, RUN_LIVE, RUN_YEAR, YEAR_STEPS, UiStack)

CHROMIUM = os.environ.get("EMS_UI_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
try:
    from playwright.sync_api import Browser, BrowserContext, Page, expect, sync_playwright
except ImportError:   # pragma: no cover - depends on the environment
    sync_playwright = None

pytestmark = [
    pytest.mark.browser, pytest.mark.slow,
    pytest.mark.skipif(sync_playwright is None,
                       reason="the playwright package is not installed (pip install -e '.[test]')"),
    pytest.mark.skipif(not Path(CHROMIUM).is_file(),
                       reason=f"no Chromium at {CHROMIUM} (apt-get install chromium)"),
]

VIEWS = ("now", "plan", "history", "models", "study")
RENDER_TIMEOUT_MS = 60_000
CSP_WATCH = """document.addEventListener("securitypolicyviolation", (e) => {
  (window.emsCspViolations = window.emsCspViolations || []).push(
    `${e.effectiveDirective} ${e.blockedURI} ${e.sourceFile}:${e.lineNumber}`);
});"""
"""Runs before the page's scripts (Playwright's init script): every CSP violation it sees."""


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = os.environ.get("EMS_UI_SCREENSHOT_DIR")
    path = Path(out) if out else tmp_path_factory.mktemp("ui-screenshots")
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    assert sync_playwright is not None
    with sync_playwright() as p:
        # --no-sandbox: the tests may run as root (CI containers), where Chromium's sandbox
        # cannot start; the page is our own.
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-dev-shm-usage"])
        yield b
        b.close()


class Watched:
    """A page and every console error and uncaught exception it produced."""

    def __init__(self, page: Page) -> None:
        self.page = page
        self.errors: list[str] = []
        page.on("console", lambda m: self.errors.append(f"console: {m.text}")
                if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))

    def rendered(self, view: str) -> None:
        # a selector, not wait_for_function: that evaluates its string as script, which the
        # page's CSP (no 'unsafe-eval') refuses
        self.page.wait_for_selector(f"body[data-rendered-{view}]", state="attached",
                                    timeout=RENDER_TIMEOUT_MS)

    def csp_violations(self) -> list[str]:
        return self.page.evaluate("() => window.emsCspViolations || []")


def _new_context(browser: Browser) -> BrowserContext:
    ctx = browser.new_context(viewport={"width": 1400, "height": 900})
    ctx.add_init_script(CSP_WATCH)
    return ctx


def _log_in(w: Watched, ui_stack: UiStack) -> None:
    w.page.goto(ui_stack.ui_url + "/")
    w.page.wait_for_selector("#login:not([hidden])")
    w.page.fill("#token", ui_stack.token)
    w.page.click("#login-form button")
    w.rendered("now")


@pytest.fixture(scope="module")
def context(browser: Browser, ui_stack: UiStack) -> Iterator[BrowserContext]:
    """A logged-in browser context: the login form, posted with the token."""
    ctx = _new_context(browser)
    w = Watched(ctx.new_page())
    w.page.goto(ui_stack.ui_url + "/")
    w.page.wait_for_selector("#login:not([hidden])")
    w.page.fill("#token", "not-the-token")
    w.page.click("#login-form button")
    w.page.wait_for_selector("#login-error:not(:empty)")
    w.page.fill("#token", ui_stack.token)
    w.page.click("#login-form button")
    w.rendered("now")
    assert w.page.is_hidden("#login")
    # the refused login is the one error the browser may log (its 401)
    assert all("401" in e for e in w.errors), w.errors
    assert w.csp_violations() == []
    w.page.close()
    yield ctx
    ctx.close()


def _charts(page: Page) -> list[dict[str, Any]]:
    """Every uPlot chart on the page: its title, rows and finite values per series."""
    return page.evaluate("""() => Object.values(state.charts).map((u) => ({
        title: u.root.querySelector('.u-title')?.textContent || '',
        rows: u.data[0].length,
        values: u.data.slice(1).map((s) => (s || []).filter((v) => v !== null && Number.isFinite(v)).length),
    }))""")


@pytest.mark.parametrize("view", VIEWS)
def test_every_view_renders_the_seeded_run(context: BrowserContext, ui_stack: UiStack,
                                           shots: Path, view: str) -> None:
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#{view}")
    w.rendered(view)
    assert w.page.is_hidden("#message"), w.page.text_content("#message")
    charts = _charts(w.page)
    if view == "study":
        sizes = w.page.evaluate("() => [...document.querySelectorAll('#study-body img')]"
                                ".map((i) => i.naturalWidth)")
        assert len(sizes) == 2 and all(s > 100 for s in sizes)
        assert w.page.locator("#study-body table tr").count() > 10
    else:
        assert charts, f"{view}: no chart"
        for c in charts:
            assert c["rows"] > 0 and c["values"] and all(n > 0 for n in c["values"]), c
    if view == "now":
        assert w.page.text_content("#now-cycle .big") == f"step {ui_stack.clients.datastore.run_status(RUN_LIVE).last_step}"
        assert w.page.locator("#now-zones tr").count() == 1 + BUILDING.n_zones
    if view == "plan":
        assert {c["rows"] for c in charts} == {BUILDING.ocp.horizon_steps,
                                               BUILDING.ocp.horizon_steps + 1}
    if view == "models":
        assert "active → v1" in w.page.text_content("#models-list")
    w.page.screenshot(path=str(shots / f"{view}.png"), full_page=True)
    assert not w.errors, w.errors
    assert w.csp_violations() == []
    w.page.close()


def test_a_years_history_renders_downsampled(context: BrowserContext, ui_stack: UiStack,
                                            shots: Path) -> None:
    w = Watched(context.new_page())
    t0 = time.perf_counter()
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_YEAR}#history")
    w.rendered("history")
    wall_s = time.perf_counter() - t0
    info = w.page.evaluate("() => ({...window.emsRender.history, "
                           "since_navigation_ms: window.emsRender.at.history})")
    charts = _charts(w.page)
    assert info["n_steps"] == YEAR_STEPS and 0 < info["rows"] <= 1000
    assert all(c["rows"] == info["rows"] for c in charts) and len(charts) == 2
    w.page.screenshot(path=str(shots / "history-year.png"), full_page=True)
    assert not w.errors, w.errors
    record = {"n_steps": info["n_steps"], "rows_drawn": info["rows"],
              "bucket_steps": info["bucket_steps"],
              "data_request_ms": round(info["data_ms"], 1),
              "request_and_render_ms": round(info["total_ms"], 1),
              "first_render_since_navigation_ms": round(info["since_navigation_ms"], 1),
              "test_wall_s": round(wall_s, 3),
              # the machine's load when measured: timings scale with it on shared cores
              "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    (shots / "history-year-timing.json").write_text(json.dumps(record, indent=2) + "\n")
    print("year history:", record)
    # drawn (its rows above); how fast is recorded, not asserted: a bar on it would measure
    # the machine (the figure and the load it was taken at are in history-year-timing.json)
    assert info["since_navigation_ms"] > 0
    w.page.close()


def test_live_updates_without_reload(context: BrowserContext, ui_stack: UiStack) -> None:
    """A step recorded while the page is open shows up without a reload (server-sent events)."""
    run_id, first = "live-synthetic", 6
    steps = synthetic_steps(first + 3, seed=11, horizon=None)
    ds = ui_stack.clients.datastore
    ds.create_run(RunCreate(run_id=run_id, scenario="S0", year=2023, dataset=DATASET,
                            building_fingerprint=BUILDING.fingerprint(), code_version="synthetic"))
    ds.write_steps(run_id, steps[:first])
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={run_id}#now")
    w.rendered("now")
    assert w.page.text_content("#now-cycle .big") == f"step {first - 1}"
    w.page.wait_for_selector("#live.on")
    ds.write_steps(run_id, steps[first:])
    expect(w.page.locator("#now-cycle .big")).to_have_text(f"step {first + 2}",
                                                           timeout=30_000)
    assert w.page.evaluate("() => performance.getEntriesByType('navigation').length") == 1
    assert not w.errors, w.errors
    w.page.close()


def test_the_page_runs_under_its_csp(context: BrowserContext, ui_stack: UiStack) -> None:
    """The policy is in force (an inline style is refused and reported) and the page needs
    nothing it forbids (no violation while every view renders, above)."""
    w = Watched(context.new_page())
    response = w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#now")
    assert response is not None
    csp = response.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "'unsafe-inline'" not in csp
    assert response.headers["x-frame-options"] == "DENY"
    w.rendered("now")
    width = w.page.evaluate("() => document.querySelector('#now-battery .bar > div').style.width")
    assert width.endswith("%")          # the battery bar's width, set through the CSSOM
    w.page.evaluate("""() => new Promise((resolve) => {
        document.addEventListener("securitypolicyviolation", () => resolve(), {once: true});
        const probe = document.createElement("div");
        probe.setAttribute("style", "color: red");
        document.body.append(probe);
    })""")
    assert any(v.startswith("style-src") for v in w.csp_violations()), w.csp_violations()
    w.page.close()


def test_logout_ends_the_session(browser: Browser, ui_stack: UiStack) -> None:
    ctx = _new_context(browser)
    try:
        w = Watched(ctx.new_page())
        _log_in(w, ui_stack)
        cookie = next(c for c in ctx.cookies() if c["name"] == "ems_ui_session")
        assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
        assert w.page.is_visible("#logout")
        w.page.click("#logout")
        w.page.wait_for_selector("#login:not([hidden])")
        assert not [c for c in ctx.cookies() if c["name"] == "ems_ui_session"]
        assert ctx.request.get(ui_stack.ui_url + "/api/overview").status == 401
        # the cookie's value, kept by someone, is refused: the session ended on the server
        ctx.add_cookies([{k: cookie[k] for k in ("name", "value", "domain", "path")}])
        assert ctx.request.get(ui_stack.ui_url + "/api/overview").status == 401
        assert not w.errors, w.errors
        assert w.csp_violations() == []
        w.page.close()
    finally:
        ctx.close()


def test_the_plan_of_any_step_of_a_finished_run(context: BrowserContext, ui_stack: UiStack,
                                                shots: Path) -> None:
    """A finished run's Plan shows its last step (once a 409 "no forecast"), and the step
    picker re-solves the plan of the step chosen; no "follow live" for a finished run."""
    run_id, n = "finished-copy", LIVE_STEPS - 10
    ds = ui_stack.clients.datastore
    ds.create_run(RunCreate(run_id=run_id, scenario="S1", year=2023, dataset=DATASET,
                            building_fingerprint=BUILDING.fingerprint(), code_version="copy"))
    ds.write_steps(run_id, ds.read_steps(RUN_LIVE, 0, n))
    ds.update_run(run_id, RunUpdate(status=RunStatus.running))
    ds.update_run(run_id, RunUpdate(status=RunStatus.finished))
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={run_id}#plan")
    w.rendered("plan")
    assert w.page.is_hidden("#message"), w.page.text_content("#message")
    assert w.page.is_hidden("#plan-follow-label")
    assert w.page.input_value("#plan-step") == str(n - 1)
    assert w.page.get_attribute("#plan-slider", "max") == str(n - 1)
    assert f"Plan of step {n - 1} " in w.page.text_content("#plan-info")
    assert "data set" in w.page.text_content("#plan-info")
    w.page.evaluate("() => document.body.removeAttribute('data-rendered-plan')")
    w.page.fill("#plan-step", "20")
    w.page.press("#plan-step", "Enter")
    w.rendered("plan")
    expect(w.page.locator("#plan-info")).to_contain_text("Plan of step 20 ")
    assert "recorded boundary" in w.page.text_content("#plan-info")
    charts = _charts(w.page)
    assert {c["rows"] for c in charts} == {BUILDING.ocp.horizon_steps,
                                           BUILDING.ocp.horizon_steps + 1}
    assert w.page.is_hidden("#message"), w.page.text_content("#message")
    w.page.screenshot(path=str(shots / "plan-finished.png"), full_page=True)
    assert not w.errors, w.errors
    assert w.csp_violations() == []
    w.page.close()


def test_the_plan_follows_a_live_run(context: BrowserContext, ui_stack: UiStack) -> None:
    """While a run goes on, "follow live" is the default: the last step, and no 409."""
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#plan")
    w.rendered("plan")
    assert w.page.is_hidden("#message"), w.page.text_content("#message")
    assert w.page.is_checked("#plan-follow")
    last = ui_stack.clients.datastore.run_status(RUN_LIVE).last_step
    assert w.page.input_value("#plan-step") == str(last)
    assert not w.errors, w.errors
    w.page.close()


def test_the_energy_summary_shows_the_apis_numbers(context: BrowserContext, ui_stack: UiStack,
                                                   shots: Path) -> None:
    """The Energy view's table holds /api/energy's rows (per day, then per month) and the
    run's totals; the API's month numbers are the report's KPIs (test_ui_api.py)."""
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#energy")
    w.rendered("energy")
    assert w.page.is_hidden("#message"), w.page.text_content("#message")
    headers = {"Authorization": f"Bearer {ui_stack.token}"}
    for period in ("day", "month"):
        if period == "month":
            w.page.evaluate("() => document.body.removeAttribute('data-rendered-energy')")
            w.page.select_option("#energy-period", "month")
            w.rendered("energy")
        api = context.request.get(f"{ui_stack.ui_url}/api/energy?run_id={RUN_LIVE}"
                                  f"&period={period}", headers=headers).json()
        cells = w.page.evaluate("() => [...document.querySelectorAll('#energy-table tr')]"
                                ".map((r) => [...r.children].map((c) => c.textContent))")
        assert cells[0][0] == period and cells[0][1] == "grid import [kWh]"
        body = cells[1:-1]
        assert [r[0] for r in body] == [r[period] for r in api["rows"]]
        assert [r[1] for r in body] == [f"{r['grid_import_kwh']:.0f}" for r in api["rows"]]
        assert cells[-1][0] == "run"
        assert cells[-1][1] == f"{api['totals']['grid_import_kwh']:.0f}"
        if period == "month":
            w.page.screenshot(path=str(shots / "energy.png"), full_page=True)
    assert not w.errors, w.errors
    assert w.csp_violations() == []
    w.page.close()


def _legend_time(page: Page, ts: float) -> str:
    """The Now chart's legend time with the cursor on the point at ``ts``: uPlot formats it
    with the chart's tzDate, as it does the axis ticks."""
    return page.evaluate("""(ts) => { const u = state.charts.now;
        u.setCursor({ left: u.valToPos(ts, "x"), top: 10 });
        return u.root.querySelector(".u-legend .u-series .u-value").textContent; }""", ts)


def _upl(t: datetime) -> str:
    """uPlot's default legend time format, {YYYY}-{MM}-{DD} {h}:{mm}{aa}."""
    return f"{t:%Y-%m-%d} {t.hour % 12 or 12}:{t:%M}{'am' if t.hour < 12 else 'pm'}"


def test_times_in_the_buildings_zone_by_default_utc_on_request(
        browser: Browser, ui_stack: UiStack) -> None:
    """A browser in another zone (New York) still sees the building's local time on the cards
    and the chart axes (uPlot's tzDate), and UTC everywhere when asked."""
    ctx = browser.new_context(viewport={"width": 1400, "height": 900},
                              timezone_id="America/New_York")
    ctx.add_init_script(CSP_WATCH)
    try:
        w = Watched(ctx.new_page())
        _log_in(w, ui_stack)
        w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#now")
        w.rendered("now")
        rec = ui_stack.clients.datastore.get_step(
            RUN_LIVE, ui_stack.clients.datastore.run_status(RUN_LIVE).last_step)
        local = rec.time_utc.astimezone(ZoneInfo(BUILDING.site.timezone))
        card = w.page.text_content("#now-cycle")
        assert local.strftime("%Y-%m-%d %H:%M GMT+1") in card, card   # CET in February
        assert w.page.input_value("#tz") == BUILDING.site.timezone
        assert w.page.text_content("#history-start-zone") == BUILDING.site.timezone
        assert _legend_time(w.page, rec.time_utc.timestamp()) == _upl(local)
        w.page.evaluate("() => document.body.removeAttribute('data-rendered-now')")
        w.page.select_option("#tz", "UTC")
        w.rendered("now")
        assert rec.time_utc.strftime("%Y-%m-%d %H:%M UTC") in w.page.text_content("#now-cycle")
        assert _legend_time(w.page, rec.time_utc.timestamp()) == _upl(rec.time_utc)
        assert "import +, export −" in w.page.text_content("#now-grid")
        assert not w.errors, w.errors
        assert w.csp_violations() == []
        w.page.close()
    finally:
        ctx.close()


def test_the_run_selector_defaults_to_the_running_run_and_stays_current(
        context: BrowserContext, ui_stack: UiStack) -> None:
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/#now")
    w.rendered("now")
    runs = ui_stack.clients.datastore.list_runs()
    assert runs[-1].run_id != RUN_LIVE                  # not the last created …
    assert w.page.input_value("#run") == RUN_LIVE       # … but the one going on
    run_id = "selector-synthetic"
    ds = ui_stack.clients.datastore
    ds.create_run(RunCreate(run_id=run_id, scenario="S0", year=2023, dataset=DATASET,
                            building_fingerprint=BUILDING.fingerprint(), code_version="synthetic"))
    steps = synthetic_steps(4, seed=3, horizon=None)
    ds.write_steps(run_id, steps[:2])
    option = w.page.locator(f"#run option[value='{run_id}']")
    expect(option).to_have_text(f"{run_id} (created, step 1)", timeout=30_000)
    ds.update_run(run_id, RunUpdate(status=RunStatus.running))
    ds.write_steps(run_id, steps[2:])
    expect(option).to_have_text(f"{run_id} (running, step 3)", timeout=30_000)
    ds.update_run(run_id, RunUpdate(status=RunStatus.finished))
    expect(option).to_have_text(f"{run_id} (finished, step 3)", timeout=30_000)
    assert not w.errors, w.errors
    w.page.close()


@pytest.mark.parametrize("view", ("now", "plan", "history", "energy", "models"))
def test_usable_at_390_px(browser: Browser, ui_stack: UiStack, shots: Path, view: str) -> None:
    """Issue 30, item 7: on a phone's width the page is no wider than the screen (the
    header wraps, tables scroll sideways on their own) and the service status is on it."""
    ctx = browser.new_context(viewport={"width": 390, "height": 844})
    ctx.add_init_script(CSP_WATCH)
    try:
        w = Watched(ctx.new_page())
        _log_in(w, ui_stack)
        w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#{view}")
        w.rendered(view)
        assert w.page.is_hidden("#message"), w.page.text_content("#message")
        width = w.page.evaluate("() => document.documentElement.scrollWidth")
        assert width <= 390, width
        box = w.page.locator("#services").bounding_box()
        assert box is not None and box["x"] >= 0 and box["x"] + box["width"] <= 390, box
        if view == "now":
            w.page.screenshot(path=str(shots / "mobile-390.png"), full_page=True)
        assert not w.errors, w.errors
        assert w.csp_violations() == []
        w.page.close()
    finally:
        ctx.close()


def _luminance(css_rgb: str) -> float:
    """Relative luminance (WCAG) of a computed ``rgb(r, g, b)`` colour."""
    r, g, b = (int(v) / 255 for v in css_rgb[css_rgb.index("(") + 1:css_rgb.index(")")]
               .split(",")[:3])

    def lin(c: float) -> float:
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    return 0.2126 * lin(r) + 0.7152 * lin(g) + 0.0722 * lin(b)


def _rgb(hex_colour: str) -> str:
    """``#rrggbb`` as ``rgb(r, g, b)``."""
    h = hex_colour.lstrip("#")
    return f"rgb({int(h[0:2], 16)}, {int(h[2:4], 16)}, {int(h[4:6], 16)})"


def test_dark_mode_follows_the_browser(browser: Browser, ui_stack: UiStack,
                                       shots: Path) -> None:
    """``prefers-color-scheme: dark``: dark backgrounds under light text, the charts' axes
    drawn in the light text colour; the light scheme stays light."""
    colours = {}
    for scheme in ("light", "dark"):
        ctx = browser.new_context(viewport={"width": 1400, "height": 900},
                                  color_scheme=scheme)
        ctx.add_init_script(CSP_WATCH)
        try:
            w = Watched(ctx.new_page())
            _log_in(w, ui_stack)
            w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#now")
            w.rendered("now")
            colours[scheme] = w.page.evaluate("""() => {
                const bg = (s) => getComputedStyle(document.querySelector(s)).backgroundColor;
                return { body: bg("body"), card: bg(".card"), chart: bg(".chart"),
                         text: getComputedStyle(document.body).color,
                         axis: [state.charts.now].map((u) => (typeof u.axes[0].stroke
                             === "function" ? u.axes[0].stroke(u, 0) : u.axes[0].stroke))[0] };
            }""")
            if scheme == "dark":
                w.page.screenshot(path=str(shots / "dark.png"), full_page=True)
            assert not w.errors, w.errors
            assert w.csp_violations() == []
            w.page.close()
        finally:
            ctx.close()
    dark, light = colours["dark"], colours["light"]
    for part in ("body", "card", "chart"):
        assert _luminance(dark[part]) < 0.05, (part, dark[part])
        assert _luminance(light[part]) > 0.8, (part, light[part])
    assert _luminance(dark["text"]) > 0.6 and _luminance(light["text"]) < 0.1
    assert _luminance(_rgb(dark["axis"])) > 0.6 and _luminance(_rgb(light["axis"])) < 0.1


# --- History an operator can use (issue 30, item 4) ---------------------------------------
# Range presets, a drag-zoom that asks the server for finer buckets with every chart zoomed
# together, the reference and band lines and the warm-up shaded, following a live run unless
# zoomed, and the CSV download links (their files are the API's numbers).

def _history(page: Page) -> dict[str, Any]:
    return page.evaluate("() => window.emsRender.history")


def _again(page: Page) -> None:
    """Forget the last render, so that ``Watched.rendered`` waits for the next one."""
    page.evaluate("() => document.body.removeAttribute('data-rendered-history')")


def _x_scales(page: Page) -> list[list[float]]:
    return page.evaluate("""() => Object.entries(state.charts)
        .filter(([k]) => k.startsWith('history'))
        .map(([, u]) => [u.scales.x.min, u.scales.x.max])""")


def _drag(page: Page, chart: int, frm: float, to: float) -> None:
    """A mouse drag over a history chart's plot from ``frm`` to ``to`` of its width."""
    box = page.locator(".u-over").nth(chart).bounding_box()
    assert box is not None
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + frm * box["width"], y)
    page.mouse.down()
    page.mouse.move(box["x"] + to * box["width"], y, steps=8)
    page.mouse.up()


def _api(context: BrowserContext, ui_stack: UiStack, path: str, params: dict) -> Any:
    r = context.request.get(f"{ui_stack.ui_url}{path}", params=params,
                            headers={"Authorization": f"Bearer {ui_stack.token}"})
    assert r.ok, r.text()
    return r


def test_presets_and_a_zoom_that_fetches_finer_buckets(context: BrowserContext,
                                                       ui_stack: UiStack, shots: Path) -> None:
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_YEAR}#history")
    w.rendered("history")
    assert _history(w.page)["n_steps"] == YEAR_STEPS
    for label, hours, steps in (("30 d", 720, 1440), ("7 d", 168, 336), ("year", 8760, YEAR_STEPS)):
        _again(w.page)
        w.page.click(f"#view-history .preset[data-hours='{hours}']")
        w.rendered("history")
        h = _history(w.page)
        assert h["params"]["last_hours"] == hours and h["n_steps"] == steps, (label, h)
        assert w.page.get_attribute(f".preset[data-hours='{hours}']", "aria-pressed") == "true"
    year = _history(w.page)
    assert year["bucket_steps"] == 36    # ⌈17,520 / 500⌉: 17,520 steps in ≤ 1,000 rows
    # a drag over 2 % of the year (about 7 days) on the second chart
    _again(w.page)
    _drag(w.page, 1, 0.40, 0.42)
    w.rendered("history")
    zoomed = _history(w.page)
    p = zoomed["params"]
    assert "last_hours" not in p and p["start_utc"] and p["end_utc"]
    width = w.page.locator(".u-over").nth(1).bounding_box()["width"]
    assert abs(int(p["points"]) - 2 * width) <= 2      # two rows per pixel of the chart
    assert 300 < zoomed["n_steps"] < 400 and zoomed["bucket_steps"] == 1, zoomed
    # every chart zoomed together, to the range dragged over
    scales = _x_scales(w.page)
    assert len(scales) == 2 and scales[0] == scales[1]
    start = pd.Timestamp(p["start_utc"]).timestamp()
    assert abs(scales[0][0] - start) <= 1
    # what is drawn is the API's answer for those parameters (the server's finer buckets)
    body = _api(context, ui_stack, "/api/history", p).json()
    drawn = w.page.evaluate("() => state.charts['history-0'].data")
    assert drawn[0] == body["x_time_s"]
    assert drawn[1] == body["series"]["theta_degc_1"]
    assert w.page.is_visible("#history-unzoom") and not zoomed["follows"]
    w.page.screenshot(path=str(shots / "history-zoom.png"), full_page=True)
    _again(w.page)
    w.page.click("#history-unzoom")
    w.rendered("history")
    assert _history(w.page)["n_steps"] == YEAR_STEPS
    assert not w.errors, w.errors
    assert w.csp_violations() == []
    w.page.close()


def test_reference_and_band_lines_and_the_warmup_shaded(context: BrowserContext,
                                                        ui_stack: UiStack) -> None:
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#history")
    w.rendered("history")
    series = w.page.evaluate("""() => { const u = state.charts['history-0'];
        return u.series.slice(1).map((s, i) => ({label: s.label, values: u.data[i + 1]})); }""")
    lines = {s["label"]: set(s["values"]) for s in series if "reference" in s["label"]
             or "band" in s["label"]}
    lo, hi = BUILDING.ocp.server_band_degc
    ref = BUILDING.ocp.theta_set_degc
    assert lines == {f"reference {ref:.1f} °C (building zones)": {ref},
                     f"server band low {lo:.1f} °C": {lo},
                     f"server band high {hi:.1f} °C": {hi}}
    body = _api(context, ui_stack, "/api/history", {"run_id": RUN_LIVE}).json()
    assert body["warmup_spans_s"]
    for chart in ("history-0", "history-1"):
        shaded = w.page.evaluate(f"() => state.charts['{chart}'].emsShaded")
        assert shaded == body["warmup_spans_s"], chart
    assert "Warm-up shaded" in w.page.text_content("#history-info")
    assert not w.errors, w.errors
    w.page.close()


def test_history_follows_a_live_run_unless_zoomed(context: BrowserContext,
                                                  ui_stack: UiStack) -> None:
    run_id, first = "history-live", 60
    steps = synthetic_steps(first + 6, seed=5, horizon=None)
    ds = ui_stack.clients.datastore
    ds.create_run(RunCreate(run_id=run_id, scenario="S0", year=2023, dataset=DATASET,
                            building_fingerprint=BUILDING.fingerprint(), code_version="synthetic"))
    ds.update_run(run_id, RunUpdate(status=RunStatus.running))
    ds.write_steps(run_id, steps[:first])
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={run_id}#history")
    w.rendered("history")
    w.page.wait_for_selector("#live.on")
    assert _history(w.page)["n_steps"] == first
    assert "Following the live run" in w.page.text_content("#history-info")
    ds.write_steps(run_id, steps[first:first + 3])
    expect(w.page.locator("#history-info")).to_contain_text(f"{first + 3} steps", timeout=30_000)
    # zoomed, it stays where the operator looks
    _again(w.page)
    _drag(w.page, 0, 0.2, 0.6)
    w.rendered("history")
    zoomed = _history(w.page)
    assert zoomed["n_steps"] < first and not zoomed["follows"]
    ds.write_steps(run_id, steps[first + 3:])
    time.sleep(3 * 2.0 + 1)      # three polls of the event stream (EMS_UI_POLL_S = 2 s)
    assert _history(w.page) == zoomed
    _again(w.page)
    w.page.click("#history-unzoom")
    w.rendered("history")
    assert _history(w.page)["n_steps"] == first + 6
    assert w.page.evaluate("() => performance.getEntriesByType('navigation').length") == 1
    assert not w.errors, w.errors
    w.page.close()


def test_the_csv_links_download_what_is_shown_and_every_step(context: BrowserContext,
                                                             ui_stack: UiStack) -> None:
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#history")
    w.rendered("history")
    _again(w.page)
    w.page.select_option("#history-group", "inputs")
    w.rendered("history")
    _again(w.page)
    w.page.click("#view-history .preset[data-hours='24']")
    w.rendered("history")
    shown = _history(w.page)
    for link, full in (("#history-csv", False), ("#history-csv-full", True)):
        href = w.page.get_attribute(link, "href")
        query = dict(parse_qsl(urlsplit(href).query))
        assert query["last_hours"] == "24" and query["group"] == "inputs"
        assert (query.get("resolution") == "full") == full
        with w.page.expect_download() as dl:
            w.page.click(link)
        frame = pd.read_csv(dl.value.path())
        if not full:
            body = _api(context, ui_stack, "/api/history", shown["params"]).json()
            assert len(frame) == len(body["x_time_s"]) == shown["rows"]
            assert [t.timestamp() for t in pd.to_datetime(frame["time_utc"], utc=True)] \
                == body["x_time_s"]
            for name, values in body["series"].items():
                expected = np.array([np.nan if v is None else v for v in values], dtype=float)
                np.testing.assert_array_equal(frame[name].to_numpy(dtype=float), expected)
        else:
            last = ui_stack.clients.datastore.run_status(RUN_LIVE).last_step
            cols = ui_stack.clients.datastore.read_columns(
                RUN_LIVE, ["p_grid_kw"], start_step=last - 47, end_step=last + 1)
            assert frame["step"].tolist() == cols["step"]
            assert frame["p_grid_kw"].tolist() == cols["p_grid_kw"]
    assert not w.errors, w.errors
    assert w.csp_violations() == []
    w.page.close()


def test_the_models_note_is_shown_with_its_version(context: BrowserContext,
                                                   ui_stack: UiStack) -> None:
    """Issue 30, item 6: the note of the version that decided the last step on Now's card,
    and every version's note in the Models view (the registry's, escaped as text)."""
    note = ui_stack.clients.estimator.version(RUN_LIVE, 1).note
    assert note
    w = Watched(context.new_page())
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#now")
    w.rendered("now")
    assert w.page.text_content("#now-cycle .model-note") == f"note: {note}"
    w.page.goto(f"{ui_stack.ui_url}/?run={RUN_LIVE}#models")
    w.rendered("models")
    assert note in w.page.locator("#models-list td.note").all_text_contents()
    usage = w.page.locator("#models-usage td.note").all_text_contents()
    assert usage == ["", note]     # none until 1 February, then v1
    assert not w.errors, w.errors
    w.page.close()


def _alarm_step(k: int, t0: datetime, off_k: float) -> StepRecord:
    n, nb = BUILDING.n_zones, len(BUILDING.building_idx)
    temps = [BUILDING.ocp.theta_set_degc if z.kind.value == "building" else 18.0
             for z in BUILDING.zones]
    temps[BUILDING.zone_names.index("office_north")] += off_k
    return StepRecord(step=k, time_utc=t0 + k * timedelta(seconds=BUILDING.ocp.ts_s),
                      warmup=False, theta_degc=temps, e_bat_kwh=50.0, theta_air_degc=0.0,
                      p_dem_kw=-100.0, p_server_kw=[-10.0, -10.0], p_pv_kw=0.0, tod_h=0.0,
                      dow=0, q_heat_kw=[0.0] * nb, q_cool_kw=[0.0] * n, p_bat_kw=0.0,
                      p_chp_kw=0.0, p_grid_kw=100.0, x_hat_next_degc=temps,
                      eps_tilde_0=[0.0] * n)


def test_alarms_raised_acknowledged_and_cleared(browser: Browser, ui_stack: UiStack,
                                                shots: Path) -> None:
    """Issue 30 items 1 and 8: a zone 8 K off its reference for more than an hour raises an
    alarm the header counts; a read session lists it without a button (and its cookie alone
    cannot acknowledge); an operator's session acknowledges it (the datastore's record and
    both services' audit trails name the operator and the alarm); the zone comes back and
    the alarm is cleared."""
    store = ui_stack.settings.data_dir / TOKEN_STORE_NAME
    op_token, _ = create_token(store, "op-alice", [Scope.OPERATE], replace=True)
    read_token, _ = create_token(store, "dash-bob", [Scope.READ], replace=True)
    ds = ui_stack.clients.datastore
    run_id = "alarm-demo"
    ds.create_run(RunCreate(run_id=run_id, scenario="S0", year=2025, dataset=DATASET,
                            building_fingerprint=BUILDING.fingerprint(), code_version="test"))
    t0 = datetime(2025, 6, 2, tzinfo=ZoneInfo("UTC"))
    ds.write_steps(run_id, [_alarm_step(k, t0, 8.0 if k >= 2 else 0.0) for k in range(6)])
    (alarm,) = ds.list_alarms(run_id=run_id, active=True)
    assert alarm.subject == "office_north" and alarm.rule.value == "zone_band"
    row = f'#alarms-table tr[data-alarm="{alarm.alarm_id}"]'

    def session(token: str) -> tuple[BrowserContext, Watched]:
        ctx = _new_context(browser)
        w = Watched(ctx.new_page())
        w.page.goto(ui_stack.ui_url + "/")
        w.page.wait_for_selector("#login:not([hidden])")
        w.page.fill("#token", token)
        w.page.click("#login-form button")
        w.rendered("now")
        return ctx, w

    ctx, w = session(read_token)          # a dashboard's read token
    try:
        expect(w.page.locator("#alarm-badge")).to_contain_text("alarm")
        assert "none" not in (w.page.get_attribute("#alarm-badge", "class") or "")
        w.page.click("#alarm-badge")
        w.rendered("alarms")
        w.page.wait_for_selector(row)
        assert "8.0 K" in w.page.text_content(row)
        assert w.page.locator(f"{row} button.ack").count() == 0
        assert "operate" in w.page.text_content("#alarms-info")
        refused = ctx.request.post(f"{ui_stack.ui_url}/api/alarms/{alarm.alarm_id}/ack")
        assert refused.status == 403                      # the cookie alone only reads
        assert ds.list_alarms(run_id=run_id)[0].acked_by is None
        assert not w.errors, w.errors
    finally:
        ctx.close()

    ctx, w = session(op_token)            # an operator's
    try:
        w.page.goto(ui_stack.ui_url + "/#alarms")
        w.rendered("alarms")
        w.page.click(f"{row} button.ack")
        expect(w.page.locator(row)).to_contain_text("op-alice")
        w.page.screenshot(path=str(shots / "alarms.png"))   # the viewport: the newest
        acked = ds.list_alarms(run_id=run_id)[0]
        assert acked.acked_by == "op-alice" and acked.active
        # back at the reference: cleared at the first step without the condition
        ds.write_steps(run_id, [_alarm_step(k, t0, 0.0) for k in range(6, 8)])
        (done,) = ds.list_alarms(run_id=run_id)
        assert not done.active and done.end_utc == t0 + 6 * timedelta(seconds=BUILDING.ocp.ts_s)
        w.page.click("#nav a[data-view=now]")
        w.rendered("now")
        w.page.click("#nav a[data-view=alarms]")
        expect(w.page.locator(row)).not_to_contain_text("active")
        assert w.page.locator(f"{row} button.ack").count() == 0
        assert not w.errors, w.errors
        assert w.csp_violations() == []
    finally:
        ctx.close()

    # the audit trails: the page's request and the datastore's, each naming the operator
    deadline = time.monotonic() + 15
    while True:
        trail = ds.read_request_audit(principal="op-alice").records
        got = {(r.service, r.route, r.status) for r in trail
               if r.resource_ids.get("alarm_id") == str(alarm.alarm_id)}
        if len(got) >= 2 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert got == {("ui", "/api/alarms/{alarm_id}/ack", 200),
                   ("datastore", "/alarms/{alarm_id}/ack", 200)}
