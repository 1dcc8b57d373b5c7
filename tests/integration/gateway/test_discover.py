"""``ems gateway discover`` and ``ems gateway commission`` against the virtual building
(issue 29 items 3 and 4), over each protocol: the building's field server runs in the test and
serves the shipped example mapping, which is the reference a discovery must reproduce.

BACnet/IP and OPC UA name their objects and variables, so the draft maps every point as the
served mapping does (ids, kinds, objects/nodes, types, units and scales); Modbus has no names,
so the draft maps nothing, lists the registers that answer (exactly those the served mapping
uses) and ``check`` calls it a draft. ``commission`` passes on the served mapping (and on the
drafts that are complete), fails naming the point on a wrong address or an implausible value,
and ``--write-test`` leaves every set-point as it found it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner
from vbuilding_fixture import (  # type: ignore[import-not-found]
    ServedBuilding,
    served_building,
    write_mapping_file,
)

from services.cli import make_app
from shared.building import load_building
from shared.fieldmap.mapping import (
    GatewayMapping,
    ModbusAddress,
    PointKind,
    Protocol,
    register_count,
)

pytestmark = pytest.mark.slow
ENV = {"EMS_DATASTORE_URL": None, "COLUMNS": "200"}


def ems(*args: str) -> Any:
    return CliRunner().invoke(make_app(), list(args), env=ENV)


@pytest.fixture(scope="module", params=[Protocol.bacnet_ip, Protocol.opcua, Protocol.modbus_tcp],
                ids=["bacnet", "opcua", "modbus"])
def site(request: pytest.FixtureRequest) -> Iterator[ServedBuilding]:
    with served_building(load_building(), request.param) as served:
        yield served


@pytest.fixture
def served(site: ServedBuilding) -> GatewayMapping:
    """The mapping the virtual building serves: the reference."""
    return site.mapping


def _discover(mapping: GatewayMapping, out: Path) -> Any:
    dev = mapping.devices[0]
    if dev.protocol is Protocol.bacnet_ip:
        return ems("gateway", "discover", "bacnet", "--address", f"{dev.host}:{dev.port}",
                   "--who-is-time", "2", "--out", str(out))
    if dev.protocol is Protocol.opcua:
        return ems("gateway", "discover", "opcua", dev.url, "--out", str(out))
    return ems("gateway", "discover", "modbus", f"{dev.host}:{dev.port}", "--device-id",
               str(dev.unit_id), "--input", "0-99", "--holding", "0-99", "--coil", "0-15",
               "--out", str(out))


def _essentials(p: dict[str, Any]) -> dict[str, Any]:
    addr = dict(p["address"])
    addr.pop("property", None)      # BACnet's default, present-value
    return {"kind": p["kind"], "address": addr, "unit": p.get("unit", ""),
            "scale": p.get("scale", 1.0), "offset": p.get("offset", 0.0),
            "limits": p.get("limits"), "priority": p.get("priority")}


def _modbus_tables(mapping: GatewayMapping) -> dict[str, list[int]]:
    """Input registers 0–59 and holding registers 0–27 read with a plain pymodbus client."""
    from pymodbus.client import ModbusTcpClient

    dev = mapping.devices[0]
    c = ModbusTcpClient(dev.host, port=dev.port, timeout=2.0, retries=0)
    assert c.connect()
    try:
        return {"input": list(c.read_input_registers(0, count=60, device_id=dev.unit_id).registers),
                "holding": list(c.read_holding_registers(0, count=28,
                                                         device_id=dev.unit_id).registers)}
    finally:
        c.close()


def test_discover_drafts_the_served_mapping(served: GatewayMapping, tmp_path: Path) -> None:
    out = tmp_path / "draft.yaml"
    modbus = served.devices[0].protocol is Protocol.modbus_tcp
    before = _modbus_tables(served) if modbus else {}
    result = _discover(served, out)
    after = _modbus_tables(served) if modbus else {}
    assert result.exit_code == 0, result.output
    assert "discover:" in result.stderr          # progress on stderr, the draft in the file
    draft = yaml.safe_load(out.read_text())
    reference = served.model_dump(mode="json", by_alias=True, exclude_none=True)["points"]
    checked = ems("gateway", "check", str(out))
    if served.devices[0].protocol is Protocol.modbus_tcp:
        assert draft["points"] == []
        block = draft["draft"]
        needed = {p.id for p in served.points if p.kind in (PointKind.measurement,
                                                             PointKind.setpoint)}
        assert set(block["unmapped"]) == needed - {"q_rad_kw"} - {
            p for p in needed if p.startswith("delivered.")}
        answered: dict[str, set[int]] = {}
        for f in block["found"]:
            answered.setdefault(f["table"], set()).add(f["register"])
        used: dict[str, set[int]] = {}
        for p in served.points:
            a = p.address
            assert isinstance(a, ModbusAddress)
            used.setdefault(a.table.value, set()).update(range(a.reg, a.reg + register_count(a.type)))
        assert answered["input"] == used["input"]
        assert answered["holding"] == used["holding"]
        assert used["coil"] <= answered["coil"]
        # the raw values are the registers' (read independently just before and after; a
        # value may change in between, the alive counter always does)
        for f in block["found"]:
            if f["table"] in before and f["register"] > 0:
                r = f["register"]
                assert f["raw"] in (before[f["table"]][r], after[f["table"]][r]), f
        # a draft is named as one, in one line first, not a traceback
        assert checked.exit_code == 2
        first = checked.stderr.splitlines()[0]
        assert "draft" in first and "not yet complete" in first
        assert "Traceback" not in checked.output
        refused = ems("gateway", "commission", str(out))     # nor is a draft commissioned
        assert refused.exit_code == 2 and "not yet complete" in refused.stderr
        return
    assert "draft" not in draft                  # every needed point found by name
    mine = {p["id"]: _essentials(p) for p in draft["points"]}
    theirs = {p["id"]: _essentials(p) for p in reference}
    assert mine == theirs
    dev, ref = draft["devices"][0], served.devices[0]
    assert (dev["host"], dev["port"]) == (ref.host, ref.port)
    if ref.bacnet is not None:
        assert dev["bacnet"]["device_instance"] == ref.bacnet.device_instance
    else:
        assert dev["endpoint"] == ref.url
    assert checked.exit_code == 0, checked.output
    # the draft commissions as the served mapping does
    res = ems("gateway", "commission", str(out), "--json")
    assert res.exit_code == 0, res.output
    assert all(p["ok"] for p in json.loads(res.stdout)["points"])


def _commission(path: Path, *extra: str) -> tuple[Any, dict[str, Any]]:
    res = ems("gateway", "commission", str(path), "--json", *extra)
    return res, json.loads(res.stdout) if res.stdout.strip().startswith("{") else {}


def test_commission_passes_on_the_served_mapping(served: GatewayMapping, tmp_path: Path) -> None:
    path = write_mapping_file(served, tmp_path / "site.yaml")
    res, report = _commission(path)
    assert res.exit_code == 0, res.output
    assert len(report["points"]) == len(served.points)
    for p in report["points"]:
        assert p["reachable"] and p["quality"] == "good" and p["ok"], p
        assert p["raw"] is not None and p["value"] is not None
    theta = next(p for p in report["points"] if p["point"] == "theta_degc[hall_a]")
    assert theta["bounds"] == [-40.0, 70.0]      # the building's plausible section
    table = ems("gateway", "commission", str(path))
    assert table.exit_code == 0
    assert "theta_degc[hall_a]" in table.stdout and "good" in table.stdout


def _edited(mapping: GatewayMapping, path: Path, **changes: dict[str, Any]) -> Path:
    data = mapping.model_dump(mode="json", by_alias=True, exclude_none=True)
    for p in data["points"]:
        for key, value in changes.get(p["id"], {}).items():
            if value is None:
                p.pop(key, None)
            else:
                p[key] = value
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _wrong_address(mapping: GatewayMapping, pid: str) -> dict[str, Any]:
    a = mapping.point(pid).address.model_dump(mode="json", by_alias=True)
    if "node_id" in a:
        return a | {"node_id": "ns=2;s=no_such_node"}
    if "object_type" in a:
        return a | {"instance": 4000}
    return a | {"register": 900}


def test_commission_fails_on_a_wrong_address(served: GatewayMapping, tmp_path: Path) -> None:
    pid = "theta_degc[hall_a]"
    path = _edited(served, tmp_path / "wrong.yaml",
                   **{pid: {"address": _wrong_address(served, pid)}})
    res, report = _commission(path)
    assert res.exit_code == 1
    bad = [p for p in report["points"] if not p["ok"]]
    assert [p["point"] for p in bad] == [pid]
    assert bad[0]["quality"] == "refused"
    assert pid in res.stderr


def test_commission_fails_on_an_implausible_value(served: GatewayMapping, tmp_path: Path) -> None:
    # ×1000: a zone at ~20 000 °C; one with its valid range, one judged by the building's bounds
    path = _edited(served, tmp_path / "scale.yaml",
                   **{"theta_degc[hall_a]": {"scale": 1000 * served.point("theta_degc[hall_a]").scale},
                      "theta_degc[hall_b]": {"scale": 1000 * served.point("theta_degc[hall_b]").scale,
                                             "valid_range": None}})
    res, report = _commission(path)
    assert res.exit_code == 1
    bad = {p["point"]: p["quality"] for p in report["points"] if not p["ok"]}
    assert bad == {"theta_degc[hall_a]": "out_of_range", "theta_degc[hall_b]": "implausible"}
    assert "theta_degc[hall_a]" in res.stderr and "theta_degc[hall_b]" in res.stderr


def test_commission_finds_a_frozen_alive_counter(site: ServedBuilding, tmp_path: Path) -> None:
    path = write_mapping_file(site.mapping, tmp_path / "site.yaml")
    site.fault("freeze")
    try:
        res, report = _commission(path, "--point", "alive_counter", "--point", "p_pv_kw")
    finally:
        site.fault("none")
    assert res.exit_code == 1
    assert {p["point"]: p["quality"] for p in report["points"]} == {
        "alive_counter": "frozen", "p_pv_kw": "good"}
    assert "alive_counter" in res.stderr
    res, _ = _commission(path, "--point", "alive_counter")
    assert res.exit_code == 0, res.output


def test_write_test_changes_nothing(served: GatewayMapping, tmp_path: Path) -> None:
    path = write_mapping_file(served, tmp_path / "site.yaml")
    setpoints = [p.id for p in served.of_kind(PointKind.setpoint)]
    _, before = _commission(path)
    res, report = _commission(path, "--write-test", "--value", "p_chp_kw=40")
    assert res.exit_code == 0, res.output
    tested = {p["point"]: p["write"] for p in report["points"] if p["write"] is not None}
    assert set(tested) == set(setpoints)
    assert all(w["confirmed"] and w["restored"] is not False for w in tested.values()), tested
    assert tested["p_chp_kw"]["readback"] == pytest.approx(40.0, abs=0.11)
    assert tested["p_chp_kw"]["restored"] is True
    assert "not configured" in report["audit"]   # no datastore: said so
    _, after = _commission(path)
    values = {p["point"]: p["value"] for p in before["points"] if p["point"] in setpoints}
    assert {p["point"]: p["value"] for p in after["points"] if p["point"] in setpoints} == values
    # a test value outside the limits is refused before anything is written
    refused = ems("gateway", "commission", str(path), "--write-test", "--value", "p_chp_kw=1e6")
    assert refused.exit_code == 2 and "outside its limits" in refused.stderr


# --- refused input and a device that is not there: one line each ---------------------------------
def _closed_port() -> int:
    from services.orchestrator.stack.processes import free_ports

    return free_ports(1)[0]


@pytest.mark.parametrize("args", [
    ["discover", "modbus", "127.0.0.1:99999", "--input", "0-9"],
    ["discover", "modbus", "127.0.0.1:502", "--input", "9-1"],
    ["discover", "modbus", "127.0.0.1:502"],
    ["discover", "opcua", "http://127.0.0.1:4840/"],
    ["discover", "bacnet", "--address", "plant:47808"],
    ["discover", "bacnet", "--network", "10.0.0.300/24"],
    ["discover", "bacnet", "--address", "127.0.0.1:47808", "--timeout", "0"],
])
def test_bad_options_are_one_line_usage_errors(args: list[str]) -> None:
    res = ems("gateway", *args)
    assert res.exit_code == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "error" in res.stderr


def test_nothing_there_is_one_line(tmp_path: Path) -> None:
    port = _closed_port()
    res = ems("gateway", "discover", "modbus", f"127.0.0.1:{port}", "--input", "0-9",
              "--timeout", "0.5")
    assert res.exit_code == 1
    assert "cannot connect" in res.stderr or "refused" in res.stderr
    assert "Traceback" not in res.output
    res = ems("gateway", "discover", "bacnet", "--address", f"127.0.0.1:{port}",
              "--who-is-time", "0.5")
    assert res.exit_code == 1 and "no device answered" in res.stderr
    res = ems("gateway", "discover", "opcua", f"opc.tcp://127.0.0.1:{port}/", "--timeout", "0.5")
    assert res.exit_code == 1 and "cannot connect" in res.stderr


def test_commission_of_an_unreachable_device_fails_every_point(tmp_path: Path) -> None:
    from shared.fieldmap.examples import load_example

    m = load_example(Protocol.modbus_tcp)
    gone = m.model_copy(update={"devices": [m.devices[0].model_copy(
        update={"port": _closed_port(), "timeout_s": 0.3, "retries": 0})]})
    path = write_mapping_file(gone, tmp_path / "gone.yaml")
    res, report = _commission(path)
    assert res.exit_code == 1
    assert report["points"] and all(not p["reachable"] and p["quality"] == "comm_fail"
                                    for p in report["points"])
    bad = ems("gateway", "commission", str(path), "--point", "no_such_point")
    assert bad.exit_code == 2 and "no_such_point" in bad.stderr


def test_write_test_is_audited_in_the_datastore(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """With the gateway's datastore configured, every write of the test (and its release or
    restore) is a record of the gateway's audit trail."""
    from fastapi.testclient import TestClient

    import shared.clients.datastore as ds
    from services.datastore.app import create_app
    from services.datastore.settings import DatastoreSettings

    settings = DatastoreSettings(data_dir=tmp_path, database_url=None, api_token=None)
    # the audit path is the same for every protocol: Modbus, the quickest to serve
    with served_building(load_building(), Protocol.modbus_tcp) as site, \
            TestClient(create_app(settings)) as tc:
        served = site.mapping
        real = ds.DatastoreClient

        class Kept(real):   # type: ignore[misc,valid-type]
            def close(self) -> None:   # the test's TestClient stays open
                pass

        monkeypatch.setattr(ds, "DatastoreClient", lambda *a, **kw: Kept(http=tc))
        path = write_mapping_file(served, tmp_path / "site.yaml")
        res = CliRunner().invoke(make_app(), ["gateway", "commission", str(path), "--json",
                                              "--write-test", "--point", "p_chp_kw",
                                              "--value", "p_chp_kw=25"],
                                 env={"EMS_DATASTORE_URL": "http://127.0.0.1:1",
                                      "EMS_GATEWAY_AUDIT_ID": "site-commissioning"})
        assert res.exit_code == 0, res.output
        assert "2 write(s) recorded" in json.loads(res.stdout)["audit"]
        records = real(http=tc).read_audit(gateway="site-commissioning")
    assert [(r.point, r.action, r.confirmed) for r in records] == [
        ("p_chp_kw", "commission_write", True), ("p_chp_kw", "commission_restore", True)]
    assert records[0].requested == 25.0


