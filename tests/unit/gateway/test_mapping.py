"""The point-mapping file: the shipped examples, the validator's refusals, the codec."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import yaml

from shared.building import load_building
from shared.fieldmap import examples
from shared.fieldmap.mapping import (
    DataType,
    MappingError,
    Order,
    PointKind,
    Protocol,
    decode_registers,
    encode_registers,
    json_schema,
    load_mapping,
    measurement_names,
    parse_mapping,
)

BUILDING = load_building()


def _example(protocol: Protocol = Protocol.modbus_tcp) -> dict:
    return yaml.safe_load(examples.shipped_example(protocol).read_text())


def _index(data: dict, point_id: str) -> int:
    return next(i for i, p in enumerate(data["points"]) if p["id"] == point_id)


def _refused(data: dict) -> str:
    with pytest.raises(MappingError) as exc:
        parse_mapping(data, BUILDING)
    return str(exc.value)


@pytest.mark.parametrize("protocol", [Protocol.modbus_tcp, Protocol.opcua, Protocol.bacnet_ip])
def test_shipped_examples_are_valid_and_complete(protocol: Protocol) -> None:
    m = examples.load_example(protocol, BUILDING)
    required, delivered = measurement_names(BUILDING)
    ids = {p.id for p in m.points}
    assert set(required) | set(delivered) <= ids
    assert len(m.of_kind(PointKind.setpoint)) == 7 + 9 + 3     # q_heat, q_cool, bat/chp/rad
    assert [len(m.of_kind(k)) for k in (PointKind.heartbeat, PointKind.enable,
                                        PointKind.alive_counter)] == [1, 1, 1]
    assert len(m.devices) == 1 and m.devices[0].protocol is protocol
    # leases default to 1.5 control cycles; stale after 3 scan periods
    sp = m.point("q_heat_kw[hall_a]")
    assert m.lease_s(sp) == 1.5 * 1800
    assert m.stale_after_s(m.point("theta_degc[hall_a]")) == 3.0


def test_shipped_files_equal_the_generator() -> None:
    for protocol in (Protocol.modbus_tcp, Protocol.opcua, Protocol.bacnet_ip):
        assert examples.shipped_example(protocol).read_text() == \
            examples.example_text(BUILDING, protocol)
    shipped = Path(examples.shipped_example(Protocol.modbus_tcp)).with_name(examples.SCHEMA_FILE)
    assert json.loads(shipped.read_text()) == json_schema()


def test_json_schema_describes_the_file() -> None:
    s = json_schema()
    assert s["title"] == "resEMS gateway point mapping"
    assert {"devices", "points"} <= set(s["required"])
    kinds = s["$defs"]["PointKind"]["enum"]
    assert kinds == ["measurement", "setpoint", "heartbeat", "enable", "alive_counter"]
    assert "bacnet_ip" in s["$defs"]["Protocol"]["enum"]


def test_duplicate_point_id_is_named() -> None:
    d = _example()
    i = _index(d, "theta_degc[hall_b]")
    d["points"][i]["id"] = "theta_degc[hall_a]"
    msg = _refused(d)
    assert f"points[{i}] 'theta_degc[hall_a]': duplicate point id" in msg


def test_duplicate_device_id_is_named() -> None:
    d = _example()
    d["devices"].append(copy.deepcopy(d["devices"][0]))
    assert "devices[1] 'plant_modbus': duplicate device id" in _refused(d)


def test_unknown_device_is_named() -> None:
    d = _example()
    i = _index(d, "p_pv_kw")
    d["points"][i]["device"] = "inverter_7"
    msg = _refused(d)
    assert f"points[{i}] 'p_pv_kw': unknown device 'inverter_7'" in msg


def test_limits_outside_the_raw_type_are_named() -> None:
    d = _example()
    i = _index(d, "p_chp_kw")            # uint16 × 0.1 kW: at most 6553.5 kW
    d["points"][i]["limits"] = [0, 7000]
    msg = _refused(d)
    assert f"points[{i}] 'p_chp_kw'" in msg and "outside the range of uint16" in msg
    d = _example()
    i = _index(d, "q_cool_kw[hall_a]")   # uint16 × −0.1: positive cooling kW cannot be raw
    d["points"][i]["limits"] = [-80, 5]
    msg = _refused(d)
    assert f"points[{i}] 'q_cool_kw[hall_a]'" in msg and "raw -50" in msg


def test_setpoint_without_fallback_is_named() -> None:
    d = _example()
    i = _index(d, "q_heat_kw[canteen]")
    del d["points"][i]["fallback"]
    msg = _refused(d)
    assert f"points[{i}] 'q_heat_kw[canteen]'" in msg and "needs a fallback" in msg


def test_unmapped_controller_point_is_named() -> None:
    d = _example()
    d["points"].pop(_index(d, "theta_degc[server_2]"))
    assert "measurement 'theta_degc[server_2]': the controller needs it and nothing maps it" \
        in _refused(d)
    d = _example()
    d["points"].pop(_index(d, "p_bat_kw"))
    assert "setpoint 'p_bat_kw': the controller writes it and nothing maps it" in _refused(d)
    d = _example()
    d["points"].pop(_index(d, "delivered.p_grid_kw"))
    assert "measurement 'delivered.p_grid_kw': delivered values are mapped as a group" \
        in _refused(d)


def test_other_refusals() -> None:
    d = _example()
    i = _index(d, "p_pv_kw")
    d["points"][i]["id"] = "p_wind_kw"
    assert f"points[{i}] 'p_wind_kw': not a measurement of the gateway API" in _refused(d)
    d = _example()
    i = _index(d, "p_bat_kw")
    d["points"][i]["limits"] = [-60, 49]      # wider than the plant's ±49 kW
    assert f"points[{i}] 'p_bat_kw': limits [-60.0, 49.0] are wider than the plant's bounds" \
        in _refused(d)
    d = _example()
    i = _index(d, "p_pv_kw")
    d["points"][i]["address"] = {"node_id": "ns=2;s=p_pv_kw", "type": "float64"}
    assert f"points[{i}] 'p_pv_kw': device 'plant_modbus' speaks modbus_tcp" in _refused(d)
    d = _example()
    i = _index(d, "q_rad_kw")
    d["points"][i]["fallback"] = "release"
    assert "needs release_value" in _refused(d)
    d = _example()
    i = _index(d, "q_rad_kw")
    d["points"][i]["address"] = {"table": "input", "register": 900, "type": "float32"}
    assert f"points[{i}] 'q_rad_kw'" in _refused(d) and "writable" in _refused(d)
    d = _example()
    d["building"] = "another-site"
    assert "the file is for 'another-site'" in _refused(d)
    d = _example()
    i = _index(d, "enable")
    d["points"][i]["address"] = {"table": "coil", "register": 0, "type": "uint16"}
    assert f"points[{i}] 'enable' address" in _refused(d)


def test_load_mapping_reports_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("devices: [\n")
    with pytest.raises(MappingError, match=r"bad\.yaml: not valid YAML"):
        load_mapping(bad)
    with pytest.raises(MappingError, match="cannot read the file"):
        load_mapping(tmp_path / "missing.yaml")


@pytest.mark.parametrize("dtype,raw", [(DataType.int16, -12345), (DataType.uint16, 54321),
                                       (DataType.int32, -2_000_000_000),
                                       (DataType.uint32, 4_000_000_000),
                                       (DataType.float32, 1.5), (DataType.float64, -1e-300),
                                       (DataType.int64, -(2**62)), (DataType.bool, 1)])
@pytest.mark.parametrize("byte_order", [Order.big, Order.little])
@pytest.mark.parametrize("word_order", [Order.big, Order.little])
def test_register_codec_round_trips(dtype: DataType, raw: float, byte_order: Order,
                                    word_order: Order) -> None:
    regs = encode_registers(raw, dtype, byte_order, word_order)
    assert all(0 <= r <= 0xFFFF for r in regs)
    assert decode_registers(regs, dtype, byte_order, word_order) == raw


def test_register_codec_layout() -> None:
    # 1.0 as float32 is 0x3F800000: big/big → [0x3F80, 0x0000]; word-swapped → [0, 0x3F80]
    assert encode_registers(1.0, DataType.float32) == [0x3F80, 0x0000]
    assert encode_registers(1.0, DataType.float32, word_order=Order.little) == [0, 0x3F80]
    assert encode_registers(1.0, DataType.float32, Order.little, Order.big) == [0x803F, 0]
    assert encode_registers(-2, DataType.int16) == [0xFFFE]
    with pytest.raises(ValueError, match="does not fit int16"):
        encode_registers(40000, DataType.int16)


def test_the_check_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from shared.fieldmap.mapping import main

    assert main(["check", str(examples.shipped_example(Protocol.opcua))]) == 0
    assert "valid — 1 device(s), 57 points" in capsys.readouterr().out
    d = _example()
    d["points"].pop(_index(d, "p_pv_kw"))
    bad = tmp_path / "site.yaml"
    bad.write_text(yaml.safe_dump(d))
    assert main(["check", str(bad)]) == 2
    assert "measurement 'p_pv_kw': the controller needs it" in capsys.readouterr().err
    assert main(["schema"]) == 0
    assert json.loads(capsys.readouterr().out) == json_schema()


# --- BACnet/IP --------------------------------------------------------------------------------
def test_the_bacnet_example_commands_at_8_and_relinquishes() -> None:
    m = examples.load_example(Protocol.bacnet_ip, BUILDING)
    dev = m.devices[0]
    assert dev.bacnet is not None and dev.bacnet.device_instance == 1200
    assert dev.bacnet_local_address == "127.0.0.1:0"     # loopback: an ephemeral local port
    sps = m.of_kind(PointKind.setpoint)
    assert {p.address.object_type for p in sps} == {"analog-output"}
    assert all(p.fallback.value == "release" and p.write_priority == 8 for p in sps)
    assert {p.address.object_type for p in m.of_kind(PointKind.measurement)} == {"analog-input"}
    objects = [(p.address.object_type, p.address.instance) for p in m.points]
    assert len(set(objects)) == len(objects)


def _bacnet_example() -> dict:
    return _example(Protocol.bacnet_ip)


@pytest.mark.parametrize("change, message", [
    (lambda d: d["devices"][0].pop("bacnet"), "needs its bacnet settings"),
    (lambda d: d["devices"][0].update(unit_id=12), "unit_id is a Modbus setting"),
    (lambda d: d["devices"][0].update(host="10.1.2.3"), "give bacnet.local_address"),
    (lambda d: d["devices"][0]["bacnet"].update(network=5), "go together"),
    (lambda d: d["devices"][0]["bacnet"].update(bbmd="bbmd.example:47808"),
     "String should match pattern"),
    (lambda d: d["devices"][0]["bacnet"].update(bbmd="127.0.0.999:47808"),
     "is not an IPv4 address and UDP port"),
    (lambda d: d["devices"][0].update(host="plc.local"), "reached at its IPv4 address"),
    (lambda d: d["devices"][0]["bacnet"].update(device_instance=4194303), "less than or equal"),
])
def test_bacnet_device_refusals(change, message: str) -> None:
    d = _bacnet_example()
    change(d)
    assert message in _refused(d)


def test_bacnet_point_refusals() -> None:
    d = _bacnet_example()
    i = _index(d, "enable")
    d["points"][i]["address"]["type"] = "float32"      # a binary value is active/inactive
    msg = _refused(d)
    assert f"points[{i}] 'enable'" in msg and "must be one of ['bool']" in msg
    d = _bacnet_example()
    i = _index(d, "p_pv_kw")
    d["points"][i]["address"]["type"] = "float64"      # an analog value is a REAL
    assert "is a REAL" in _refused(d)
    d = _bacnet_example()
    i, j = _index(d, "p_pv_kw"), _index(d, "p_dem_kw")
    d["points"][j]["address"] = dict(d["points"][i]["address"])
    assert "is mapped already by 'p_dem_kw'" in _refused(d)   # p_dem_kw comes first
    d = _bacnet_example()
    i = _index(d, "p_bat_kw")
    d["points"][i]["release_value"] = 0.0              # BACnet relinquishes
    assert "BACnet releases by writing NULL" in _refused(d)
    d = _bacnet_example()
    i = _index(d, "p_bat_kw")
    d["points"][i]["priority"] = 17
    assert "less than or equal to 16" in _refused(d)
    d = _bacnet_example()
    i = _index(d, "theta_degc[hall_a]")
    d["points"][i]["address"].update(object_type="analog-value", instance=900)
    assert parse_mapping(d, BUILDING)                   # any object type may be read


def test_priority_is_bacnet_only() -> None:
    d = _example(Protocol.modbus_tcp)
    i = _index(d, "p_bat_kw")
    d["points"][i]["priority"] = 8
    assert "only BACnet points have it" in _refused(d)


def test_bacnet_routing_and_foreign_registration_settings() -> None:
    d = _bacnet_example()
    d["devices"][0]["bacnet"].update(network=7, router="127.0.0.1:47900", bbmd="127.0.0.1:47901",
                                     foreign_ttl_s=60, local_address="127.0.0.1:47999")
    dev = parse_mapping(d, BUILDING).devices[0]
    assert dev.bacnet is not None and (dev.bacnet.network, dev.bacnet.router) == \
        (7, "127.0.0.1:47900")
    assert dev.bacnet_local_address == "127.0.0.1:47999"


@pytest.mark.parametrize("point,address,message", [
    # a float32 set-point at holding 2, inside the float32 at 1–2
    ("q_heat_kw[office_south]", {"table": "holding", "register": 2, "type": "float32"},
     "points[{i}] 'q_heat_kw[office_south]': holding 2–3 (float32) overlaps points[{j}] "
     "'q_heat_kw[office_north]' at holding 1–2 (float32)"),
    # a set-point on the heartbeat's register
    ("p_bat_kw", {"table": "holding", "register": 0, "type": "int16"},
     "points[{i}] 'p_bat_kw': holding 0 (int16) overlaps points[{j}] 'heartbeat' at holding 0 "
     "(uint16)"),
    # a server load at input 13, inside p_dem_kw at 12–13
    ("p_server_kw[server_1]", {"table": "input", "register": 13, "type": "float32"},
     "points[{i}] 'p_server_kw[server_1]': input 13–14 (float32) overlaps points[{j}] "
     "'p_dem_kw' at input 12–13 (float32)"),
    # a uint32 alive counter at input 0 reaches into the first temperature at 1
    ("alive_counter", {"table": "input", "register": 0, "type": "uint32"},
     "points[{k}] 'theta_degc[office_north]': input 1 (int16) overlaps points[{i}] "
     "'alive_counter' at input 0–1 (uint32)"),
])
def test_overlapping_registers_are_named(point: str, address: dict, message: str) -> None:
    d = _example()
    i = _index(d, point)
    d["points"][i]["address"] = address
    other = {"q_heat_kw[office_south]": "q_heat_kw[office_north]", "p_bat_kw": "heartbeat",
             "p_server_kw[server_1]": "p_dem_kw", "alive_counter": "alive_counter"}[point]
    text = _refused(d)
    assert message.format(i=i, j=_index(d, other),
                          k=_index(d, "theta_degc[office_north]")) in text


def test_same_register_in_another_table_or_device_is_no_overlap() -> None:
    d = _example()
    # input 0 (the alive counter) and holding 0 (the heartbeat) and coil 0 (enable) coexist
    assert examples.load_example(Protocol.modbus_tcp, BUILDING)
    second = copy.deepcopy(d["devices"][0]) | {"id": "other", "port": 5021}
    d["devices"].append(second)
    d["points"].append({"id": "spare", "device": "other", "kind": "measurement",
                        "address": {"table": "input", "register": 12, "type": "float32"}})
    with pytest.raises(MappingError, match="not a measurement of the gateway API"):
        parse_mapping(d, BUILDING)              # refused for its name, not for an overlap
    assert parse_mapping(d).point("spare")


def test_an_opcua_node_mapped_twice_is_named() -> None:
    d = _example(Protocol.opcua)
    i, j = _index(d, "p_pv_kw"), _index(d, "p_dem_kw")
    d["points"][i]["address"]["node_id"] = d["points"][j]["address"]["node_id"]
    assert f"points[{i}] 'p_pv_kw': node {d['points'][j]['address']['node_id']} is mapped " \
           f"already by points[{j}] 'p_dem_kw'" in _refused(d)


# --- units (issue 29, build item 5) -------------------------------------------------------------
def _with_units(**changes: dict) -> tuple[dict, object]:
    d = _example()
    for pid, upd in changes.items():
        d["points"][_index(d, pid)].update(upd)
    return d, parse_mapping(d, BUILDING)


def test_device_units_are_converted_to_the_apis_hand_computed() -> None:
    _, m = _with_units(**{
        "theta_degc[hall_a]": {"unit": "degF", "scale": 0.1},          # int16 0.1 °F
        "theta_air_degc": {"unit": "K", "scale": 0.01, "offset": 273.15,
                           "address": {"table": "input", "register": 11, "type": "int16"}},
        "p_pv_kw": {"unit": "W"},
        "p_dem_kw": {"unit": "MW"},
        "e_bat_kwh": {"unit": "MWh", "scale": 0.0001},
        "p_chp_kw": {"unit": "W", "scale": 10.0},                       # uint16 × 10 W
    })
    t = m.point("theta_degc[hall_a]")
    assert t.api_unit == "degC"
    assert t.to_eng(700) == pytest.approx((70.0 - 32.0) * 5.0 / 9.0, abs=1e-12)   # 21.11 °C
    assert t.to_eng(320) == pytest.approx(0.0, abs=1e-12)                         # 32 °F
    assert t.to_eng(-400) == pytest.approx(-40.0, abs=1e-12)                      # −40 = −40
    assert t.to_raw(100.0) == 2120.0                                              # 212 °F
    # a temperature is an offset and a scale: 0.1 °F of raw step is 1/18 K in °C
    assert t.tolerance(20.0) == pytest.approx(0.1 * 5.0 / 9.0 * 1.0001)
    a = m.point("theta_air_degc")            # raw 0.01 K steps over 273.15 K
    assert a.to_eng(2115) == pytest.approx(21.15, abs=1e-9)                       # 294.30 K
    assert a.to_eng(0) == pytest.approx(0.0, abs=1e-9)
    assert m.point("p_pv_kw").to_eng(12500.0) == pytest.approx(12.5)
    assert m.point("p_dem_kw").to_eng(-0.25) == pytest.approx(-250.0)
    assert m.point("p_dem_kw").to_raw(-250.0) == pytest.approx(-0.25)
    assert m.point("e_bat_kwh").to_eng(490) == pytest.approx(49.0)               # 0.049 MWh
    chp = m.point("p_chp_kw")                # written: 45.9 kW = 45 900 W = raw 4590
    assert chp.to_raw(45.9) == 4590.0 and chp.to_eng(4590) == pytest.approx(45.9)
    assert chp.limits == (0.0, 199.0)        # limits stay in the API's kW (as in the file)


def test_incompatible_or_unknown_units_are_refused_with_the_entry_named() -> None:
    d = _example()
    i, j = _index(d, "theta_degc[office_north]"), _index(d, "p_dem_kw")
    d["points"][i]["unit"] = "kW"
    d["points"][j]["unit"] = "furlongs_a_fortnight"
    text = _refused(d)
    assert f"points[{i}] 'theta_degc[office_north]': unit 'kW' does not convert to the " \
           f"API's degC" in text
    assert f"points[{j}] 'p_dem_kw': unit 'furlongs_a_fortnight' is not a unit" in text
    d = _example()
    d["points"][_index(d, "e_bat_kwh")]["unit"] = "kW"        # power is not energy
    assert "unit 'kW' does not convert to the API's kWh" in _refused(d)
    d = _example()
    d["points"][_index(d, "heartbeat")]["unit"] = "degC"      # a counter is a number
    assert "'heartbeat': unit 'degC' does not convert to the API's plain number" in _refused(d)


def test_the_default_unit_is_the_apis() -> None:
    d = _example()
    for p in d["points"]:
        p.pop("unit", None)
    m = parse_mapping(d, BUILDING)
    assert m.point("p_pv_kw").to_eng(12.5) == 12.5 and m.point("p_pv_kw").api_unit == "kW"


# --- one message per bad entry, certificate files (issue 29, defects 4 and 5) -------------------
def test_a_bad_address_gets_one_message_naming_the_entry() -> None:
    d = _example(Protocol.opcua)
    i = _index(d, "p_pv_kw")
    d["points"][i]["address"]["node_id"] = "garbage-node-id"
    with pytest.raises(MappingError) as exc:
        parse_mapping(d, BUILDING)
    assert exc.value.problems == [
        f"points[{i}] 'p_pv_kw' address.node_id: 'garbage-node-id' is not an OPC UA node id: "
        f"[ns=<namespace index>;]<i|s|g|b>=<identifier>, e.g. ns=2;s=resems.theta_degc.hall_a "
        f"or i=2258"]
    d = _example()
    j = _index(d, "p_dem_kw")
    d["points"][j]["address"]["register"] = -1
    with pytest.raises(MappingError) as exc:
        parse_mapping(d, BUILDING)
    assert len(exc.value.problems) == 1
    assert exc.value.problems[0].startswith(f"points[{j}] 'p_dem_kw' address.register: ")
    d["points"][j]["address"] = {"registr": 12}               # which protocol is it?
    with pytest.raises(MappingError) as exc:
        parse_mapping(d, BUILDING)
    assert exc.value.problems == [f"points[{j}] 'p_dem_kw' address: an address needs table and "
                                  f"register (Modbus), node_id (OPC UA) or object_type and "
                                  f"instance (BACnet)"]


def test_check_refuses_certificate_files_that_cannot_be_read(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from shared.fieldmap.mapping import main

    d = _example(Protocol.opcua)
    cert = tmp_path / "client.der"
    cert.write_bytes(b"\x30\x82")
    d["devices"][0] |= {"security_mode": "sign", "certificate": str(cert),
                        "private_key": str(tmp_path / "missing.pem"),
                        "server_certificate": str(tmp_path)}
    site = tmp_path / "site.yaml"
    site.write_text(yaml.safe_dump(d))
    assert main(["check", str(site)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"{site}: devices[0] 'plant_opcua' private_key: '{tmp_path / 'missing.pem'}' does not "
        f"exist",
        f"{site}: devices[0] 'plant_opcua' server_certificate: '{tmp_path}' is not a file"]
    with pytest.raises(MappingError, match="private_key"):
        load_mapping(site, BUILDING, check_files=True)
    assert load_mapping(site, BUILDING).devices[0].certificate == cert   # the file alone
