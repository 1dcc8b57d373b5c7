// The operator's page of resEMS: reads /api/… of the ui service (read-only), plots with uPlot.
"use strict";

const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
  "#7f7f7f", "#bcbd22", "#17becf", "#393b79", "#637939"];
const VIEWS = ["now", "plan", "history", "energy", "models", "study", "alarms"];
const ALARM_POLL_MS = 30000;
const REFRESH_DEBOUNCE_MS = 500;

const state = { overview: null, run: null, view: "now", charts: {}, marks: {}, events: null,
  refreshTimer: null, planStep: null, planFollow: null,
  // History: a preset (hours ending with the run's last step; null: the form's range) and a
  // zoom ({start, end} UNIX s; null: none). Zoomed, the page no longer follows a live run.
  historyHours: null, historyZoom: null,
  // A token with `operate`, kept in memory only (never in storage) from the login on: an
  // acknowledgement is sent with it as a bearer header, never with the session cookie alone.
  operateToken: null, alarmTimer: null };
// What the browser test reads: the last render time of each view [ms] and the views rendered
// (also as attributes data-rendered-<view> of <body>: a test can wait for a selector, which
// needs no string evaluated as script — the page's CSP allows no eval).
window.emsRender = { done: {}, ms: {}, at: {} };
function rendered(view) {
  window.emsRender.done[view] = true;
  document.body.setAttribute(`data-rendered-${view}`, "");
}

const $ = (id) => document.getElementById(id);

class ApiError extends Error {
  constructor(status, body) {
    super((body && (body.detail || body.title)) || `HTTP ${status}`);
    this.status = status;
    this.body = body;
  }
}

async function api(path, params) {
  const url = new URL(path, location.origin);
  for (const [k, v] of Object.entries(params || {})) {
    if (v !== null && v !== undefined && v !== "") url.searchParams.set(k, v);
  }
  const resp = await fetch(url, { credentials: "same-origin" });
  const body = await resp.json().catch(() => null);
  if (!resp.ok) throw new ApiError(resp.status, body);
  return body;
}

// attrs.style is an object of CSS properties, set through the CSSOM: the page's CSP allows
// no inline style attributes.
function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v;
    else if (k === "style") Object.assign(e.style, v);
    else e.setAttribute(k, v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

const fmt = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(d);
// --- time zone: the building's by default, UTC on request; every card, table and axis -------

// the zone times are shown in: the building's (from its description) or "UTC"
function zone() { return state.tz || "UTC"; }
const ZONE_FORMATS = {};
function zoneFormat(tz) {
  if (!ZONE_FORMATS[tz]) {
    ZONE_FORMATS[tz] = new Intl.DateTimeFormat("en-CA", { timeZone: tz, year: "numeric", month: "2-digit",
      day: "2-digit", hour: "2-digit", minute: "2-digit", hourCycle: "h23", timeZoneName: "short" });
  }
  return ZONE_FORMATS[tz];
}
function zoneParts(ms, tz) {
  const p = {};
  for (const { type, value } of zoneFormat(tz).formatToParts(new Date(ms))) p[type] = value;
  return p;
}
// "2023-02-01 12:30 GMT+1": an instant in the chosen zone, the zone named
function utc(iso) {
  if (!iso) return "–";
  const ms = Date.parse(iso);
  if (Number.isNaN(ms)) return iso;
  const p = zoneParts(ms, zone());
  return `${p.year}-${p.month}-${p.day} ${p.hour}:${p.minute} ${zone() === "UTC" ? "UTC" : p.timeZoneName}`;
}
// the zone's offset from UTC at an instant [ms]
function zoneOffsetMs(ms, tz) {
  const p = zoneParts(ms, tz);
  return Date.UTC(+p.year, +p.month - 1, +p.day, +p.hour % 24, +p.minute) - Math.floor(ms / 60000) * 60000;
}
// a datetime-local value ("2023-02-01T12:30") read as a wall time of the chosen zone → ISO UTC
function isoFromZoneInput(v) {
  if (!v) return null;
  const m = /^(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2})/.exec(v);
  if (!m) return null;
  const wall = Date.UTC(+m[1], +m[2] - 1, +m[3], +m[4], +m[5]);
  let t = wall - zoneOffsetMs(wall, zone());
  t = wall - zoneOffsetMs(t, zone());   // once more: the offset at the instant itself (DST)
  return new Date(t).toISOString();
}
// an instant [ms] as a datetime-local value ("2023-02-01T12:30") in the chosen zone
function zoneInputValue(ms) {
  const p = zoneParts(ms, zone());
  return `${p.year}-${p.month}-${p.day}T${String(+p.hour % 24).padStart(2, "0")}:${p.minute}`;
}
function fillZones(building) {
  const select = $("tz");
  const wanted = new URLSearchParams(location.search).get("tz");
  select.replaceChildren(el("option", { value: building.timezone }, `building (${building.timezone})`),
    el("option", { value: "UTC" }, "UTC"));
  state.tz = wanted === "UTC" ? "UTC" : building.timezone;
  select.value = state.tz;
  for (const id of ["history-start-zone", "history-end-zone"]) $(id).textContent = state.tz;
}

function message(text) {
  const m = $("message");
  m.hidden = !text;
  m.textContent = text || "";
}

// --- charts ------------------------------------------------------------------------------