def test_opcua_discovery_with_security_converts_engineering_units(tmp_path: Path) -> None:
    """A site's OPC UA server (SignAndEncrypt only) whose variables carry EngineeringUnits in
    °F and W: the draft's scale and offset make °C and kW of them (the textbook formulas), a
    set-point on a read-only variable is not mapped, and the device keeps its security."""
    from asyncua import Server, ua
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID
    from gw_helpers import LoopThread  # type: ignore[import-not-found]

    from services.orchestrator.stack.processes import free_ports

    port = free_ports(1)[0]
    url = f"opc.tcp://127.0.0.1:{port}/site/"
    holder: dict[str, Any] = {}

    async def start() -> None:
        await setup_self_signed_certificate(
            tmp_path / "server.pem", tmp_path / "server.der", "urn:resems:test:server",
            "127.0.0.1", [ExtendedKeyUsageOID.SERVER_AUTH], {"commonName": "server"})
        await setup_self_signed_certificate(
            tmp_path / "client.pem", tmp_path / "client.der", "urn:freeopcua:client",
            "127.0.0.1", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "client"})
        server = Server()
        await server.init()
        server.set_endpoint(url)
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        await server.load_certificate(str(tmp_path / "server.der"))
        await server.load_private_key(str(tmp_path / "server.pem"))
        idx = await server.register_namespace("urn:site")
        plant = await server.nodes.objects.add_folder(idx, "Plant")

        async def var(name: str, value: float, unit: tuple[str, int] | None,
                      writable: bool = False) -> None:
            node = await plant.add_variable(ua.NodeId(f"Plant.{name}", idx),
                                            ua.QualifiedName(name, idx), float(value))
            if unit is not None:
                eu = ua.EUInformation(NamespaceUri="http://www.opcfoundation.org/UA/units/un/cefact",
                                      UnitId=unit[1], DisplayName=ua.LocalizedText(unit[0]))
                await node.add_property(ua.NodeId(f"Plant.{name}.EngineeringUnits", idx),
                                        ua.QualifiedName("EngineeringUnits", 0), eu)
            if writable:
                await node.set_writable()

        await var("Theta_Air_DegC", 41.0, ("°F", 4604232))        # FAH
        await var("p_pv_kw", 12500.0, ("W", 5723220))              # WTT
        await var("p_chp_kw", 0.0, ("kW", 4937544))                # KWT, read-only here
        await var("supply_fan_speed", 55.0, ("%", 20529))
        await server.start()
        holder["server"] = server

    loop = LoopThread()
    try:
        loop.run(start())
        out = tmp_path / "draft.yaml"
        res = ems("gateway", "discover", "opcua", url, "--security-mode", "sign_and_encrypt",
                  "--certificate", str(tmp_path / "client.der"),
                  "--private-key", str(tmp_path / "client.pem"), "--out", str(out))
        assert res.exit_code == 0, res.output
    finally:
        if "server" in holder:
            loop.run(holder["server"].stop())
        loop.close()
    text = out.read_text()
    draft = yaml.safe_load(text)
    dev = draft["devices"][0]
    assert dev["security_mode"] == "sign_and_encrypt" and dev["endpoint"] == url
    points = {p["id"]: p for p in draft["points"]}
    assert set(points) == {"theta_air_degc", "p_pv_kw"}
    air = points["theta_air_degc"]
    assert air["address"] == {"node_id": "ns=2;s=Plant.Theta_Air_DegC", "type": "float64"}
    assert 41.0 * air["scale"] + air["offset"] == pytest.approx(5.0)     # 41 °F = 5 °C
    assert points["p_pv_kw"]["scale"] == pytest.approx(1e-3) and "offset" not in points["p_pv_kw"]
    assert "p_chp_kw: found at" in text and "read-only" in text
    assert "supply_fan_speed" in text                  # found, matched to nothing
    assert "p_chp_kw" in draft["draft"]["unmapped"]
