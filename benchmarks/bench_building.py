"""Building benchmark (issue #12 item 10): the whole control cycle over the gateway and the
virtual building, and EMS death → the building's local control, per protocol.

    python benchmarks/bench_building.py [--cycles 30] [--reps 3] [--speed 1800] [--out F]

For each protocol (modbus_tcp, opcua) it starts, as processes on free loopback ports, with
``services.orchestrator.building.demo``'s helpers: the virtual building (``ems vbuilding``, the
twin FMU behind the field server, playing the site's PLC), the gateway in front of it
(``services.gateway.app``, the mapping the virtual building wrote, the data set as forecast
provider, its audit trail in the datastore) and — shared by both protocols — a SQLite
datastore; all on the virtual building's accelerated site clock (``EMS_CLOCK_*``).

* ``cycle_ms``: ``Controller.run_cycle`` in this process, driving the gateway over HTTP with
  the real client (``shared.clients.gateway.GatewayClient``) and recording into the datastore
  process (``--recorder datastore``; ``fake``: the in-memory ``FakeRecorder``). One cycle per
  step, started ``OFFSET_FRACTION`` of a step after its boundary (as ``ems building-demo``'s
  scheduler does). Timed end to end: observation (measurement + forecast, one request), ε̃
  (no estimator, model_name None: ε̃ = 0, no request), the OCP solve over the full horizon,
  the step record written, ``PUT inputs`` — which returns once the gateway has written every
  set-point (and enable) to the device and read each back (confirmed or not; the confirmed
  and failed writes are counted from ``/gateway/status``). The first cycle (OCP build) is
  reported apart and left out of the median / p95.
* ``controller_death_s``: the controller service as a process with its wall-clock scheduler
  (``EMS_SCHEDULE_ENABLED``) drives the building until the PLC runs under EMS control; it is
  SIGKILLed at a seeded random phase of the step; time until the virtual PLC reports local
  control (the set-points' lease ends — 1.5 cycles after the last write — the gateway's
  ``clear_enable`` fallback clears ``enable``, the PLC's I/O scan reads it). So it is the
  lease left at the kill (0.5 to 1.5 cycles, depending on the phase; reported per kill) plus
  the fallback's latency (``after_lease_end_s``: the gateway's lease loop tick, 0.1 s, the
  fallback writes with their read-backs, the PLC's 0.05-s I/O scan, the 0.02-s poll).
* ``gateway_death_s``: a cycle (in-process controller) puts the PLC under EMS control; the
  gateway process is SIGKILLed (no shutdown, no fallback) at a seeded random phase; time until
  the PLC's heartbeat watchdog hands over to local control. The watchdog counts from the last
  heartbeat change the PLC saw, so the figure lies between the watchdog less one heartbeat
  period and the watchdog, plus the PLC's I/O scan. The gateway is started again for the next
  repetition (``gateway_restart_to_all_good_s``: process start to every point good).

``cycle_late_conflicts`` lists cycle attempts whose step ended before their write (409, not
timed); on the 1-s steps of the default speed the first attempt after the gateway starts
(its first forecast, the OCP build, the datastore's first write) usually does.

Local control is detected as ``tests/integration/vbuilding/test_gateway_faults.py`` does:
the virtual building's state (``GET /state`` of its control API) reporting mode ``local``,
polled every 20 ms. Prints one JSON object (``--out``: also to a file). Times are wall clock;
the machine's load shows in the p95.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import secrets
import signal
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.controller.adapters import GatewayAdapter, RecorderAdapter
from services.controller.cycle import Controller
from services.controller.fakes import FakeRecorder
from services.controller.solving import OcpPool
from services.orchestrator.building.demo import (
    OFFSET_FRACTION,
    Proc,
    _json_get,
    _spawn,
    _uvicorn,
    _wait_http,
    start_of_day,
)
from services.orchestrator.stack.processes import free_ports
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.clients.gateway import GatewayClient
from shared.errors import Conflict
from shared.schemas.controller import CycleRequest
from shared.schemas.datastore import RunCreate
from shared.settings import ServiceSettings
from shared.version import code_version

PROTOCOLS = {"modbus_tcp": "modbus", "opcua": "opcua"}
POLL_S = 0.02


def _ms(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1000.0
    return {"median": round(float(np.median(a)), 2), "p95": round(float(np.percentile(a, 95)), 2),
            "max": round(float(a.max()), 2), "n": len(xs)}


def _s(xs: list[float]) -> dict[str, float]:
    return {"median": round(statistics.median(xs), 3), "max": round(max(xs), 3), "n": len(xs)}


class TimedGateway(GatewayAdapter):
    """The controller's gateway port, timing its two calls of a cycle."""

    def __init__(self, client: Any) -> None:
        super().__init__(client)
        self.observe_s: float | None = None
        self.put_s: float | None = None

    def observation(self, simulation_id: str, horizon: int) -> Any:
        t = time.perf_counter()
        try:
            return super().observation(simulation_id, horizon)
        finally:
            self.observe_s = time.perf_counter() - t

    def put_inputs(self, simulation_id: str, inputs: Any) -> object:
        t = time.perf_counter()
        try:
            return super().put_inputs(simulation_id, inputs)
        finally:
            self.put_s = time.perf_counter() - t


