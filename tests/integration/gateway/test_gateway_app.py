"""The gateway app's HTTP API (TestClient) over the in-memory driver: the building gateway
API on the site clock, writes, status, audit; the security refusals."""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from gw_helpers import TOKEN, fast_mapping  # type: ignore[import-not-found]

from services.gateway.app import GatewayPorts, create_app
from services.gateway.drivers.fake import FakeDriver, FakeField
from services.gateway.security import GatewaySecurityError
from services.gateway.settings import GatewaySettings
from shared.clock import SiteClock
from shared.fieldmap.mapping import GatewayMapping, Protocol
from shared.forecast.persistence import PersistenceForecast
from shared.schemas.gateway import Measurement, Quality, Simulation

DEV = "plant_modbus"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SIM_EPOCH = dt.datetime(2023, 3, 1, tzinfo=dt.UTC)
WAIT_S = 30.0   # generous bound on a wait for a condition (returns as soon as it holds)


def _until(pred: Any, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


class CountingDriver(FakeDriver):
    """The in-memory device whose PLC counts its alive counter on every read."""

    async def read_many(self, points):
        self.field.values["alive_counter"] = self.field.values.get("alive_counter", 0.0) + 1
        return await super().read_many(points)


def _field(m: GatewayMapping) -> FakeField:
    f = FakeField()
    for p in m.points:
        f.values[p.id] = 0.0
    for i, z in enumerate(["office_north", "office_south", "hall_a", "hall_b", "workshop",
                           "emissions_lab", "canteen", "server_1", "server_2"]):
        f.values[f"theta_degc[{z}]"] = m.point(f"theta_degc[{z}]").to_raw(20.0 + i / 10)
    f.values["e_bat_kwh"] = m.point("e_bat_kwh").to_raw(49.0)
    f.values["theta_air_degc"] = m.point("theta_air_degc").to_raw(4.5)
    f.values["p_dem_kw"] = -250.0
    f.values["p_pv_kw"] = 12.5
    f.values["p_server_kw[server_1]"] = -30.0
    f.values["p_server_kw[server_2]"] = -22.0
    return f


def _settings(**kw: Any) -> GatewaySettings:
    base: dict[str, Any] = dict(api_token=TOKEN, gateway_audit_to_datastore=False,
                                gateway_max_advance_wait_s=5.0, gateway_tick_s=0.02)
    base.update(kw)
    return GatewaySettings(**base)


@pytest.fixture
def gateway() -> Iterator[tuple[TestClient, FakeField, GatewayMapping, SiteClock]]:
    m = fast_mapping(Protocol.modbus_tcp, control_cycle_s=1.0)
    f = _field(m)
    clock = SiteClock.accelerated(1800.0, SIM_EPOCH + dt.timedelta(seconds=900))
    app = _app(_settings(gateway_start_utc=SIM_EPOCH), mapping=m, clock=clock,
               drivers={DEV: CountingDriver(m.device(DEV), f)},
               forecast=PersistenceForecast(_building()))
    with TestClient(app) as tc:
        def all_good() -> bool:
            q = tc.get("/simulations/building/measurements", headers=AUTH).json()["quality"]
            return all(v["quality"] == "good" for v in q.values())

        assert _until(all_good)                 # the first good reads
        yield tc, f, m, clock


def _building():
    from shared.building import load_building

    return load_building()


def _inputs(step: int, **kw: Any) -> dict[str, Any]:
    body = dict(step=step, q_heat_kw=[10.0] * 7, q_cool_kw=[0.0] * 7 + [-20.0, -15.0],
                p_bat_kw=-12.0, p_chp_kw=50.0)
    body.update(kw)
    return body


def test_reads_need_the_token_health_does_not(gateway) -> None:
    tc, *_ = gateway
    r = tc.get("/simulations")
    assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
    assert "reads included" in r.json()["detail"]
    assert tc.get("/simulations", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert tc.get("/health").status_code == 200
    assert tc.put("/simulations/building/inputs", json=_inputs(0)).status_code == 401


def test_one_building_on_the_site_clock(gateway) -> None:
    tc, _, _, clock = gateway
    sims = tc.get("/simulations", headers=AUTH).json()
    assert len(sims) == 1
    sim = Simulation.model_validate(sims[0])
    assert sim.id == "building" and sim.engine == "gateway" and sim.clock.value == "real_time"
    assert sim.speed == 1800.0 and sim.start_utc == SIM_EPOCH
    expected = int((clock.now() - SIM_EPOCH).total_seconds() // 1800)
    assert sim.step in (expected, expected - 1)
    assert sim.time_utc == SIM_EPOCH + dt.timedelta(seconds=1800 * sim.step)
    assert sim.next_step_utc == sim.time_utc + dt.timedelta(seconds=1800)
    r = tc.get("/simulations/sim-1", headers=AUTH)
    assert r.status_code == 404 and "serves one building" in r.json()["detail"]
    r = tc.post("/simulations", json={}, headers=AUTH)
    assert r.status_code == 409 and "simulation's business" in r.json()["detail"]
    assert tc.get("/simulations/building/state", headers=AUTH).status_code == 409
    pts = tc.get("/points", headers=AUTH).json()
    assert pts["zones"][0] == "office_north" and pts["ts_s"] == 1800


def test_measurement_is_scaled_with_quality_per_point(gateway) -> None:
    tc, f, m, _ = gateway
    meas = Measurement.model_validate(tc.get("/simulations/building/measurements",
                                             headers=AUTH).json())
    assert meas.theta_degc == pytest.approx([20.0 + i / 10 for i in range(9)])
    assert meas.e_bat_kwh == pytest.approx(49.0) and meas.theta_air_degc == pytest.approx(4.5)
    assert meas.p_dem_kw == -250.0 and meas.p_server_kw == [-30.0, -22.0]
    assert meas.delivered is not None and meas.delivered.p_grid_kw == 0.0
    assert set(meas.quality) == {p.id for p in m.points if p.kind.value == "measurement"}
    assert meas.not_good() == {}
    f.values["theta_degc[hall_a]"] = 9999            # 99.99 °C from the field

    def measured() -> Measurement:
        return Measurement.model_validate(tc.get("/simulations/building/measurements",
                                                 headers=AUTH).json())

    assert _until(lambda: measured().not_good() != {})   # the next scan reads it
    meas = measured()
    assert meas.not_good() == {"theta_degc[hall_a]": Quality.out_of_range}
    assert meas.theta_degc[2] == pytest.approx(20.2)  # the last good value
    assert "outside the valid range" in meas.quality["theta_degc[hall_a]"].detail


def test_inputs_are_validated_written_and_audited(gateway) -> None:
    tc, f, _, _ = gateway
    k = tc.get("/simulations/building", headers=AUTH).json()["step"]
    before = list(f.writes)
    bad = tc.put("/simulations/building/inputs", json=_inputs(k, p_bat_kw=80.0), headers=AUTH)
    assert bad.status_code == 422 and bad.json()["point"] == "p_bat_kw"
    assert tc.put("/simulations/building/inputs", json=_inputs(k, q_heat_kw=[1.0] * 6),
                  headers=AUTH).status_code == 422
    assert [w for w in f.writes if w[0] != "heartbeat"] == \
        [w for w in before if w[0] != "heartbeat"]      # nothing written
    r = tc.put("/simulations/building/inputs", json=_inputs(k + 5), headers=AUTH)
    assert r.status_code == 409 and r.json()["expected_step"] in (k, k + 1)
    r = tc.put("/simulations/building/inputs", json=_inputs(k), headers=AUTH)
    if r.status_code == 409:                          # the step turned meanwhile
        k = r.json()["expected_step"]
        r = tc.put("/simulations/building/inputs", json=_inputs(k), headers=AUTH)
    assert r.status_code == 200 and r.json()["inputs_set"]
    assert f.values["p_bat_kw"] == -120.0             # int16 × 0.1 kW
    assert f.values["q_cool_kw[server_1]"] == 200.0   # uint16 × −0.1 kW
    assert f.values["enable"] == 1.0
    # the boiler: max(Σ Q_heat − P_chp / c_cur, 0) = 70 − 50/0.677
    assert f.values["q_rad_kw"] == pytest.approx(max(70 - 50 / 0.677, 0.0))
    again = tc.put("/simulations/building/inputs", json=_inputs(k), headers=AUTH)
    assert again.status_code in (200, 409)            # 409 only if the step turned
    status = tc.get("/gateway/status", headers=AUTH).json()
    assert status["confirmed_writes"] >= 19 and status["failed_writes"] == 0
    sp = {s["id"]: s for s in status["setpoints"]}
    assert sp["p_bat_kw"]["written"] == -12.0 and sp["p_bat_kw"]["confirmed"]
    audit = tc.get("/gateway/audit?limit=1000", headers=AUTH).json()
    assert audit[0]["action"] == "enable"
    writes = [a for a in audit if a["action"] == "write" and a["reason"] == f"step {k}"]
    assert len(writes) == 19 and all(a["confirmed"] for a in writes)


def test_lease_runs_out_and_the_fallback_runs(gateway) -> None:
    tc, f, _, _ = gateway       # control cycle 1 s: leases of 1.5 s
    k = tc.get("/simulations/building", headers=AUTH).json()["step"]
    before_write = time.monotonic()
    r = tc.put("/simulations/building/inputs", json=_inputs(k), headers=AUTH)
    if r.status_code == 409:
        before_write = time.monotonic()
        r = tc.put("/simulations/building/inputs", json=_inputs(r.json()["expected_step"]),
                   headers=AUTH)
    assert f.values["enable"] == 1.0 and f.values["p_bat_kw"] == -120.0
    # no further write: the fallback runs when the lease ends, not before
    assert _until(lambda: f.values["enable"] == 0.0 and f.values["p_bat_kw"] == 0.0)
    assert time.monotonic() - before_write >= 1.5
    actions = [a["action"] for a in tc.get("/gateway/audit?limit=1000", headers=AUTH).json()]
    assert "fallback_clear_enable" in actions and actions.count("fallback_safe_value") == 2
    st = tc.get("/gateway/status", headers=AUTH).json()
    assert st["fallbacks"] == 19 and st["enabled"] == {"enable": False}


def test_advance_waits_for_the_next_step(gateway) -> None:
    tc, _, _, clock = gateway
    k = tc.get("/simulations/building", headers=AUTH).json()["step"]
    r = tc.post("/simulations/building/advance", json={"expected_step": k}, headers=AUTH)
    # it answered once step k + 1 had begun on the site clock (how soon after is the
    # machine's business: a bar on it would measure the machine)
    boundary = SIM_EPOCH + dt.timedelta(seconds=1800 * (k + 1))
    assert r.status_code == 200 and r.json()["step"] >= k + 1
    assert clock.now() >= boundary
    assert dt.datetime.fromisoformat(r.json()["time_utc"]) >= boundary
    r = tc.post("/simulations/building/advance", json={"expected_step": k}, headers=AUTH)
    assert r.status_code == 200 and r.json()["step"] >= k + 1       # past: at once
    r = tc.post("/simulations/building/advance", json={"expected_step": k + 10}, headers=AUTH)
    assert r.status_code == 409


def test_advance_too_far_away_says_when_to_retry() -> None:
    m = fast_mapping(Protocol.modbus_tcp)
    clock = SiteClock()                               # real time: 30-min steps
    app = _app(_settings(gateway_max_advance_wait_s=0.0), mapping=m, clock=clock,
               drivers={DEV: CountingDriver(m.device(DEV), _field(m))},
               forecast=PersistenceForecast(_building()))
    with TestClient(app) as tc:
        k = tc.get("/simulations/building", headers=AUTH).json()["step"]
        r = tc.post("/simulations/building/advance", json={"expected_step": k}, headers=AUTH)
        assert r.status_code == 409 and 0 < r.json()["retry_after_s"] <= 1800


def test_observation_and_forecast_from_the_provider(gateway) -> None:
    tc, *_ = gateway
    obs = tc.get("/simulations/building/observation?horizon=4", headers=AUTH)
    assert obs.status_code == 200
    o = obs.json()
    assert o["forecast"]["start_step"] == o["measurement"]["step"]
    assert o["forecast"]["p_dem_kw"] == [-250.0] * 4  # persistence of what was measured
    assert tc.get("/simulations/building/forecast?horizon=0", headers=AUTH).status_code == 422


def test_status_and_values(gateway) -> None:
    tc, _, m, _ = gateway
    st = tc.get("/gateway/status", headers=AUTH).json()
    assert st["devices"][0]["id"] == DEV and st["devices"][0]["connected"]
    assert st["heartbeats"] >= 1
    vals = tc.get("/gateway/values", headers=AUTH).json()
    assert [v["id"] for v in vals] == [p.id for p in m.points]
    assert tc.get("/ready", headers=AUTH).json()["ready"] is True   # /ready is a read (issue 28)
    assert "/gateway/status" in tc.get("/openapi.json", headers=AUTH).json()["paths"]


# --- security ------------------------------------------------------------------------------
def test_a_writing_gateway_needs_a_token() -> None:
    m = fast_mapping(Protocol.modbus_tcp)
    with pytest.raises(GatewaySecurityError, match="refuses to start without an API token"):
        _app(_settings(api_token=None), mapping=m)
    with pytest.raises(GatewaySecurityError, match="needs at least 16"):
        _app(_settings(api_token="short"), mapping=m)
    _app(_settings(api_token=None, gateway_read_only=True), mapping=m)   # reads only


def test_the_token_from_a_token_file(tmp_path: Path) -> None:
    """EMS_API_TOKEN_FILE (a plain-text secret here) is the gateway's token for reads and
    writes, and for the start-up check; a rotation in the file reaches the reads too."""
    m = fast_mapping(Protocol.modbus_tcp)
    token_file = tmp_path / "token"
    token_file.write_text("short\n")
    with pytest.raises(GatewaySecurityError, match="has 5 characters"):
        _app(_settings(api_token=None, api_token_file=token_file), mapping=m)
    with pytest.raises(GatewaySecurityError, match="no token file"):
        _app(_settings(api_token=None, api_token_file=tmp_path / "none"), mapping=m)
    token_file.write_text(TOKEN + "\n")
    app = _app(_settings(api_token=None, api_token_file=token_file), mapping=m,
               drivers={DEV: CountingDriver(m.device(DEV), _field(m))})
    with TestClient(app) as tc:
        assert tc.get("/gateway/status", headers=AUTH).status_code == 200
        assert tc.get("/gateway/status").status_code == 401
        other = "r" * 40
        fresh = tmp_path / "token.new"
        fresh.write_text(other + "\n")
        fresh.replace(token_file)         # as a secret is updated: a new file moved in place
        assert tc.get("/gateway/status", headers=AUTH).status_code == 401
        assert tc.get("/gateway/status",
                      headers={"Authorization": f"Bearer {other}"}).status_code == 200


def test_a_non_loopback_bind_needs_tls(tmp_path: Path) -> None:
    m = fast_mapping(Protocol.modbus_tcp)
    with pytest.raises(GatewaySecurityError, match=r"refuses to bind 0\.0\.0\.0 .* without TLS"):
        _app(_settings(gateway_host="0.0.0.0"), mapping=m)
    _app(_settings(gateway_host="::1"), mapping=m)                     # loopback
    with pytest.raises(GatewaySecurityError, match="needs both"):
        _app(_settings(gateway_tls_cert_file=tmp_path / "c.pem"), mapping=m)
    with pytest.raises(GatewaySecurityError, match="no such file"):
        _app(_settings(gateway_host="10.1.2.3", gateway_tls_cert_file=tmp_path / "c.pem",
                       gateway_tls_key_file=tmp_path / "k.pem"), mapping=m)
    cert, key = _self_signed(tmp_path)
    (tmp_path / "bad.pem").write_text("not a key")
    with pytest.raises(GatewaySecurityError, match="do not load"):
        _app(_settings(gateway_host="10.1.2.3", gateway_tls_cert_file=cert,
                       gateway_tls_key_file=tmp_path / "bad.pem"), mapping=m)
    _app(_settings(gateway_host="10.1.2.3", gateway_tls_cert_file=cert,
                   gateway_tls_key_file=key), mapping=m)


def test_a_missing_mapping_file_is_named(tmp_path: Path) -> None:
    from shared.fieldmap.mapping import MappingError

    with pytest.raises(MappingError, match="EMS_GATEWAY_MAPPING_FILE is not set"):
        create_app(_settings())
    bad = tmp_path / "site.yaml"
    bad.write_text("devices: []\npoints: []\n")
    with pytest.raises(MappingError, match=r"site\.yaml"):
        create_app(_settings(gateway_mapping_file=bad))


def _self_signed(tmp_path: Path) -> tuple[Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "gateway.test")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(1)
            .not_valid_before(now).not_valid_after(now + dt.timedelta(days=1))
            .sign(key, hashes.SHA256()))
    c, k = tmp_path / "cert.pem", tmp_path / "key.pem"
    c.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    k.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()))
    return c, k