function destroyCharts(prefix) {
  for (const key of Object.keys(state.charts)) {
    if (key.startsWith(prefix)) { state.charts[key].destroy(); delete state.charts[key]; }
  }
}

function chartWidth(container) {
  return Math.max(200, container.clientWidth - 16);
}

// the page's colours (app.css, light or dark with the browser's setting) for uPlot's canvas
function cssVar(name) {
  return getComputedStyle(document.documentElement).getPropertyValue(name).trim();
}
function axis(extra) {
  const fg = cssVar("--fg"), line = cssVar("--line");
  return { stroke: fg, grid: { stroke: line, width: 1 }, ticks: { stroke: line, width: 1 }, ...extra };
}

// A line chart of series over shared x (UNIX seconds). series: [{label, values, dash?}]
function lineChart(key, container, title, x, series, yLabel, opts = {}) {
  if (state.charts[key]) { state.charts[key].destroy(); delete state.charts[key]; }
  container.replaceChildren();
  const data = [x, ...series.map((s) => s.values)];
  const u = new uPlot({
    title, width: chartWidth(container), height: opts.height || 260,
    scales: { x: { time: true }, y: { range: yRange } },
    tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), zone()),
    axes: [axis({}), axis({ label: yLabel, size: 60 })],
    series: [{ label: "time" }, ...series.map((s, i) => ({
      label: s.label, stroke: s.color || PALETTE[i % PALETTE.length], width: 1.2,
      dash: s.dash, paths: opts.stepped ? uPlot.paths.stepped({ align: 1 }) : undefined,
      points: s.line ? { show: false } : undefined,
      spanGaps: false,
    }))],
    legend: { live: true },
    cursor: opts.cursor,
    hooks: opts.hooks,
  }, data, container);
  state.charts[key] = u;
  return u;
}

// The y range: uPlot's padded one, but a constant series (ε̃ all zero, one model version)
// gets ±1 around its value (or ±10 %) instead of a 0–100 axis; no data: 0–1.
function yRange(u, min, max) {
  if (min === null || max === null || !Number.isFinite(min) || !Number.isFinite(max)) return [0, 1];
  if (min === max) {
    const pad = Math.max(1, Math.abs(min) * 0.1);
    return [min - pad, max + pad];
  }
  return uPlot.rangeNum(min, max, 0.1, true);
}

function column(series, prefix, names) {
  return names.map((name, i) => ({ label: name, values: series[`${prefix}_${i + 1}`] }))
    .filter((s) => s.values);
}

// --- auth and start-up ---------------------------------------------------------------------