class Bench:
    def __init__(self, args: argparse.Namespace) -> None:
        base = ServiceSettings()
        self.args = args
        self.data_dir = Path(args.data_dir or base.data_dir).resolve()
        self.building = load_building(base.building_file)
        self.work = Path(tempfile.mkdtemp(prefix="bench-building-"))
        self.token = secrets.token_urlsafe(24)
        self.rng = random.Random(args.seed)
        self.step_wall_s = self.building.ocp.ts_s / args.speed
        p_ds, p_none = free_ports(2)
        self.common = {k: v for k, v in os.environ.items() if not k.startswith("EMS_CLOCK_")}
        self.common.update({
            "PYTHONUNBUFFERED": "1", "EMS_API_TOKEN": self.token,
            "EMS_DATA_DIR": str(self.data_dir),
            "EMS_DATASTORE_URL": f"http://127.0.0.1:{p_ds}",
            "EMS_ESTIMATOR_URL": f"http://127.0.0.1:{p_none}",
            "EMS_TWIN_URL": f"http://127.0.0.1:{p_none}"})
        if base.building_file is not None:
            self.common["EMS_BUILDING_FILE"] = str(base.building_file)
        self.procs: list[Proc] = []
        self.ds = self._start(
            "datastore", _uvicorn("services.datastore.app:create_app", p_ds),
            {**self.common, "EMS_DATABASE_URL": f"sqlite:///{self.work / 'resems.db'}"},
            f"http://127.0.0.1:{p_ds}", "/ready", 90)
        self.store = DatastoreClient(self.ds.url, token=self.token, timeout_s=30)

    def _start(self, name: str, cmd: list[str], env: dict[str, str], url: str, path: str,
               timeout_s: float, token: str | None = None) -> Proc:
        p = _spawn(name, cmd, env, self.work, url)
        self.procs.append(p)
        _wait_http(p, path, timeout_s, token)
        return p

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()
        self.store.close()

    # --- one protocol --------------------------------------------------------------------------
    def protocol(self, protocol: str) -> dict[str, Any]:
        a, b = self.args, self.building
        name = PROTOCOLS[protocol]
        p_field, p_ctrl = free_ports(2)
        mapping_file = self.work / f"{name}-mapping.yaml"
        state_file = self.work / f"{name}-vbuilding.json"
        start = start_of_day(a.start, b.site.timezone)
        self.rng = random.Random(a.seed)   # the same kill phases for every protocol
        t0 = time.monotonic()
        vb = self._start(f"vbuilding-{name}",
                         [sys.executable, "-m", "services.cli", "vbuilding", "--protocol", name,
                          "--port", str(p_field), "--control-port", str(p_ctrl),
                          "--speed", repr(a.speed), "--engine", a.engine,
                          "--mapping-out", str(mapping_file), "--state-file", str(state_file),
                          "--dataset", a.dataset, "--year", str(start.year),
                          "--start", start.isoformat(), "--data-dir", str(self.data_dir)],
                         self.common, f"http://127.0.0.1:{p_ctrl}", "/state", 120)
        while not state_file.exists():
            time.sleep(0.1)
        info = json.loads(state_file.read_text())
        clock_env = info["clock_env"]
        start_utc = datetime.fromisoformat(info["start_utc"])
        self.gw_env = {**self.common, **clock_env, "EMS_GATEWAY_MAPPING_FILE": str(mapping_file),
                       "EMS_GATEWAY_START_UTC": start_utc.isoformat(),
                       "EMS_GATEWAY_MAX_ADVANCE_WAIT_S": "60",
                       "EMS_FORECAST_SOURCE": "dataset", "EMS_FORECAST_DATASET": a.dataset}
        gw = self._gateway(name)
        out: dict[str, Any] = {"startup_s": round(time.monotonic() - t0, 1)}
        client = GatewayClient(gw.url, token=self.token, timeout_s=10)
        self._wait_good(client, 30)
        status = self._status(gw)
        out["watchdog_s"] = round(3 * self._mapping_value(mapping_file, "heartbeat_period_s"), 3)
        out["lease_s"] = round(1.5 * self._mapping_value(mapping_file, "control_cycle_s"), 3)

        # (a) the whole cycle
        run_id = f"bench-{name}-{datetime.now(UTC):%H%M%S}"
        if a.recorder == "datastore":
            self.store.create_run(RunCreate(
                run_id=run_id, scenario="S0", year=start.year, dataset=a.dataset,
                building_fingerprint=b.fingerprint(), code_version=code_version(),
                config={"kind": "bench-building", "protocol": protocol, "speed": a.speed}))
            recorder: Any = RecorderAdapter(self.store)
        else:
            recorder = FakeRecorder()
            recorder.add_run(run_id)
        port = TimedGateway(client)
        ctl = Controller(b, port, None, recorder, pool=OcpPool(b),
                         horizon_steps=a.horizon or None)
        before = self._status(gw)
        cycles: list[float] = []
        observe, put, solve, rest = [], [], [], []
        degraded: dict[str, int] = {}
        statuses: dict[str, int] = {}
        first: list[float] = []
        late: list[str] = []
        while len(cycles) < a.cycles:
            k = self._next_cycle_time(client)
            t = time.perf_counter()
            try:
                res = ctl.run_cycle(CycleRequest(run_id=run_id, simulation_id="building", step=k))
            except Conflict as exc:   # the step ended before its write: counted, not timed
                late.append(f"{time.perf_counter() - t:.3f} s: {exc.detail}")
                if len(late) > 5:
                    raise
                continue
            dt = time.perf_counter() - t
            for f in res.degraded:
                degraded[f.split(":", 1)[0]] = degraded.get(f.split(":", 1)[0], 0) + 1
            st = res.record.solver_status or "none"
            statuses[st] = statuses.get(st, 0) + 1
            if not first:   # the first cycle builds the OCP (and warms every service up)
                first.append(dt)
                continue
            cycles.append(dt)
            observe.append(port.observe_s or 0.0)
            put.append(port.put_s or 0.0)
            sv = res.record.solve_time_s or 0.0
            solve.append(sv)
            rest.append(dt - (port.observe_s or 0.0) - (port.put_s or 0.0) - sv)
        after = self._status(gw)
        out["cycle_ms"] = _ms(cycles) | {"first_cycle_ms": round(first[0] * 1000, 1)}
        out["cycle_late_conflicts"] = late
        out["cycle_parts_ms"] = {
            "observation (measurement + forecast)": _ms(observe),
            "solve (solver's time)": _ms(solve),
            "put_inputs (write + read-back)": _ms(put),
            "rest (checks, record written, overhead)": _ms(rest)}
        out["cycle_share_of_step_p95"] = round(float(np.percentile(cycles, 95)) / self.step_wall_s, 3)
        out["cycle_writes"] = {"writes": after["writes"] - before["writes"],
                               "confirmed": after["confirmed_writes"] - before["confirmed_writes"],
                               "failed": after["failed_writes"] - before["failed_writes"]}
        out["cycle_solver_status"] = statuses
        out["cycle_degraded"] = degraded
        out["setpoints_written_per_cycle"] = len(status["setpoints"])

        # (b) EMS death → local control
        ctl_death, gw_death, lease_left, ctl_after_lease, gw_restart = [], [], [], [], []
        reasons: dict[str, list[str]] = {"controller": [], "gateway": []}
        for rep in range(a.reps):
            # the controller (a process with its scheduler) killed
            p_ctl, = free_ports(1)
            cproc = self._start(
                f"controller-{name}-{rep}", _uvicorn("services.controller.app:create_app", p_ctl),
                {**self.common, **clock_env, "EMS_GATEWAY_URL": gw.url,
                 "EMS_SCHEDULE_ENABLED": "true", "EMS_SCHEDULE_RUN_ID": f"{run_id}-sched-{rep}",
                 "EMS_SCHEDULE_SIMULATION_ID": "building",
                 "EMS_SCHEDULE_START_UTC": start_utc.isoformat(),
                 "EMS_SCHEDULE_OFFSET_S": repr(OFFSET_FRACTION * b.ocp.ts_s),
                 "EMS_SCHEDULE_RETRY_S": repr(max(60.0, 0.05 * a.speed))},
                f"http://127.0.0.1:{p_ctl}", "/health", 120)
            # under EMS control, after at least two scheduled cycles
            sched = f"{run_id}-sched-{rep}"
            self._until(lambda s=sched: self._recorded(s) >= 2 and self._mode(vb) == "ems",
                        30 * self.step_wall_s + 30)
            self._random_phase(client)
            os.killpg(cproc.popen.pid, signal.SIGKILL)
            killed = time.monotonic()
            # the leases as the kill left them: read once a write the controller had in flight
            # has landed (the lease is ≥ 0.5 cycles from its end here: writes come every cycle)
            time.sleep(0.15 * self.step_wall_s)
            t_st = time.monotonic()
            leases = [s["lease_remaining_s"] + (t_st - killed)
                      for s in self._status(gw)["setpoints"] if s["lease_remaining_s"] is not None]
            took = self._until(lambda: self._mode(vb) == "local", 10 * self.step_wall_s + 5,
                               since=killed)
            cproc.popen.wait(5)
            self.procs.remove(cproc)
            ctl_death.append(took)
            if leases:
                lease_left.append(min(leases))      # the first lease to end clears enable
                ctl_after_lease.append(took - min(leases))
            reasons["controller"].append(str(_json_get(vb.url + "/state").get("reason")))

            # the gateway killed
            k = self._next_cycle_time(client)
            ctl.run_cycle(CycleRequest(run_id=run_id, simulation_id="building", step=k))
            self._until(lambda: self._mode(vb) == "ems", 5 * self.step_wall_s + 2)
            self._random_phase(client)
            os.killpg(gw.popen.pid, signal.SIGKILL)
            killed = time.monotonic()
            took = self._until(lambda: self._mode(vb) == "local", 10 * self.step_wall_s + 5,
                               since=killed)
            gw.popen.wait(5)
            self.procs.remove(gw)
            gw_death.append(took)
            reasons["gateway"].append(str(_json_get(vb.url + "/state").get("reason")))
            t = time.monotonic()
            gw = self._gateway(name)
            client.close()
            client = GatewayClient(gw.url, token=self.token, timeout_s=10)
            port = TimedGateway(client)
            ctl.gateway = port
            self._wait_good(client, 30)
            gw_restart.append(time.monotonic() - t)
        out["controller_death_to_local_s"] = _s(ctl_death) | {
            "each": [round(x, 3) for x in ctl_death],
            "lease_remaining_at_kill_s": [round(x, 3) for x in lease_left],
            "after_lease_end_s": _s(ctl_after_lease) if ctl_after_lease else None,
            "plc_reason": sorted(set(reasons["controller"]))}
        out["gateway_death_to_local_s"] = _s(gw_death) | {
            "each": [round(x, 3) for x in gw_death],
            "plc_reason": sorted(set(reasons["gateway"]))}
        out["gateway_restart_to_all_good_s"] = _s(gw_restart)
        st = _json_get(vb.url + "/state")
        out["plc_steps"] = {"ems": st.get("steps_ems"), "local": st.get("steps_local")}
        client.close()
        for p in (gw, vb):
            p.stop()
            self.procs.remove(p)
        return out

    # --- helpers -------------------------------------------------------------------------------
    def _gateway(self, name: str) -> Proc:
        p_gw, = free_ports(1)
        return self._start(f"gateway-{name}", _uvicorn("services.gateway.app:create_app", p_gw),
                           self.gw_env, f"http://127.0.0.1:{p_gw}", "/health", 90)

    def _status(self, gw: Proc) -> dict[str, Any]:
        import httpx

        r = httpx.get(gw.url + "/gateway/status", timeout=5.0,
                      headers={"Authorization": f"Bearer {self.token}"})
        r.raise_for_status()
        return dict(r.json())

    def _recorded(self, run_id: str) -> int:
        """Steps a run has recorded (0 before it exists)."""
        try:
            st = self.store.run_status(run_id)
        except Exception:
            return 0
        return st.n_steps

    @staticmethod
    def _mode(vb: Proc) -> str | None:
        return _json_get(vb.url + "/state").get("mode")

    @staticmethod
    def _mapping_value(path: Path, key: str) -> float:
        import yaml

        return float(yaml.safe_load(path.read_text())[key])

    @staticmethod
    def _until(pred: Any, timeout_s: float, since: float | None = None) -> float:
        t0 = time.monotonic() if since is None else since
        while time.monotonic() - t0 < timeout_s:
            if pred():
                return time.monotonic() - t0
            time.sleep(POLL_S)
        raise TimeoutError(f"not within {timeout_s:.1f} s")

    def _wait_good(self, client: GatewayClient, timeout_s: float) -> None:
        self._until(lambda: not client.measurements("building").not_good(), timeout_s)

    def _next_cycle_time(self, client: GatewayClient) -> int:
        """Sleep until OFFSET_FRACTION of a step after the next boundary; that step."""
        info = client.get_simulation("building")
        nxt = info.next_step_utc
        clock = _clock_of(self.gw_env)
        when = clock.to_wall(nxt + timedelta(seconds=OFFSET_FRACTION * self.building.ocp.ts_s))
        time.sleep(max((when - datetime.now(UTC)).total_seconds(), 0.0))
        return info.step + 1

    def _random_phase(self, client: GatewayClient) -> None:
        """Sleep to a seeded random phase of the current or the next step."""
        info = client.get_simulation("building")
        clock = _clock_of(self.gw_env)
        frac = self.rng.random()
        when = clock.to_wall(info.next_step_utc + timedelta(seconds=frac * self.building.ocp.ts_s))
        time.sleep(max((when - datetime.now(UTC)).total_seconds(), 0.0))