def test_a_start_in_the_future_counts_negative_steps() -> None:
    m = fast_mapping(Protocol.modbus_tcp)
    clock = SiteClock.accelerated(1800.0, SIM_EPOCH - dt.timedelta(seconds=3 * 1800 + 900))
    app = _app(_settings(gateway_start_utc=SIM_EPOCH), mapping=m, clock=clock,
               drivers={DEV: CountingDriver(m.device(DEV), _field(m))},
               forecast=PersistenceForecast(_building()))
    with TestClient(app) as tc:
        sim = tc.get("/simulations/building", headers=AUTH).json()
        assert sim["step"] in (-4, -3, -2)           # 3.5 steps before step 0, one per second
        assert sim["time_utc"] == (SIM_EPOCH + dt.timedelta(seconds=1800 * sim["step"])) \
            .isoformat().replace("+00:00", "Z")
    far = _app(_settings(gateway_start_utc=dt.datetime(2999, 1, 1, tzinfo=dt.UTC)),
               mapping=m, clock=clock,
               drivers={DEV: CountingDriver(m.device(DEV), _field(m))},
               forecast=PersistenceForecast(_building()))
    with pytest.raises(Exception, match="99 999 steps in the future"), TestClient(far):
        pass


def _app(settings: GatewaySettings, **ports: Any) -> FastAPI:
    """The gateway app with some of its ports replaced (mapping, clock, drivers, …)."""
    return create_app(settings, ports=GatewayPorts.from_settings(settings, **ports))


