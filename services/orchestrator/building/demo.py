"""The accelerated building demo (``ems building-demo``, :mod:`services.orchestrator.cli.demo_cli`): run a building — virtual building, gateway and controller on one clock.

Starts, each as its own process on free loopback ports, with a fresh SQLite datastore in
``<data_dir>/building-demo/<run id>/``:

1. the datastore;
2. the virtual building (``ems vbuilding``: the twin FMU behind a Modbus TCP, OPC UA or BACnet/IP
   server);
3. the gateway (``services.gateway.app``) with the mapping the virtual building wrote, the
   token, the data set as forecast provider, its audit trail in the datastore;
4. the controller with its wall-clock scheduler on (``EMS_SCHEDULE_ENABLED``), driving the
   gateway every cycle (``EMS_SCHEDULE_OFFSET_S`` after each step boundary);

all on one accelerated site clock (``EMS_CLOCK_*``), held (``EMS_CLOCK_START_FILE``) until
every one of them answers ready: step 0 begins then, however long a busy machine took to start
them (a clock started at launch let the first cycle come too late). It waits until the cycle of
the last of ``--hours`` of simulated time is recorded, stops everything (the gateway's shutdown runs its
fallbacks) and prints a summary read back from the datastore: cycles recorded, degraded
cycles, tracking RMSE over the building zones (DESIGN §6), set-point writes in the audit
trail, the steps the virtual PLC ran under EMS and local control and, once the gateway has
stopped, the field server's own account (BACnet: the commands and relinquishes it received per
priority, who commands its set-points). ``--compare`` then runs
the same period through the SiL loop (``ems run``'s driver against the twin, scenario S0, no
warm-up) and prints both RMSEs.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

OFFSET_FRACTION = 0.3   # a cycle runs this far into its step (the field is read meanwhile)
READY_TIMEOUT_S = 300.0  # longest wall wait for one process to answer ready (a busy machine)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    url: str = ""

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout_s: float = 15.0) -> None:
        if not self.alive():
            return
        self.popen.terminate()
        try:
            self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(5)


@dataclass
class Summary:
    run_id: str
    protocol: str
    speed: float
    hours: float
    start_utc: str
    steps_expected: int
    cycles: int
    degraded_cycles: int
    released_cycles: int
    held_cycles: int
    rmse_k: float
    rmse_steps: int
    writes: int
    plc_steps_ems: int | None
    plc_steps_local: int | None
    wall_s: float
    degraded_reasons: dict[str, int] = field(default_factory=dict)
    field_bus: dict[str, Any] = field(default_factory=dict)   # after the gateway stopped
    audited: dict[str, int] = field(default_factory=dict)
    """The request audit trail of the demo's state-changing requests (issue 28 item 6):
    ``"<service> <principal> <METHOD> <route> <status>"`` → how many."""
    compare: dict[str, Any] | None = None


def _spawn(name: str, cmd: list[str], env: dict[str, str], log_dir: Path, url: str = "") -> Proc:
    log = log_dir / f"{name}.log"
    with open(log, "ab") as fh:
        popen = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=fh,
                                 stderr=subprocess.STDOUT, start_new_session=True)
    return Proc(name, popen, log, url)


def _uvicorn(app: str, port: int) -> list[str]:
    return [sys.executable, "-m", "uvicorn", app, "--factory", "--host", "127.0.0.1",
            "--port", str(port), "--log-level", "warning", "--no-access-log"]


def _wait_http(proc: Proc, path: str, timeout_s: float, token: str | None = None) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    while time.monotonic() < deadline:
        if not proc.alive():
            raise RuntimeError(f"{proc.name} exited during start; see {proc.log}:\n"
                               + _tail(proc.log))
        with contextlib.suppress(httpx.HTTPError):
            # up is an answer of 2xx: a 401 (no or a wrong token) or a 503 (not ready) is not
            if httpx.get(proc.url + path, timeout=2.0, headers=headers).status_code < 300:
                return
        time.sleep(0.2)
    raise RuntimeError(f"{proc.name} did not answer within {timeout_s:.0f} s; see {proc.log}")


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def start_of_day(day: str, tz: str) -> datetime:
    """00:00 local of ``day`` (YYYY-MM-DD) as UTC."""
    d = datetime.fromisoformat(day)
    return d.replace(tzinfo=ZoneInfo(tz)).astimezone(UTC)


def summarize(records: list[Any], building: Any, n_steps: int) -> dict[str, Any]:
    """Cycles, degraded / held / released cycles and the tracking RMSE of a run's records.

    The RMSE is DESIGN §6's: Σ_i w_i sqrt(mean_k (θ_i(k) − θ_set)²) over the building zones,
    from the recorded measurements; steps whose state was not good are left out.
    """
    import numpy as np

    from services.orchestrator.study.metrics import tracking_rmse
    from shared.schemas.controller import HELD_SINCE_KEY, RELEASED_KEY, STATE_NOT_GOOD_KEY

    recs = [r for r in records if 0 <= r.step < n_steps]
    reasons: dict[str, int] = {}
    for r in recs:
        for flag in r.degraded:
            key = flag.split(":", 1)[0]
            reasons[key] = reasons.get(key, 0) + 1
    good = [r for r in recs if not r.cost_terms.get(STATE_NOT_GOOD_KEY)]
    theta = np.array([r.theta_degc for r in good], float).reshape(len(good), building.n_zones)
    rmse = (tracking_rmse(theta[:, building.building_idx], building.comfort_weights,
                          building.ocp.theta_set_degc) if len(good) else float("nan"))
    return {"cycles": len(recs), "degraded_cycles": sum(bool(r.degraded) for r in recs),
            "released_cycles": sum(bool(r.cost_terms.get(RELEASED_KEY)) for r in recs),
            "held_cycles": sum(HELD_SINCE_KEY in r.cost_terms for r in recs),
            "rmse_k": float(rmse), "rmse_steps": len(good), "degraded_reasons": reasons}


def run_demo(*, protocol: str, hours: float, speed: float, day: str, dataset: str,
             compare: bool, data_dir: Path | None,
             ready_timeout_s: float = READY_TIMEOUT_S) -> Summary:
    from services.orchestrator.stack.processes import free_ports
    from shared.boundary.store import load_span
    from shared.building import load_building
    from shared.clients.datastore import DatastoreClient
    from shared.clients.gateway import BUILDING_SIMULATION_ID, GatewayClient
    from shared.clock import SiteClock
    from shared.schemas.datastore import RunCreate
    from shared.settings import ServiceSettings
    from shared.version import code_version

    base = ServiceSettings()
    data_dir = Path(data_dir or base.data_dir).resolve()
    building = load_building(base.building_file)
    start = start_of_day(day, building.site.timezone)
    step_s = building.ocp.ts_s
    n_steps = round(hours * 3600 / step_s)
    year = start.astimezone(ZoneInfo(building.site.timezone)).year
    run_id = f"building-{protocol}-{start:%Y%m%d}-{hours:g}h-{datetime.now(UTC):%H%M%S}"
    demo_dir = data_dir / "building-demo" / run_id
    log_dir = demo_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    # the data set exists before the clock starts (a synthetic year is built on first use)
    load_span(dataset, start, start + timedelta(seconds=step_s * (n_steps + 400)), data_dir,
              building=building)
    token = secrets.token_urlsafe(24)
    p_ds, p_gw, p_ctl, p_field, p_ctrl, p_none = free_ports(6)
    unused = f"http://127.0.0.1:{p_none}"
    common = {**os.environ, "PYTHONUNBUFFERED": "1", "EMS_API_TOKEN": token,
              "EMS_DATA_DIR": str(data_dir), "EMS_DATASTORE_URL": f"http://127.0.0.1:{p_ds}",
              "EMS_ESTIMATOR_URL": unused, "EMS_TWIN_URL": unused}
    if base.building_file is not None:
        common["EMS_BUILDING_FILE"] = str(base.building_file)
    procs: list[Proc] = []
    t_wall0, started_utc = time.monotonic(), datetime.now(UTC)
    step_wall_s = step_s / speed
    wait_s = ready_timeout_s
    try:
        ds = _spawn("datastore", _uvicorn("services.datastore.app:create_app", p_ds),
                    {**common, "EMS_DATABASE_URL": f"sqlite:///{demo_dir / 'resems.db'}"},
                    log_dir, f"http://127.0.0.1:{p_ds}")
        procs.append(ds)
        _wait_http(ds, "/ready", wait_s, token)
        store = DatastoreClient(ds.url, token=token, timeout_s=30)
        store.create_run(RunCreate(
            run_id=run_id, scenario="S0", year=year, dataset=dataset,
            building_fingerprint=building.fingerprint(), code_version=code_version(),
            config={"kind": "building-demo", "protocol": protocol, "speed": speed,
                    "start_utc": start.isoformat(), "n_steps": n_steps}))
        # every process gets the clock held at the run's start; it starts once all are ready
        clock = SiteClock.held(speed, start, start_file=demo_dir / "clock-start.json")
        clock_env = clock.settings().environment()
        mapping_file = demo_dir / "mapping.yaml"
        state_file = demo_dir / "vbuilding.json"
        vb = _spawn("vbuilding", [sys.executable, "-m", "services.cli", "vbuilding",
                                  "--protocol", protocol, "--port", str(p_field),
                                  "--control-port", str(p_ctrl), "--mapping-out",
                                  str(mapping_file), "--state-file", str(state_file),
                                  "--dataset", dataset, "--year", str(year),
                                  "--start", start.isoformat(), "--data-dir", str(data_dir)],
                    {**common, **clock_env}, log_dir, f"http://127.0.0.1:{p_ctrl}")
        procs.append(vb)
        _wait_http(vb, "/state", wait_s)
        gw = _spawn("gateway", _uvicorn("services.gateway.app:create_app", p_gw),
                    {**common, **clock_env, "EMS_GATEWAY_MAPPING_FILE": str(mapping_file),
                     "EMS_GATEWAY_START_UTC": start.isoformat(),
                     "EMS_GATEWAY_MAX_ADVANCE_WAIT_S": "60",
                     "EMS_FORECAST_SOURCE": "dataset", "EMS_FORECAST_DATASET": dataset},
                    log_dir, f"http://127.0.0.1:{p_gw}")
        procs.append(gw)
        _wait_http(gw, "/ready", wait_s, token)   # ready: connected to the virtual building
        # ... and serving what a cycle asks: its first forecast reads the data set, seconds on
        # a busy machine that would otherwise come out of the first step
        gw_client = GatewayClient(gw.url, token=token, timeout_s=wait_s)
        gw_client.observation(BUILDING_SIMULATION_ID, building.ocp.horizon_steps)
        gw_client.close()
        ctl = _spawn("controller", _uvicorn("services.controller.app:create_app", p_ctl),
                     {**common, **clock_env, "EMS_GATEWAY_URL": gw.url,
                      "EMS_SCHEDULE_ENABLED": "true", "EMS_SCHEDULE_RUN_ID": run_id,
                      "EMS_SCHEDULE_SIMULATION_ID": BUILDING_SIMULATION_ID,
                      "EMS_SCHEDULE_START_UTC": start.isoformat(),
                      "EMS_SCHEDULE_OFFSET_S": repr(OFFSET_FRACTION * step_s),
                      "EMS_SCHEDULE_RETRY_S": repr(max(60.0, 0.05 * speed))},
                     log_dir, f"http://127.0.0.1:{p_ctl}")
        procs.append(ctl)
        # /health answers once the lifespan is done: the OCP built and its solver warmed
        _wait_http(ctl, "/health", wait_s)
        clock.start()   # step 0 begins now, in every process
        # the run: n steps of the site clock, until the last one's cycle is recorded (the
        # highest step, so a missed cycle before it does not keep the loop waiting)
        end = start + timedelta(seconds=step_s * n_steps)
        deadline = clock.to_wall(end) + timedelta(seconds=30 + 2 * step_wall_s)
        while datetime.now(UTC) < deadline:
            for p in procs:
                if not p.alive():
                    raise RuntimeError(f"{p.name} died; see {p.log}:\n{_tail(p.log)}")
            latest = store.run_status(run_id).latest_step
            if latest is not None and latest >= n_steps - 1:
                break
            time.sleep(min(1.0, step_wall_s / 2))
        plc = _json_get(vb.url + "/state")
        ctl.stop()
        gw.stop()
        # what the gateway's stop left on the field bus (BACnet: its commands relinquished)
        field_bus = _json_get(vb.url + "/state").get("field_bus", {})
        records = store.read_steps(run_id, start_utc=start)
        writes = len(store.read_audit(action="write", limit=100_000,   # wall-clock times
                                      start_utc=clock.to_wall(start),
                                      end_utc=clock.to_wall(end)))
        vb.stop()
        audited = _audited(store, started_utc)
        s = summarize(records, building, n_steps)
        summary = Summary(run_id=run_id, protocol=protocol, speed=speed, hours=hours,
                          start_utc=start.isoformat(), steps_expected=n_steps, writes=writes,
                          plc_steps_ems=plc.get("steps_ems"), plc_steps_local=plc.get("steps_local"),
                          wall_s=round(time.monotonic() - t_wall0, 1), field_bus=field_bus,
                          audited=audited, **s)
        if compare:
            summary.compare = _compare(store, common, log_dir, ds.url, building, start, n_steps,
                                       year, dataset, data_dir, demo_dir / "sil")
        store.close()
        (demo_dir / "summary.json").write_text(json.dumps(asdict(summary), indent=2))
        return summary
    finally:
        for p in reversed(procs):
            p.stop()


def _audited(store: Any, since_utc: datetime) -> dict[str, int]:
    """The request audit records from ``since_utc`` on (the services flush their trail as they
    stop), counted by service, principal, method, route and status."""
    counts: dict[str, int] = {}
    cursor = None
    while True:
        page = store.read_request_audit(cursor=cursor, limit=1000, start_utc=since_utc)
        for r in page.records:
            key = f"{r.service} {r.principal} {r.method} {r.route} {r.status}"
            counts[key] = counts.get(key, 0) + 1
        if (cursor := page.next_cursor) is None:
            return dict(sorted(counts.items()))


def _json_get(url: str) -> dict[str, Any]:
    import httpx

    try:
        return dict(httpx.get(url, timeout=5.0).json())
    except (httpx.HTTPError, ValueError):
        return {}


def _compare(store: Any, common: dict[str, str], log_dir: Path, datastore_url: str,
             building: Any, start: datetime, n_steps: int, year: int, dataset: str,
             data_dir: Path, state_dir: Path) -> dict[str, Any]:
    """The same period through the SiL loop: ``ems run --scenario S0 --days … --warmup-days 0``."""
    from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
    from services.orchestrator.run.scenarios import Period, RunSpec
    from services.orchestrator.settings import OrchestratorSettings
    from services.orchestrator.stack.processes import free_ports

    p_twin, p_ctl = free_ports(2)
    env = {**common, "EMS_TWIN_URL": f"http://127.0.0.1:{p_twin}"}
    twin = _spawn("sil-twin", _uvicorn("services.twin.app:create_app", p_twin), env, log_dir,
                  f"http://127.0.0.1:{p_twin}")
    ctl = _spawn("sil-controller", _uvicorn("services.controller.app:create_app", p_ctl), env,
                 log_dir, f"http://127.0.0.1:{p_ctl}")
    try:
        _wait_http(twin, "/health", 90)
        _wait_http(ctl, "/health", 90)
        tz = ZoneInfo(building.site.timezone)
        first = start.astimezone(tz)
        period = Period(first, first + timedelta(seconds=building.ocp.ts_s * n_steps), 0.0,
                        building.ocp.ts_s)
        spec = RunSpec("S0", year, period, dataset)
        options = RunOptions(seed=42, tag=f"{first:%m%d}-sil")
        settings = OrchestratorSettings(data_dir=data_dir).model_copy(update={
            "api_token": common["EMS_API_TOKEN"], "twin_url": twin.url, "controller_url": ctl.url,
            "datastore_url": datastore_url, "estimator_url": common["EMS_ESTIMATOR_URL"]})
        clients = StackClients.from_settings(settings)
        t0 = time.monotonic()
        run = RunDriver(clients, building, state_dir, options=options,   # a fresh run
                        snapshot_every=10_000).run(spec)
        wall = time.monotonic() - t0
        clients.close()
        s = summarize(store.read_steps(run.run_id), building, n_steps)
        return {"run_id": run.run_id, "rmse_k": s["rmse_k"], "cycles": s["cycles"],
                "degraded_cycles": s["degraded_cycles"], "wall_s": round(wall, 1)}
    finally:
        ctl.stop()
        twin.stop()