def _clock_of(env: dict[str, str]) -> Any:
    """The site clock of a process given these EMS_CLOCK_* variables."""
    from shared.clock import ClockSettings

    keys = {k[4:].lower(): v for k, v in env.items() if k.startswith("EMS_CLOCK_")}
    return ClockSettings.model_validate(keys).clock()


def main(args: argparse.Namespace) -> dict[str, Any]:
    t0 = time.monotonic()
    bench = Bench(args)
    b = bench.building
    result: dict[str, Any] = {"config": {
        "speed": args.speed, "step_wall_s": bench.step_wall_s, "cycles": args.cycles,
        "reps": args.reps, "engine": args.engine, "dataset": args.dataset,
        "start_day": args.start, "horizon_steps": args.horizon or b.ocp.horizon_steps,
        "recorder": ("the datastore as a process (SQLite), over HTTP" if args.recorder == "datastore"
                     else "the in-memory FakeRecorder (services/controller/fakes.py)"),
        "estimator": "none, model_name None: eps_tilde = 0 (no estimator request in the cycle)",
        "gateway_client": "shared.clients.gateway.GatewayClient over HTTP to the gateway process",
        "cycle_offset_in_step": OFFSET_FRACTION, "kill": "SIGKILL of the process group",
        "kill_phase": f"seeded random phase of a step (seed {args.seed})",
        "local_detected_by": f"virtual building GET /state mode == local, polled every {POLL_S} s",
        "processes": "datastore, virtual building, gateway (and the controller for its death "
                     "test) as processes; the benchmarked controller cycle in this process",
        "started_utc": datetime.now(UTC).isoformat(timespec="seconds")}}
    try:
        for protocol in args.protocols:
            result[protocol] = bench.protocol(protocol)
    finally:
        bench.close()
    result["config"]["wall_s"] = round(time.monotonic() - t0, 1)
    result["config"]["logs"] = str(bench.work)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=30, help="timed cycles per protocol")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of each death test")
    ap.add_argument("--speed", type=float, default=1800.0,
                    help="simulated seconds per wall-clock second (1800: a step per second)")
    ap.add_argument("--engine", choices=("fmu", "fake"), default="fmu",
                    help="the virtual building's plant: the twin FMU or the fake twin")
    ap.add_argument("--recorder", choices=("datastore", "fake"), default="datastore")
    ap.add_argument("--horizon", type=int, default=0, help="OCP horizon (0: the building's)")
    ap.add_argument("--dataset", default="synthetic-seed42")
    ap.add_argument("--start", default="2023-01-16", help="first simulated day (local)")
    ap.add_argument("--data-dir", default=None, help="data directory (default EMS_DATA_DIR)")
    ap.add_argument("--seed", type=int, default=7, help="seed of the kill phases")
    ap.add_argument("--protocols", nargs="+", choices=tuple(PROTOCOLS),
                    default=list(PROTOCOLS))
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    res = main(ap.parse_args())
    text = json.dumps(res, indent=2)
    print(text)
    if res and (out := ap.parse_args().out) is not None:
        out.write_text(text + "\n")