def test_points_never_read_are_null_not_zero() -> None:
    """Issue 29, defect 6: a point never read is null (not 0.0) in /measurements and
    /gateway/values; the heartbeat, written not read, is good with the counter it wrote."""
    m = fast_mapping(Protocol.modbus_tcp, control_cycle_s=1.0)
    f = _field(m)
    f.refused.add("p_pv_kw")                           # a bad address: never read
    f.refused.add("delivered.p_grid_kw")
    clock = SiteClock.accelerated(1800.0, SIM_EPOCH + dt.timedelta(seconds=900))
    app = _app(_settings(gateway_start_utc=SIM_EPOCH), mapping=m, clock=clock,
               drivers={DEV: CountingDriver(m.device(DEV), f)},
               forecast=PersistenceForecast(_building()))
    with TestClient(app) as tc:
        def measured() -> dict[str, Any]:
            return tc.get("/simulations/building/measurements", headers=AUTH).json()

        assert _until(lambda: measured()["quality"]["p_dem_kw"]["quality"] == "good")
        raw = measured()
        assert raw["p_pv_kw"] is None and raw["p_dem_kw"] == -250.0
        assert raw["delivered"]["p_grid_kw"] is None
        assert raw["quality"]["p_pv_kw"]["quality"] == "comm_fail"
        meas = Measurement.model_validate(raw)     # the schema the clients parse
        assert set(meas.not_good()) == {"p_pv_kw", "delivered.p_grid_kw"}

        def heartbeat() -> dict[str, Any]:
            vals = tc.get("/gateway/values", headers=AUTH).json()
            return next(v for v in vals if v["id"] == "heartbeat")

        assert _until(lambda: heartbeat()["quality"]["quality"] == "good")
        assert heartbeat()["value"] >= 1.0
        vals = {v["id"]: v for v in tc.get("/gateway/values", headers=AUTH).json()}
        assert vals["p_pv_kw"]["value"] is None


def test_a_device_never_reached_answers_nulls() -> None:
    m = fast_mapping(Protocol.modbus_tcp, control_cycle_s=1.0)
    f = _field(m)
    f.down = True
    clock = SiteClock.accelerated(1800.0, SIM_EPOCH + dt.timedelta(seconds=900))
    app = _app(_settings(gateway_start_utc=SIM_EPOCH), mapping=m, clock=clock,
               drivers={DEV: CountingDriver(m.device(DEV), f)},
               forecast=PersistenceForecast(_building()))
    with TestClient(app) as tc:
        r = tc.get("/simulations/building/measurements", headers=AUTH)
        assert r.status_code == 200
        meas = Measurement.model_validate(r.json())
        assert meas.theta_degc == [None] * 9 and meas.p_pv_kw is None
        assert {q.quality for q in meas.quality.values()} <= {Quality.stale, Quality.comm_fail}