async function login(evt) {
  evt.preventDefault();
  const token = $("token").value.trim();
  const resp = await fetch("/api/session", { method: "POST", credentials: "same-origin",
    headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" }, body: "{}" });
  if (resp.status === 204) {
    $("token").value = "";
    const me = await fetch("/api/me", { credentials: "omit", headers: { Authorization: `Bearer ${token}` } })
      .then((r) => (r.ok ? r.json() : null)).catch(() => null);
    state.operateToken = me && me.operate ? token : null;
    $("login").hidden = true;
    await start();
  } else {
    $("login-error").textContent = "That token was not accepted.";
  }
}

// Logging out ends the session on the server (in every ui worker) and clears the cookie;
// the reload then shows the login form over an empty page, not over the last data.
async function logout() {
  if (state.events) { state.events.close(); state.events = null; }
  await fetch("/api/logout", { method: "POST", credentials: "same-origin" });
  location.reload();
}

async function start() {
  const session = await api("/api/session");
  if (session.auth_required && !session.authenticated) {
    $("login").hidden = false;
    $("token").focus();
    return;
  }
  $("logout").hidden = !session.auth_required;
  state.openStack = !session.auth_required;   // no tokens at all: every request may write
  state.overview = await api("/api/overview");
  renderServices(state.overview.services);
  fillZones(state.overview.building);
  fillRuns(state.overview.runs);
  openEvents();
  refreshAlarms();
  route();
}

function renderServices(services) {
  $("services").replaceChildren(...Object.entries(services).map(([name, ok]) =>
    el("span", { class: ok ? "up" : "down", title: ok ? "ready" : "not ready" }, `${name} ${ok ? "✓" : "✗"}`)));
}

function runLabel(r) {
  return `${r.run_id} (${r.status}, step ${r.last_step ?? "–"})`;
}

function fillRuns(runs) {
  const select = $("run");
  const wanted = new URLSearchParams(location.search).get("run") || state.run;
  select.replaceChildren(...runs.map((r) => el("option", { value: r.run_id }, runLabel(r))));
  const ids = runs.map((r) => r.run_id);
  // default: the run going on (the last created of those running), else the last created
  const running = runs.filter((r) => r.status === "running").map((r) => r.run_id);
  state.run = ids.includes(wanted) ? wanted
    : (running[running.length - 1] || ids[ids.length - 1] || null);
  if (state.run) select.value = state.run;
}

// the selector's labels follow the event stream's marks: status and last step of every run
function markRuns(marks) {
  for (const option of $("run").options) {
    const m = marks[option.value];
    if (m) option.textContent = runLabel({ run_id: option.value, status: m[0], last_step: m[1] });
  }
}

function openEvents() {
  if (state.events) return;
  const es = new EventSource("/api/events");
  state.events = es;
  es.addEventListener("open", () => $("live").classList.add("on"));
  es.addEventListener("error", () => $("live").classList.remove("on"));
  // the session ended elsewhere (another tab logged out, the token was rotated)
  es.addEventListener("logout", () => { es.close(); state.events = null; location.reload(); });
  es.addEventListener("runs", (e) => {
    $("live").classList.add("on");
    refreshAlarms();
    const body = JSON.parse(e.data);
    const before = state.marks;
    state.marks = body.runs;
    markRuns(body.runs);
    const known = Object.keys(before);
    if (known.length && Object.keys(body.runs).some((id) => !known.includes(id))) {
      api("/api/overview").then((o) => { state.overview = o; fillRuns(o.runs); }).catch(() => {});
    }
    const mine = state.run && JSON.stringify(before[state.run]) !== JSON.stringify(body.runs[state.run]);
    // a plan of a chosen step stays as it is: only the picker's range grows
    const pinned = state.view === "plan" && !$("plan-follow").checked;
    if (known.length && mine && pinned) planStep();
    else if (known.length && mine && ["now", "plan", "energy", "models"].includes(state.view)) scheduleRefresh();
    else if (known.length && mine && state.view === "history" && historyFollows()) scheduleRefresh();
  });
}

function scheduleRefresh() {
  clearTimeout(state.refreshTimer);
  state.refreshTimer = setTimeout(() => render(state.view), REFRESH_DEBOUNCE_MS);
}

function route() {
  const view = (location.hash || "#now").slice(1);
  state.view = VIEWS.includes(view) ? view : "now";
  for (const v of VIEWS) $(`view-${v}`).hidden = v !== state.view;
  for (const a of document.querySelectorAll("#nav a")) {
    a.classList.toggle("active", a.dataset.view === state.view);
  }
  render(state.view);
}

async function render(view) {
  const t0 = performance.now();
  message("");
  try {
    if (!["study", "alarms"].includes(view) && !state.run) {
      message("No runs in the datastore yet: `ems run` or `ems study` records some.");
      rendered(view);
      return;
    }
    await RENDER[view]();
    await new Promise((r) => requestAnimationFrame(() => r()));
    window.emsRender.ms[view] = performance.now() - t0;
    window.emsRender.at[view] = performance.now();  // since navigation start
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) { $("login").hidden = false; return; }
    message(`${view}: ${err.message}`);
  }
  rendered(view);
}

// --- now -------------------------------------------------------------------------------------

async function renderNow() {
  const d = await api("/api/now", { run_id: state.run });
  const c = d.cycle;
  $("now-cycle").replaceChildren(
    el("h4", {}, "Last cycle"),
    el("div", { class: "big" }, `step ${d.step}`),
    el("div", {}, utc(d.time_utc), d.warmup ? " (warm-up)" : ""),
    el("div", {}, `solver ${c.solver ?? "–"}: ${c.solver_status ?? "–"}, ${fmt((c.solve_time_s ?? NaN) * 1000, 1)} ms`),
    el("div", {}, `model ${c.model_name ?? "none (ε̃ = 0)"}${c.model_version ? ` v${c.model_version}` : ""}`),
    c.model_note ? el("div", { class: "info model-note" }, `note: ${c.model_note}`) : null,
    c.degraded.length ? el("ul", { class: "flags" }, ...c.degraded.map((f) => el("li", {}, f)))
      : el("div", { class: "info" }, "not degraded"));
  const b = d.battery;
  const frac = (b.e_bat_kwh - b.min_kwh) / (b.max_kwh - b.min_kwh);
  $("now-battery").replaceChildren(
    el("h4", {}, "Battery"),
    el("div", { class: "big" }, `${fmt(b.e_bat_kwh)} kWh`),
    el("div", { class: "bar" }, el("div", { style: { width: `${Math.max(0, Math.min(1, frac)) * 100}%` } })),
    el("div", {}, `limits ${fmt(b.min_kwh, 0)}–${fmt(b.max_kwh, 0)} kWh, P_bat ${fmt(b.p_bat_kw)} kW (charging +)`));
  const g = d.grid;
  $("now-grid").replaceChildren(
    el("h4", {}, "Grid (import +, export −)"),
    el("div", { class: "big" }, `${fmt(g.p_grid_kw)} kW`),
    el("div", { class: "bar" }, el("div", { style: { width: `${g.month_peak_kw > 0 ? Math.max(0, Math.min(1, g.p_grid_kw / g.month_peak_kw)) * 100 : 0}%` } })),
    el("div", {}, `this month's peak ${fmt(g.month_peak_kw)} kW (before this step ${fmt(g.month_peak_before_kw)} kW)`),
    el("div", {}, `CHP ${fmt(g.p_chp_kw)} kW · PV ${fmt(g.p_pv_kw)} kW · load ${fmt(g.p_dem_kw)} kW`),
    el("div", { class: "info" }, "grid: import +, export −; load: consumption −"));
  const zones = state.overview.building.zones;
  lineChart("now", $("now-chart"), "Zone temperatures, last 24 h [°C]", d.recent.x_time_s,
    column(d.recent.series, "theta_degc", zones), "°C");
  $("now-zones").replaceChildren(
    el("tr", {}, ...["zone", "θ [°C]", "reference [°C]", "band [°C]", "deviation [K]", "x̂(k+1) [°C]"].map((h) => el("th", {}, h))),
    ...d.zones.map((z) => el("tr", {},
      el("td", {}, z.zone),
      el("td", { class: z.outside_band ? "bad" : "" }, fmt(z.theta_degc, 2)),
      el("td", {}, fmt(z.reference_degc, 1)),
      el("td", {}, z.low_degc === null ? "–" : `${fmt(z.low_degc, 0)}–${fmt(z.high_degc, 0)}`),
      el("td", {}, fmt(z.deviation_k, 2)),
      el("td", {}, fmt(z.x_hat_next_degc, 2)))));
  const q = d.qualities;
  if (!q.available) {
    $("now-qualities").replaceChildren(el("p", { class: "info" }, q.detail));
  } else {
    $("now-qualities").replaceChildren(
      el("p", {}, `${q.simulation_id} at step ${q.step}: ${q.n_good} of ${q.n_points} points good`),
      q.not_good.length ? el("table", { class: "data" },
        el("tr", {}, el("th", {}, "point"), el("th", {}, "quality"), el("th", {}, "detail")),
        ...q.not_good.map((p) => el("tr", {}, el("td", {}, p.point), el("td", { class: "bad" }, p.quality),
          el("td", {}, p.detail ?? "")))) : el("p", { class: "info" }, "every point good"));
  }
}

// --- plan ------------------------------------------------------------------------------------

// The run's status and last step: the event stream's marks when it has them (the newest),
// else the overview's listing.
function runMark(runId) {
  const m = state.marks[runId];
  if (m) return { status: m[0], last_step: m[1] };
  const r = ((state.overview && state.overview.runs) || []).find((x) => x.run_id === runId);
  return r ? { status: r.status, last_step: r.last_step } : { status: null, last_step: null };
}

// The step picker: a number and a slider over the run's steps; "follow live" (the default
// while the run goes on) shows the last step and moves with it.
function planStep() {
  const mark = runMark(state.run);
  const live = mark.status === "running";
  const follow = $("plan-follow");
  follow.disabled = !live;
  if (!live) follow.checked = false;
  else if (state.planFollow === null) follow.checked = true;
  $("plan-follow-label").hidden = !live;
  const last = mark.last_step ?? 0;
  for (const input of [$("plan-step"), $("plan-slider")]) input.max = String(last);
  let step = follow.checked || state.planStep === null ? last : Math.min(state.planStep, last);
  if (!Number.isFinite(step) || step < 0) step = last;
  return step;
}

function showPlanStep(step) {
  $("plan-step").value = String(step);
  $("plan-slider").value = String(step);
}

async function fetchPlan() {
  const step = planStep();
  showPlanStep(step);
  try {
    return await api("/api/plan", { run_id: state.run, step });
  } catch (err) {
    // live, the page may ask just as the run moves on: once more, for the newer step
    if (!(err instanceof ApiError && err.status === 409 && $("plan-follow").checked)) throw err;
    state.overview = await api("/api/overview");
    fillRuns(state.overview.runs);
    for (const r of state.overview.runs) state.marks[r.run_id] = [r.status, r.last_step];
    const newer = planStep();
    showPlanStep(newer);
    return api("/api/plan", { run_id: state.run, step: newer });
  }
}

function pickPlanStep(value) {
  const step = Number.parseInt(value, 10);
  if (!Number.isFinite(step) || step < 0) return;
  state.planStep = step;
  state.planFollow = false;
  $("plan-follow").checked = false;
  render("plan");
}

async function renderPlan() {
  const d = await fetchPlan();
  showPlanStep(d.step);
  const b = state.overview.building;
  const p = d.plan;
  const n = p.p_bat_kw.length;
  const xs = d.x_time_s;           // N+1 instants: k .. k+N
  const xu = xs.slice(0, n);       // the moves: k .. k+N−1
  const cols = (rows, names) => names.map((name, i) => ({ label: name, values: rows.map((r) => r[i]) }));
  $("plan-info").textContent = `Plan of step ${d.step} (${utc(d.time_utc)}), re-solved by the controller `
    + `(${d.solver}) from ${d.state_from}; forecast: ${d.forecast_source}. `
    + `Its first move differs from the recorded one by at most ${d.first_move_max_abs_diff_kw.toExponential(1)} kW. `
    + `Objective ${fmt(d.objective, 3)}.`;
  lineChart("plan-temps", $("plan-temps"), "Predicted temperatures θ(n|k) [°C]", xs, cols(p.theta_degc, b.zones), "°C");
  lineChart("plan-eps", $("plan-eps"), "ε̃(n|k) per zone [K]", xu, cols(d.eps_tilde_k, b.zones), "K", { stepped: true });
  lineChart("plan-heat", $("plan-heat"), "Heating per zone [kW]", xu, cols(p.q_heat_kw, b.building_zones), "kW", { stepped: true });
  lineChart("plan-cool", $("plan-cool"), "Cooling per zone [kW] (heat removed: −)", xu, cols(p.q_cool_kw, b.zones), "kW", { stepped: true });
  lineChart("plan-plant", $("plan-plant"), "CHP, boiler, heat rejected, battery, grid [kW]", xu, [
    { label: "P_chp (+)", values: p.p_chp_kw }, { label: "Q_chp (+)", values: p.q_chp_kw },
    { label: "Q_boiler (+)", values: p.q_rad_kw }, { label: "Q_dump", values: p.q_dump_kw },
    { label: "P_bat (charge +)", values: p.p_bat_kw },
    { label: "P_grid (import +, export −)", values: p.p_grid_kw }], "kW", { stepped: true });
  lineChart("plan-battery", $("plan-battery"), "Battery energy E(n|k) [kWh]", xs,
    [{ label: "E_bat", values: p.e_bat_kwh }], "kWh");
}

// --- history ---------------------------------------------------------------------------------

const HISTORY_SYNC = "history";   // uPlot's cursor.sync key: the history charts' cursors move together
const ZOOM_MIN_PX = 4;            // a drag narrower than this is a click, not a zoom

// The /api/history parameters of what History shows: the zoomed range, else a preset (hours
// ending with the run's last recorded step), else the form's range. Zoomed, the server is
// asked for two rows (a bucket's min and max) per pixel of the chart's width: finer buckets.
function historyParams() {
  const p = { run_id: state.run, group: $("history-group").value };
  const z = state.historyZoom;
  if (z) {
    p.start_utc = new Date(Math.floor(z.start) * 1000).toISOString();
    p.end_utc = new Date(Math.ceil(z.end) * 1000).toISOString();
    p.points = Math.max(16, Math.min(20000, 2 * Math.round(z.widthPx)));
  } else {
    if (state.historyHours) p.last_hours = state.historyHours;
    else {
      p.start_utc = isoFromZoneInput($("history-start").value);
      p.end_utc = isoFromZoneInput($("history-end").value);
    }
    p.points = $("history-points").value;
  }
  for (const k of Object.keys(p)) if (p[k] === null || p[k] === undefined || p[k] === "") delete p[k];
  return p;
}

// History moves with a live run while its range is open-ended and nobody zoomed
function historyFollows() {
  return !state.historyZoom && (state.historyHours !== null || !$("history-end").value);
}

function historyHref(params, resolution) {
  const url = new URL("/api/history.csv", location.origin);
  for (const [k, v] of Object.entries(params)) {
    if (resolution === "full" && k === "points") continue;
    url.searchParams.set(k, v);
  }
  if (resolution === "full") url.searchParams.set("resolution", "full");
  return url.pathname + url.search;
}

// A drag on any history chart (uPlot's setSelect hook; drag.setScale is off, so nothing is
// zoomed on the coarse data alone): every chart's x scale is set to the range at once (their
// setScale hook keeps them together), then the range is asked for again at the chart's width.
function zoomHistory(u) {
  const sel = u.select;
  if (!sel || sel.width < ZOOM_MIN_PX) return;
  const start = u.posToVal(sel.left, "x"), end = u.posToVal(sel.left + sel.width, "x");
  u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
  // the form's range before the first zoom: "undo zoom" goes back to it
  const before = state.historyZoom ? state.historyZoom.before
    : { start: $("history-start").value, end: $("history-end").value };
  state.historyZoom = { start, end, widthPx: u.over.getBoundingClientRect().width, before };
  syncHistoryScale(u, start, end);
  // once, though cursor.sync may hand the same drag to every chart
  clearTimeout(state.zoomTimer);
  state.zoomTimer = setTimeout(() => render("history"), 0);
}

let syncingScale = false;
function syncHistoryScale(from, min, max) {
  if (syncingScale) return;
  syncingScale = true;
  try {
    for (const [key, c] of Object.entries(state.charts)) {
      if (key.startsWith("history") && c !== from) c.setScale("x", { min, max });
    }
    if (from.scales.x.min !== min || from.scales.x.max !== max) from.setScale("x", { min, max });
  } finally { syncingScale = false; }
}

// The warm-up's spans [from, to) shaded under the series (uPlot's drawClear hook: before the
// grid and lines); the rectangles drawn are kept on the chart for the browser test.
function shadeSpans(spans) {
  return (u) => {
    const ctx = u.ctx, { left, top, width, height } = u.bbox;
    u.emsShaded = [];
    ctx.save();
    ctx.fillStyle = cssVar("--warmup");
    for (const [a, b] of spans) {
      const x0 = Math.max(left, u.valToPos(a, "x", true));
      const x1 = Math.min(left + width, u.valToPos(b, "x", true));
      if (x1 <= x0) continue;
      ctx.fillRect(x0, top, x1 - x0, height);
      u.emsShaded.push([a, b]);
    }
    ctx.restore();
  };
}

// The zone chart's reference lines from the building description: the building zones'
// reference temperature and the server zones' band (dashed, in the muted colour)
function referenceSeries(n) {
  const refs = state.overview.building.references;
  const ref = refs.find((r) => r.kind === "building" && r.reference_degc !== null);
  const band = refs.find((r) => r.kind === "server" && r.low_degc !== null);
  const line = (label, v, dash) => ({ label, values: new Array(n).fill(v), color: cssVar("--ref"), dash, line: true });
  const out = [];
  if (ref) out.push(line(`reference ${fmt(ref.reference_degc, 1)} °C (building zones)`, ref.reference_degc, [6, 4]));
  if (band) {
    out.push(line(`server band low ${fmt(band.low_degc, 1)} °C`, band.low_degc, [2, 3]));
    out.push(line(`server band high ${fmt(band.high_degc, 1)} °C`, band.high_degc, [2, 3]));
  }
  return out;
}

async function renderHistory() {
  const group = $("history-group").value;
  const t0 = performance.now();
  const params = historyParams();
  const d = await api("/api/history", params);
  const tData = performance.now() - t0;
  const box = $("history-charts");
  destroyCharts("history");
  box.replaceChildren();
  const zones = d.zones;
  const b = state.overview.building;
  const s = d.series;
  const n = d.x_time_s.length;
  const panels = {
    temperatures: [["Zone temperatures [°C]", [...column(s, "theta_degc", zones), ...referenceSeries(n)], "°C"],
      ["Ambient temperature [°C]", [{ label: "θ_air", values: s.theta_air_degc }], "°C"]],
    inputs: [["Heating per zone [kW]", column(s, "q_heat_kw", b.building_zones), "kW"],
      ["Cooling per zone [kW] (heat removed: −)", column(s, "q_cool_kw", zones), "kW"],
      ["CHP, battery, grid, PV, load [kW]", [{ label: "P_chp (+)", values: s.p_chp_kw },
        { label: "P_bat (charge +)", values: s.p_bat_kw }, { label: "P_grid (import +, export −)", values: s.p_grid_kw },
        { label: "P_pv (+)", values: s.p_pv_kw }, { label: "P_dem (load −)", values: s.p_dem_kw }], "kW"],
      ["Battery energy [kWh]", [{ label: "E_bat", values: s.e_bat_kwh }], "kWh"]],
    residuals: [["Residuals ε(k−1) per zone [K]", column(s, "residual_prev", zones), "K"],
      ["Estimates ε̃(0|k) per zone [K]", column(s, "eps_tilde_0", zones), "K"]],
  }[group];
  const z = state.historyZoom;
  panels.forEach(([title, series, unit], i) => {
    const div = el("div", { class: "chart" });
    box.append(div);
    const u = lineChart(`history-${i}`, div, title, d.x_time_s, series.filter((x) => x.values), unit, {
      cursor: { sync: { key: HISTORY_SYNC }, drag: { x: true, y: false, setScale: false } },
      hooks: { setSelect: [zoomHistory], drawClear: [shadeSpans(d.warmup_spans_s)],
        setScale: [(c, key) => { if (key === "x") syncHistoryScale(c, c.scales.x.min, c.scales.x.max); }] },
    });
    if (z) u.setScale("x", { min: z.start, max: z.end });
  });
  await new Promise((r) => requestAnimationFrame(() => r()));
  const total = performance.now() - t0;
  // the range shown, in the form (a preset's or a zoom's); the CSV links ask for the same
  if (z || state.historyHours) {
    $("history-start").value = d.x_time_s.length ? zoneInputValue((z ? z.start : d.x_time_s[0]) * 1000) : "";
    $("history-end").value = z ? zoneInputValue(z.end * 1000) : "";
  }
  for (const btn of document.querySelectorAll("#view-history .preset")) {
    const on = !z && String(state.historyHours ?? "") === btn.dataset.hours
      && (btn.dataset.hours !== "" || (!$("history-start").value && !$("history-end").value));
    btn.classList.toggle("active", on);
    btn.setAttribute("aria-pressed", String(on));
  }
  $("history-unzoom").hidden = !z;
  $("history-csv").href = historyHref(params, "shown");
  $("history-csv-full").href = historyHref(params, "full");
  window.emsRender.history = { n_steps: d.n_steps, rows: d.x_time_s.length, bucket_steps: d.bucket_steps,
    data_ms: tData, total_ms: total, params, follows: historyFollows() };
  const warm = d.warmup_spans_s.length ? " Warm-up shaded." : "";
  $("history-info").textContent = `${d.n_steps} steps, ${d.x_time_s.length} rows drawn `
    + `(min/max of ${d.bucket_steps} step${d.bucket_steps > 1 ? "s" : ""} per pair); `
    + `data ${tData.toFixed(0)} ms, first render ${total.toFixed(0)} ms.${warm}`
    + (z ? " Zoomed: drag again to zoom in, \u201cundo zoom\u201d to go back." : " Drag over a chart to zoom in.")
    + (historyFollows() && runMark(state.run).status === "running" ? " Following the live run." : "");
}

function pickHistoryPreset(hours) {
  state.historyHours = hours ? Number(hours) : null;
  state.historyZoom = null;
  $("history-start").value = "";
  $("history-end").value = "";
  render("history");
}

// --- energy and cost -------------------------------------------------------------------------

// [column, heading, decimals]: the summary's columns (DESIGN §2.2's signs: import and export
// are both counted positive here, each in its own column)
const ENERGY_COLUMNS = [
  ["grid_import_kwh", "grid import [kWh]", 0], ["grid_export_kwh", "grid export [kWh]", 0],
  ["pv_kwh", "PV [kWh]", 0], ["chp_electricity_kwh", "CHP electricity [kWh]", 0],
  ["gas_chp_kwh", "CHP fuel [kWh]", 0], ["gas_boiler_kwh", "boiler fuel [kWh]", 0],
  ["battery_charge_kwh", "battery charged [kWh]", 0], ["battery_discharge_kwh", "battery discharged [kWh]", 0],
  ["peak_import_kw", "peak import [kW]", 1], ["energy_cost_eur", "energy cost [€]", 0],
  ["peak_cost_eur", "peak cost [€]", 0], ["total_cost_eur", "total cost [€]", 0],
  ["n_steps", "steps", 0]];

async function renderEnergy() {
  const period = $("energy-period").value;
  const d = await api("/api/energy", { run_id: state.run, period });
  const head = el("tr", {}, el("th", {}, period), ...ENERGY_COLUMNS.map(([, h]) => el("th", {}, h)));
  const rows = d.rows.map((r) => el("tr", {}, el("td", {}, r[period]),
    ...ENERGY_COLUMNS.map(([c, , dec]) => el("td", {}, fmt(r[c], dec)))));
  const t = d.totals;
  const total = t ? [el("tr", { class: "total" }, el("td", {}, "run"),
    ...ENERGY_COLUMNS.map(([c, , dec]) => el("td", {}, c in t ? fmt(t[c], dec) : "")))] : [];
  $("energy-table").replaceChildren(head, ...rows, ...total);
  $("energy-info").textContent = d.rows.length
    ? `Per local ${period} (${d.timezone}), warm-up excluded, from the recorded steps: the plant's `
      + "delivered power where recorded, else the plan; the same functions as the report's KPIs. "
      + "The peak import is priced per month (a day has no peak cost); the run row is the report's kpis.csv."
    : "No steps past the warm-up recorded yet.";
}

// --- alarms (raised and cleared by the datastore; the header shows the active ones) -----------

function showAlarmBadge(d) {
  const badge = $("alarm-badge");
  badge.className = `alarm-badge ${d.most_severe || "none"}`;
  badge.textContent = d.active
    ? `${d.active} alarm${d.active === 1 ? "" : "s"} (${d.most_severe})` : "no alarms";
  badge.title = d.active ? `${d.unacknowledged} not acknowledged` : "no active alarms";
}

// the header's count: at start, with every event of the stream and every ALARM_POLL_MS
async function refreshAlarms() {
  clearTimeout(state.alarmTimer);
  state.alarmTimer = setTimeout(refreshAlarms, ALARM_POLL_MS);
  try {
    const d = await api("/api/alarms", { active: true, limit: 1 });
    showAlarmBadge(d);
    if (state.view === "alarms") scheduleRefresh();
  } catch (err) { /* the header keeps what it showed; a view reports the error */ }
}

async function acknowledge(alarmId) {
  const resp = await fetch(`/api/alarms/${encodeURIComponent(alarmId)}/ack`, {
    method: "POST", credentials: "omit",
    headers: state.operateToken ? { Authorization: `Bearer ${state.operateToken}` } : {} });
  if (!resp.ok) {
    const body = await resp.json().catch(() => null);
    throw new ApiError(resp.status, body);
  }
  await render("alarms");
  refreshAlarms();
}

async function renderAlarms() {
  const activeOnly = $("alarms-active").checked;
  const d = await api("/api/alarms", { active: activeOnly ? true : null });
  showAlarmBadge(d);
  const can = Boolean(state.operateToken) || state.openStack;
  const head = el("tr", {}, ...["start", "end", "severity", "rule", "subject", "run", "text",
    "acknowledged"].map((h) => el("th", {}, h)));
  const rows = d.alarms.map((a) => {
    let ack = a.acked_by ? `${a.acked_by}, ${utc(a.acked_utc)}` : "–";
    if (!a.acked_by && can) {
      const btn = el("button", { type: "button", class: "ack", "data-alarm": String(a.alarm_id) }, "Acknowledge");
      btn.addEventListener("click", () => acknowledge(a.alarm_id).catch((err) => message(`acknowledge: ${err.message}`)));
      ack = btn;
    }
    return el("tr", { class: a.active ? "active" : "ended", "data-alarm": String(a.alarm_id) },
      el("td", {}, utc(a.start_utc)), el("td", {}, a.active ? "active" : utc(a.end_utc)),
      el("td", { class: `sev-${a.severity}` }, a.severity), el("td", {}, a.rule),
      el("td", {}, a.subject), el("td", {}, a.run_id || "–"), el("td", {}, a.text), el("td", {}, ack));
  });
  $("alarms-table").replaceChildren(head, ...rows);
  $("alarms-info").textContent = (d.alarms.length ? "" : "No alarms. ")
    + (can ? "Acknowledging records your token's name and the time; the alarm ends when its condition goes."
      : "To acknowledge, log in with a token that has the operate scope (this session only reads; "
        + "the token is held in this page's memory only, so after a reload log in again).");
}

// --- models ----------------------------------------------------------------------------------

async function renderModels() {
  const [usage, models] = await Promise.all([api("/api/model-usage", { run_id: state.run }), api("/api/models")]);
  const segs = usage.segments;
  const x = [], y = [];
  for (const sgm of segs) {
    for (const t of [sgm.first_utc, sgm.last_utc]) {
      x.push(Date.parse(t) / 1000);
      y.push(sgm.model_version ?? 0);
    }
  }
  lineChart("models-usage", $("models-usage-chart"), "Model version per step (0: none, ε̃ = 0)", x,
    [{ label: "version", values: y }], "version", { stepped: true, height: 180 });
  // each version's note from the registry, next to the version that decided the steps
  const notes = {};
  for (const m of models) for (const v of m.versions) notes[`${m.name} ${v.version}`] = v.note;
  $("models-usage").replaceChildren(
    el("tr", {}, ...["model", "version", "note", "steps", "from", "to"].map((h) => el("th", {}, h))),
    ...segs.map((sgm) => el("tr", {}, el("td", {}, sgm.model_name ?? "none (ε̃ = 0)"),
      el("td", {}, sgm.model_version ?? "–"), el("td", { class: "note" }, notes[`${sgm.model_name} ${sgm.model_version}`] ?? ""),
      el("td", {}, `${sgm.first_step}–${sgm.last_step} (${sgm.n_steps})`),
      el("td", {}, utc(sgm.first_utc)), el("td", {}, utc(sgm.last_utc)))));
  const list = $("models-list");
  if (!models.length) { list.replaceChildren(el("p", { class: "info" }, "The registry holds no models.")); return; }
  list.replaceChildren(...models.map((m) => el("div", { class: "model" },
    el("h4", {}, m.name, " ", ...Object.entries(m.aliases).map(([a, v]) => el("span", { class: "alias" }, `${a} → v${v}`))),
    el("table", { class: "data" },
      el("tr", {}, ...["version", "note", "created", "as of", "trained on", "rows (train/hold-out)", "hold-out MAE [K]", "aliases"].map((h) => el("th", {}, h))),
      ...m.versions.map((v) => {
        const maes = v.groups.flatMap((g) => g.holdout_mae_k || []);
        const mean = maes.length ? maes.reduce((a, b) => a + b, 0) / maes.length : null;
        const runs = v.selections.map((s) => `${s.run_id} ${utc(s.start_utc)} → ${utc(s.end_utc)}`).join("; ");
        return el("tr", {}, el("td", {}, `v${v.version}${v.deleted ? " (deleted)" : ""}`),
          el("td", { class: "note" }, v.note ?? ""), el("td", {}, utc(v.created_utc)), el("td", {}, utc(v.as_of)), el("td", {}, runs),
          el("td", {}, `${v.n_rows} (${v.n_train}/${v.n_holdout})`), el("td", {}, fmt(mean, 4)),
          el("td", {}, v.aliases.join(", ")));
      })))));
}

// --- study -----------------------------------------------------------------------------------

async function renderStudy() {
  const studies = await api("/api/studies");
  const select = $("study");
  const chosen = select.value;
  select.replaceChildren(...studies.map((s) => el("option", { value: s.study }, s.study)));
  if (!studies.length) {
    $("study-body").replaceChildren(el("p", { class: "info" }, "No study reports in the data directory (ems study writes them)."));
    return;
  }
  if (studies.some((s) => s.study === chosen)) select.value = chosen;
  const d = await api(`/api/studies/${encodeURIComponent(select.value)}`);
  const base = `/api/studies/${encodeURIComponent(d.study)}/files/`;
  const figures = d.figures.map((f) => {
    const img = el("img", { src: base + encodeURIComponent(f), alt: f });
    const loaded = new Promise((resolve) => {
      img.addEventListener("load", resolve);
      img.addEventListener("error", resolve);
    });
    return { loaded, figure: el("figure", { class: "figure" }, img, el("figcaption", {}, f)) };
  });
  $("study-body").replaceChildren(
    ...d.tables.map((t) => el("div", { class: "scroll" }, el("h3", {}, t.title, " ", el("a", { href: base + t.file }, t.file)),
      el("table", { class: "data nowrap" }, el("tr", {}, ...t.header.map((h) => el("th", {}, h))),
        ...t.rows.map((r) => el("tr", {}, ...r.map((c) => el("td", {}, c))))))),
    ...figures.map((f) => f.figure));
  await Promise.all(figures.map((f) => f.loaded));
}

const RENDER = { now: renderNow, plan: renderPlan, history: renderHistory, energy: renderEnergy, models: renderModels, study: renderStudy, alarms: renderAlarms };

// --- wiring ----------------------------------------------------------------------------------

window.addEventListener("hashchange", route);
$("run").addEventListener("change", (e) => {
  state.run = e.target.value;
  state.planStep = null;
  state.planFollow = null;
  state.historyZoom = null;
  render(state.view);
});
$("plan-step").addEventListener("change", (e) => pickPlanStep(e.target.value));
$("plan-slider").addEventListener("input", (e) => { $("plan-step").value = e.target.value; });
$("plan-slider").addEventListener("change", (e) => pickPlanStep(e.target.value));
$("plan-follow").addEventListener("change", (e) => {
  state.planFollow = e.target.checked;
  if (e.target.checked) state.planStep = null;
  render("plan");
});
$("history-form").addEventListener("submit", (e) => {
  e.preventDefault();
  state.historyHours = null;
  state.historyZoom = null;
  render("history");
});
for (const btn of document.querySelectorAll("#view-history .preset")) {
  btn.addEventListener("click", () => pickHistoryPreset(btn.dataset.hours));
}
$("history-unzoom").addEventListener("click", () => {
  const z = state.historyZoom;
  if (z) { $("history-start").value = z.before.start; $("history-end").value = z.before.end; }
  state.historyZoom = null;
  render("history");
});
$("history-group").addEventListener("change", () => render("history"));
$("study").addEventListener("change", () => render("study"));
$("energy-period").addEventListener("change", () => render("energy"));
$("alarms-active").addEventListener("change", () => render("alarms"));
$("tz").addEventListener("change", (e) => {
  state.tz = e.target.value;
  for (const id of ["history-start-zone", "history-end-zone"]) $(id).textContent = state.tz;
  render(state.view);
});
$("logout").addEventListener("click", () => { logout().catch((err) => message(`logout: ${err.message}`)); });
$("login-form").addEventListener("submit", (e) => { login(e).catch((err) => { $("login-error").textContent = err.message; }); });
window.addEventListener("resize", () => {
  for (const u of Object.values(state.charts)) u.setSize({ width: chartWidth(u.root.parentElement), height: u.height });
});
start().catch((err) => message(`start: ${err.message}`));
