"""``ems serve gateway`` as a process on a free port, in front of a Modbus TCP and an OPC UA
point server: the typed GatewayClient reads, writes, waits; stopping the gateway runs the
fallbacks (the enable point is cleared) and its audit reaches the datastore."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from gw_helpers import TOKEN, LoopThread, fast_mapping  # type: ignore[import-not-found]

from services.orchestrator.stack.processes import free_ports
from services.twin.field.fieldservers import field_server
from shared.clients.datastore import DatastoreClient
from shared.clients.gateway import BUILDING_SIMULATION_ID as SIM
from shared.clients.gateway import GatewayClient
from shared.errors import EmsError
from shared.fieldmap.mapping import PointKind, Protocol
from shared.schemas.gateway import Inputs, Quality

pytestmark = pytest.mark.slow

SIM_EPOCH = dt.datetime(2023, 3, 1, tzinfo=dt.UTC)


@pytest.fixture(scope="module")
def loop() -> Iterator[LoopThread]:
    lt = LoopThread()
    yield lt
    lt.close()


def _serve(mapping_file: Path, port: int, data_dir: Path, datastore_url: str | None,
           log: Path) -> subprocess.Popen[bytes]:
    wall = dt.datetime.now(dt.UTC)
    env = {**os.environ, "EMS_API_TOKEN": TOKEN, "EMS_GATEWAY_MAPPING_FILE": str(mapping_file),
           "EMS_GATEWAY_START_UTC": SIM_EPOCH.isoformat(), "EMS_DATA_DIR": str(data_dir),
           "EMS_FORECAST_SOURCE": "persistence", "EMS_GATEWAY_MAX_ADVANCE_WAIT_S": "5",
           # one 30-min step per wall second, starting 15 simulated minutes into step 0
           "EMS_CLOCK_SPEED": "1800", "EMS_CLOCK_WALL_EPOCH_UTC": wall.isoformat(),
           "EMS_CLOCK_SIM_EPOCH_UTC": (SIM_EPOCH + dt.timedelta(minutes=15)).isoformat(),
           "EMS_GATEWAY_AUDIT_TO_DATASTORE": "true" if datastore_url else "false",
           "EMS_DATASTORE_URL": datastore_url or "http://127.0.0.1:1"}
    return subprocess.Popen([sys.executable, "-m", "services.cli", "serve", "gateway",
                             "--port", str(port), "--log-level", "warning"],
                            env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)


START_S = 120.0   # a gateway or datastore process up and reading good on a busy machine


def _wait_ready(client: GatewayClient, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the gateway exited: {log.read_text()}")
        try:
            m = client.measurements(SIM)
            if not m.not_good():
                return
        except EmsError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"the gateway never read all points good: {log.read_text()}")


@pytest.mark.parametrize("protocol", [Protocol.modbus_tcp, Protocol.opcua, Protocol.bacnet_ip])
def test_served_gateway_end_to_end(loop: LoopThread, tmp_path: Path, protocol: Protocol) -> None:
    # the alive counter's staleness generous: a busy machine can hold a process for a second;
    # BACnet's reads cost tens of ms of CPU here: polled every 0.1 s
    m = fast_mapping(protocol, alive_stale_s=5.0,
                     scan_s=0.1 if protocol is Protocol.bacnet_ip else 0.05)
    mapping_file = tmp_path / "site.yaml"
    mapping_file.write_text(yaml.safe_dump(m.model_dump(mode="json", by_alias=True,
                                                        exclude_none=True), sort_keys=False))
    server = field_server(m, m.devices[0].id, alive_period_s=0.05)
    for p in m.points:
        if p.kind.value == "measurement":
            lo, hi = p.valid_range or (0.0, 1.0)
            loop.run(server.set(p.id, round(lo + 0.25 * (hi - lo), 1)))
    loop.run(server.start())
    port = free_ports(1)[0]
    log = tmp_path / "gateway.log"
    proc = _serve(mapping_file, port, tmp_path, None, log)
    client = GatewayClient(f"http://127.0.0.1:{port}", token=TOKEN, timeout_s=10)
    try:
        _wait_ready(client, proc, log)
        anonymous = GatewayClient(f"http://127.0.0.1:{port}", timeout_s=5)
        with pytest.raises(EmsError) as err:
            anonymous.list_simulations()
        assert err.value.code.value == "unauthorized"
        sim = client.get_simulation(SIM)
        assert sim.clock.value == "real_time" and sim.speed == 1800.0
        meas = client.measurements(SIM)
        deadline = time.monotonic() + START_S
        while not all(q.quality is Quality.good for q in meas.quality.values()):
            assert time.monotonic() < deadline, meas.not_good()
            time.sleep(0.1)
            meas = client.measurements(SIM)
        assert meas.e_bat_kwh == pytest.approx(round(0.25 * 98, 1), abs=0.01)
        for _ in range(3):                    # the step may turn between two calls
            k = client.get_simulation(SIM).step
            try:
                client.put_inputs(SIM, Inputs(step=k, q_heat_kw=[20.0] * 7,
                                              q_cool_kw=[0.0] * 7 + [-30.0, -20.0],
                                              p_bat_kw=10.0, p_chp_kw=100.0))
                break
            except EmsError as exc:
                assert exc.code.value == "conflict"
        assert server.get("enable") == 1.0
        assert server.get("p_chp_kw") == pytest.approx(100.0)
        assert server.get("q_cool_kw[server_1]") == pytest.approx(-30.0)
        k = client.get_simulation(SIM).step
        after = client.advance(SIM, k)
        assert after.step >= k + 1        # k + 1 unless the machine held us for a step
        obs = client.observation(SIM, horizon=3)
        assert obs.forecast.start_step == obs.measurement.step
        assert obs.forecast.p_dem_kw == [pytest.approx(meas.p_dem_kw)] * 3
    finally:
        proc.send_signal(signal.SIGTERM)      # a graceful stop: the fallbacks run
        rc = proc.wait(20)
        client.close()
    assert rc in (0, -signal.SIGTERM), log.read_text()   # uvicorn re-raises the signal
    if protocol is Protocol.bacnet_ip:   # release: every set-point relinquished at 8, so the
        # device's own values (its relinquish defaults, 0 here) are in force again
        assert all(server.priority_array(p.id)[7] is None for p in m.of_kind(PointKind.setpoint))
    else:
        assert server.get("enable") == 0.0    # clear_enable: the site's local control
    assert server.get("p_bat_kw") == 0.0 and server.get("p_chp_kw") == 0.0   # safe values
    loop.run(server.stop())


def test_served_gateway_audit_reaches_the_datastore(loop: LoopThread, tmp_path: Path) -> None:
    """The datastore as a uvicorn process too: the audit trail of a write and of the
    fallbacks at shutdown is stored there."""
    m = fast_mapping(Protocol.modbus_tcp, alive_stale_s=1.0)
    mapping_file = tmp_path / "site.yaml"
    mapping_file.write_text(yaml.safe_dump(m.model_dump(mode="json", by_alias=True,
                                                        exclude_none=True), sort_keys=False))
    server = field_server(m, m.devices[0].id, alive_period_s=0.05)
    for p in m.points:
        if p.kind.value == "measurement":
            lo, hi = p.valid_range or (0.0, 1.0)
            loop.run(server.set(p.id, round(lo + 0.25 * (hi - lo), 1)))
    loop.run(server.start())
    ds_port, gw_port = free_ports(2)
    ds_log = tmp_path / "datastore.log"
    ds_env = {**os.environ, "EMS_API_TOKEN": TOKEN, "EMS_DATA_DIR": str(tmp_path)}
    ds = subprocess.Popen([sys.executable, "-m", "services.cli", "serve", "datastore", "--port",
                           str(ds_port), "--log-level", "warning"], env=ds_env,
                          stdout=ds_log.open("wb"), stderr=subprocess.STDOUT)
    ds_client = DatastoreClient(f"http://127.0.0.1:{ds_port}", token=TOKEN, timeout_s=5)
    log = tmp_path / "gateway.log"
    gw = None
    try:
        deadline = time.monotonic() + START_S
        while not ds_client.is_ready():
            assert time.monotonic() < deadline and ds.poll() is None, ds_log.read_text()
            time.sleep(0.1)
        gw = _serve(mapping_file, gw_port, tmp_path, f"http://127.0.0.1:{ds_port}", log)
        client = GatewayClient(f"http://127.0.0.1:{gw_port}", token=TOKEN, timeout_s=10)
        _wait_ready(client, gw, log)
        for _ in range(3):
            k = client.get_simulation(SIM).step
            try:
                client.put_inputs(SIM, Inputs(step=k, q_heat_kw=[20.0] * 7,
                                              q_cool_kw=[0.0] * 9, p_bat_kw=10.0,
                                              p_chp_kw=100.0))
                break
            except EmsError as exc:
                assert exc.code.value == "conflict"
        client.close()
        gw.send_signal(signal.SIGTERM)
        assert gw.wait(20) in (0, -signal.SIGTERM), log.read_text()
        gw = None
        records = ds_client.read_audit(gateway="offenbach-industrial")
        actions = [r.action for r in records]
        assert actions[0] == "enable" and actions.count("write") >= 19
        done = [r for r in records if r.action.startswith("fallback_") and r.confirmed]
        assert sorted(r.point for r in done) == ["enable", "p_bat_kw", "p_chp_kw"]
        chp = [r for r in records if r.point == "p_chp_kw" and r.action == "write"]
        assert chp[0].written == 100.0 and chp[0].confirmed
    finally:
        if gw is not None:
            gw.kill()
            gw.wait(10)
        ds.send_signal(signal.SIGTERM)
        ds.wait(20)
        ds_client.close()
        loop.run(server.stop())

