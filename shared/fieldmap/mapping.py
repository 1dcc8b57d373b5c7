"""The gateway's point-mapping file (issue #12 item 1): which field device holds which API point.

A mapping file (YAML) lists **devices** (a Modbus TCP server, an OPC UA server, a BACnet/IP
device) and **points**. A point maps one
value of the building gateway API — a measurement such as ``theta_degc[hall_a]`` or a set-point
such as ``q_heat_kw[hall_a]`` — or one of the gateway's own signals (``heartbeat``, ``enable``,
``alive_counter``) to an address on a device.

Engineering value and raw field value: ``value = raw * scale + offset`` in the point's
``unit`` (the device's: °F, K, W, MW, MWh …; default the API's), converted with :mod:`pint`
to the API point's unit (°C, kW, kWh — its name's suffix ``_degc``, ``_kw``, ``_kwh``) on
read and back on write; temperatures are converted as absolute temperatures (°F → °C is an
offset and a scale). An unknown unit, or one of another dimension than the API's, is refused
with the entry named. Limits, ranges, safe and release values, tolerances and rates are in
the API's unit (what the controller writes and reads); the validator checks that they fit the
raw data type after conversion and scaling.

:func:`load_mapping` reads and validates a file and, given the building description, checks
that every point the controller needs is mapped; every problem raises :class:`MappingError`
whose message names the entry (``points[12] 'theta_degc[hall_a]': ...``).
:func:`encode_registers` / :func:`decode_registers` are the Modbus register codec that both the
gateway's driver and a (virtual) field server use.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    SecretStr,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from shared.building import Building

Ident = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\[\]-]{1,120}$")]
MAPPING_VERSION = 1


class MappingError(ValueError):
    """A mapping file that the gateway refuses; ``problems`` lists every message."""

    def __init__(self, problems: list[str], source: str = "mapping") -> None:
        self.problems = problems
        head = f"{source}: {len(problems)} problem(s)" if len(problems) > 1 else source
        super().__init__(head + ": " + "; ".join(problems))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --- devices -------------------------------------------------------------------------------
class Protocol(StrEnum):
    modbus_tcp = "modbus_tcp"
    opcua = "opcua"
    bacnet_ip = "bacnet_ip"


PROTOCOLS = {"modbus": Protocol.modbus_tcp, "opcua": Protocol.opcua, "bacnet": Protocol.bacnet_ip}
"""The protocols by the short names the commands take (``ems vbuilding --protocol``,
``ems building-demo --protocol``)."""


class Order(StrEnum):
    big = "big"
    little = "little"


class OpcuaSecurityMode(StrEnum):
    none = "none"
    sign = "sign"
    sign_and_encrypt = "sign_and_encrypt"


# a BACnet/IP address is an IPv4 address and a UDP port (its MAC is the two together)
HostPort = Annotated[str, Field(pattern=r"^(\d{1,3}\.){3}\d{1,3}:\d{1,5}$",
                                examples=["127.0.0.1:47808"])]


class BacnetSettings(_Strict):
    """A BACnet/IP device's settings (the ``bacnet`` block of a ``bacnet_ip`` device).

    The device is reached at the device's ``host:port`` (UDP); the gateway is a BACnet device
    of its own, bound to ``local_address``. Nothing is broadcast: the device is addressed
    directly, never discovered with Who-Is.
    """

    device_instance: int = Field(ge=0, le=4194302, description="the device object's instance "
                                 "number; checked when the gateway connects")
    network: int | None = Field(default=None, ge=1, le=65534, description="the BACnet network "
                                "number of the device when it sits behind a BACnet router "
                                "(then `router` is required); none: on the gateway's own network")
    router: HostPort | None = Field(default=None, description="host:port of the BACnet router "
                                    "to `network` on the gateway's network (no "
                                    "Who-Is-Router-To-Network is sent)")
    local_address: HostPort | None = Field(
        default=None, description="the gateway's own BACnet/IP address host:port (port 0: any "
        "free one); default 127.0.0.1:0 for a device on loopback, required otherwise")
    local_network: int | None = Field(default=None, ge=1, le=65534, description="the network "
                                      "number of the gateway's own BACnet/IP network, when it "
                                      "is configured on the site")
    local_device_instance: int = Field(default=4194300, ge=0, le=4194302, description="the "
                                       "gateway's own device instance (unique on the site)")
    bbmd: HostPort | None = Field(default=None, description="register as a foreign device with "
                                  "this BBMD (host:port); none: a normal device on its network")
    foreign_ttl_s: int = Field(default=300, ge=30, le=65535, description="foreign-device "
                               "registration lifetime [s] (renewed before it ends)")
    read_multiple: bool = Field(default=True, description="read with ReadPropertyMultiple when "
                                "the device offers it (single ReadProperty otherwise, and after "
                                "the device refuses it)")
    max_properties_per_request: int = Field(default=40, ge=1, le=500, description="properties "
                                            "per ReadPropertyMultiple request")
    cov: bool = Field(default=True, description="subscribe to change-of-value notifications "
                      "for measurements where the device supports it (polled otherwise)")
    cov_lifetime_s: int = Field(default=300, ge=2, le=86400, description="COV subscription "
                                "lifetime [s]; renewed at half of it")

    @model_validator(mode="after")
    def _routed(self) -> Self:
        for name in ("router", "local_address", "bbmd"):
            value = getattr(self, name)
            if value is None:
                continue
            host, port = value.rsplit(":", 1)
            if not _is_ipv4(host) or not 0 <= int(port) <= 65535 or \
                    (int(port) == 0 and name != "local_address"):
                raise ValueError(f"bacnet.{name}: {value!r} is not an IPv4 address and UDP port")
        if (self.network is None) != (self.router is None):
            raise ValueError("bacnet.network and bacnet.router go together: a device on another "
                             "BACnet network is reached through a router")
        return self


class Device(_Strict):
    """One field device (one connection)."""

    id: Ident
    protocol: Protocol
    host: str = Field(default="127.0.0.1", description="host name or IP address")
    port: int = Field(ge=1, le=65535, description="TCP port (Modbus 502, OPC UA 4840), or "
                      "the UDP port of a BACnet/IP device (47808)")
    unit_id: int = Field(default=1, ge=0, le=255, description="Modbus unit (device) id")
    endpoint: str | None = Field(default=None, description="OPC UA endpoint URL; default "
                                 "opc.tcp://host:port/")
    security_mode: OpcuaSecurityMode = Field(default=OpcuaSecurityMode.none,
                                             description="OPC UA message security mode")
    security_policy: Literal["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"] = \
        Field(default="Basic256Sha256", description="OPC UA security policy (when signing)")
    certificate: Path | None = Field(default=None, description="client certificate (OPC UA)")
    private_key: Path | None = Field(default=None, description="client private key (OPC UA)")
    server_certificate: Path | None = Field(default=None, description="OPC UA: the server's "
                                            "certificate, pinned (PEM or DER): a server "
                                            "offering another one is refused")
    trust_any_server: bool = Field(default=False, description="OPC UA with message security "
                                   "and no server_certificate pinned: accept whatever "
                                   "certificate the server offers (logged as a warning at "
                                   "every connect); false: such a device is refused")
    username: str | None = Field(default=None, min_length=1, max_length=256,
                                 description="OPC UA user name identity (anonymous if unset)")
    password: SecretStr | None = Field(default=None, description="OPC UA: the user's "
                                       "password; better password_file, or the gateway's "
                                       "EMS_GATEWAY_OPCUA_PASSWORD(_FILE)")
    password_file: Path | None = Field(default=None, description="OPC UA: a file holding the "
                                       "user's password (its trailing newline dropped)")
    timeout_s: float = Field(default=1.0, gt=0, le=30, description="request timeout [s]")
    retries: int = Field(default=1, ge=0, le=10, description="retries of a failed request")
    scan_period_s: float = Field(default=1.0, gt=0, le=3600, description="poll period [s]")
    byte_order: Order = Field(default=Order.big, description="byte order within a 16-bit register")
    word_order: Order = Field(default=Order.big, description="register order of 32/64-bit values")
    max_registers_per_read: int = Field(default=120, ge=1, le=125,
                                        description="Modbus: registers per read request")
    bacnet: BacnetSettings | None = Field(default=None, description="BACnet/IP: device "
                                          "instance, routing, BBMD, COV and read settings")

    @model_validator(mode="after")
    def _protocol_rules(self) -> Self:
        if self.protocol is Protocol.bacnet_ip:
            if self.bacnet is None:
                raise ValueError(f"device {self.id!r}: a BACnet/IP device needs its bacnet "
                                 f"settings (at least bacnet.device_instance)")
            # a dumped mapping carries the default: only another value is a mistake
            if self.unit_id != 1:
                raise ValueError(f"device {self.id!r}: unit_id is a Modbus setting; a BACnet "
                                 f"device is named by bacnet.device_instance")
            if not _is_ipv4(self.host):
                raise ValueError(f"device {self.id!r}: a BACnet/IP device is reached at its "
                                 f"IPv4 address, not {self.host!r}")
            if self.bacnet.local_address is None and not _is_loopback(self.host):
                raise ValueError(f"device {self.id!r}: give bacnet.local_address, the "
                                 f"gateway's address on the BACnet network (host:port)")
        elif self.bacnet is not None:
            raise ValueError(f"device {self.id!r}: bacnet settings are for a bacnet_ip device, "
                             f"not {self.protocol.value}")
        if self.protocol is Protocol.opcua:
            secure = self.security_mode is not OpcuaSecurityMode.none
            if secure and (self.certificate is None or self.private_key is None):
                raise ValueError(f"device {self.id!r}: OPC UA security mode "
                                 f"{self.security_mode.value} needs certificate and private_key")
            if secure and self.server_certificate is None and not self.trust_any_server:
                raise ValueError(f"device {self.id!r}: security mode "
                                 f"{self.security_mode.value} with no server_certificate "
                                 f"pinned would accept any server's certificate: pin it "
                                 f"(server_certificate) or set trust_any_server: true")
            if self.trust_any_server and (not secure or self.server_certificate is not None):
                raise ValueError(f"device {self.id!r}: trust_any_server is for a secure "
                                 f"endpoint without a pinned server_certificate")
            if self.password is not None and self.password_file is not None:
                raise ValueError(f"device {self.id!r}: give password or password_file, not "
                                 f"both")
            if self.username is None and (self.password is not None or
                                          self.password_file is not None):
                raise ValueError(f"device {self.id!r}: a password needs its username")
        else:
            opcua_only = [n for n in ("endpoint", "username", "password", "password_file",
                                      "server_certificate", "certificate", "private_key")
                          if getattr(self, n) is not None]
            if self.security_mode is not OpcuaSecurityMode.none:
                opcua_only.insert(0, "security_mode")
            if self.trust_any_server:
                opcua_only.append("trust_any_server")
            if opcua_only:
                raise ValueError(f"device {self.id!r}: {', '.join(opcua_only)}: OPC UA "
                                 f"settings, not {self.protocol.value}")
        return self

    @property
    def url(self) -> str:
        """The OPC UA endpoint (``opc.tcp://host:port/`` unless set)."""
        return self.endpoint or f"opc.tcp://{self.host}:{self.port}/"

    @property
    def bacnet_local_address(self) -> str:
        """The gateway's own BACnet/IP address for this device (``host:port``)."""
        if self.bacnet is None:
            raise ValueError(f"device {self.id!r} is not a BACnet/IP device")
        return self.bacnet.local_address or "127.0.0.1:0"


def _is_ipv4(host: str) -> bool:
    import ipaddress

    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        return False
    return True


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# --- addresses -------------------------------------------------------------------------------
class DataType(StrEnum):
    bool = "bool"
    int16 = "int16"
    uint16 = "uint16"
    int32 = "int32"
    uint32 = "uint32"
    int64 = "int64"
    uint64 = "uint64"
    float32 = "float32"
    float64 = "float64"


#: registers per value, raw range (lo, hi), struct code
_TYPE_INFO: dict[DataType, tuple[int, float, float, str]] = {
    DataType.bool: (1, 0, 1, "H"),
    DataType.int16: (1, -(2**15), 2**15 - 1, "h"),
    DataType.uint16: (1, 0, 2**16 - 1, "H"),
    DataType.int32: (2, -(2**31), 2**31 - 1, "i"),
    DataType.uint32: (2, 0, 2**32 - 1, "I"),
    DataType.int64: (4, -(2**63), 2**63 - 1, "q"),
    DataType.uint64: (4, 0, 2**64 - 1, "Q"),
    DataType.float32: (2, -3.4028234663852886e38, 3.4028234663852886e38, "f"),
    DataType.float64: (4, -1.7976931348623157e308, 1.7976931348623157e308, "d"),
}


def raw_range(data_type: DataType) -> tuple[float, float]:
    """The raw value range of a data type."""
    _, lo, hi, _ = _TYPE_INFO[data_type]
    return lo, hi


def register_count(data_type: DataType) -> int:
    """16-bit registers a value of this type takes (Modbus)."""
    return _TYPE_INFO[data_type][0]


def is_integer(data_type: DataType) -> bool:
    return data_type not in (DataType.float32, DataType.float64)


class ModbusTable(StrEnum):
    holding = "holding"      # read/write registers (FC 3, 6, 16)
    input = "input"          # read-only registers (FC 4)
    coil = "coil"            # read/write bits (FC 1, 5, 15)
    discrete = "discrete"    # read-only bits (FC 2)


class ModbusAddress(_Strict):
    table: ModbusTable
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    # "register" (the YAML key) would shadow ABCMeta.register
    reg: int = Field(alias="register", ge=0, le=65535,
                     description="0-based register or bit address")
    type: DataType = DataType.uint16

    @model_validator(mode="after")
    def _fits(self) -> Self:
        bits = self.table in (ModbusTable.coil, ModbusTable.discrete)
        if bits and self.type is not DataType.bool:
            raise ValueError(f"a {self.table.value} holds bits: type must be bool, not {self.type}")
        if self.reg + register_count(self.type) - 1 > 65535:
            raise ValueError(f"a {self.type} at register {self.reg} runs past 65535")
        return self

    @property
    def writable(self) -> bool:
        return self.table in (ModbusTable.holding, ModbusTable.coil)


NODE_ID_PATTERN = r"^(ns=\d+;)?[isgb]=.+$"


class OpcuaAddress(_Strict):
    node_id: str = Field(max_length=4096, json_schema_extra={"pattern": NODE_ID_PATTERN},
                         description="OPC UA node id, e.g. ns=2;s=resems.theta_degc.hall_a")
    type: DataType = Field(default=DataType.float64,
                           description="the variant type written (Boolean, Int16, …, Double)")

    @field_validator("node_id")
    @classmethod
    def _node_id(cls, value: str) -> str:
        import re

        if not re.match(NODE_ID_PATTERN, value):
            raise ValueError(f"{value!r} is not an OPC UA node id: [ns=<namespace index>;]"
                             f"<i|s|g|b>=<identifier>, e.g. ns=2;s=resems.theta_degc.hall_a "
                             f"or i=2258")
        return value

    @property
    def writable(self) -> bool:
        return True


#: a BACnet analog value is a REAL: floats, and the integers a REAL holds exactly
_BACNET_ANALOG_TYPES = (DataType.float32, DataType.int16, DataType.uint16)
_BACNET_MULTISTATE_TYPES = (DataType.uint16, DataType.uint32)


class BacnetAddress(_Strict):
    object_type: Literal["analog-input", "analog-output", "analog-value", "binary-input",
                         "binary-output", "binary-value", "multi-state-value"]
    instance: int = Field(ge=0, le=4194302, description="the object's instance number")
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    prop: str = Field(default="present-value", alias="property",
                      pattern=r"^[a-z][a-z0-9-]{0,63}$",
                      description="the property read and written (BACnet's name)")
    type: DataType = Field(default=DataType.float32, description="the raw type: float32, "
                           "int16 or uint16 for analog objects (a REAL), bool for binary ones, "
                           "uint16 or uint32 for multi-state ones (states 1…n)")

    @model_validator(mode="after")
    def _type_fits(self) -> Self:
        kind = self.object_type.split("-")[0]
        allowed, what = {"analog": (_BACNET_ANALOG_TYPES, "a REAL"),
                         "binary": ((DataType.bool,), "active or inactive"),
                         "multi": (_BACNET_MULTISTATE_TYPES, "an unsigned state 1…n")}[kind]
        if self.prop == "present-value" and self.type not in allowed:
            raise ValueError(f"the present value of a {self.object_type} is {what}: type must "
                             f"be one of {[t.value for t in allowed]}, not {self.type.value}")
        return self

    @property
    def writable(self) -> bool:
        return not self.object_type.endswith("-input")


def _address_kind(value: Any) -> str | None:
    """Which protocol an address is, by its keys: each address is validated as that one only,
    so a bad entry gets one message, not one per protocol it is not."""
    if isinstance(value, BaseModel):
        return type(value).__name__
    if not isinstance(value, dict):
        return None
    if "node_id" in value:
        return "OpcuaAddress"
    if "object_type" in value or "instance" in value:
        return "BacnetAddress"
    if "table" in value or "register" in value or "reg" in value:
        return "ModbusAddress"
    return None


Address = Annotated[
    Annotated[ModbusAddress, Tag("ModbusAddress")] | Annotated[OpcuaAddress, Tag("OpcuaAddress")]
    | Annotated[BacnetAddress, Tag("BacnetAddress")],
    Discriminator(_address_kind, custom_error_type="address_kind",
                  custom_error_message="an address needs table and register (Modbus), node_id "
                                       "(OPC UA) or object_type and instance (BACnet)"),
]
_ADDRESS_OF = {Protocol.modbus_tcp: ModbusAddress, Protocol.opcua: OpcuaAddress,
               Protocol.bacnet_ip: BacnetAddress}


# --- units -----------------------------------------------------------------------------------
API_UNITS = {"degc": "degC", "kwh": "kWh", "kw": "kW"}
"""An API point's unit by its name's suffix (``theta_degc[…]``, ``e_bat_kwh``, ``p_pv_kw``)."""


def api_unit(point_id: str) -> str | None:
    """The gateway API's unit of a point name (None: not an API measurement or set-point)."""
    base = point_id.removeprefix("delivered.").split("[")[0]
    return API_UNITS.get(base.rsplit("_", 1)[-1]) if "_" in base else None


@functools.cache
def _registry() -> Any:
    import pint

    return pint.UnitRegistry()


@functools.cache
def unit_conversion(unit: str, to: str | None) -> tuple[float, float]:
    """``(a, b)`` with ``value[to] = a · value[unit] + b`` (every conversion between the units
    of one dimension is affine: a scale, and for temperatures an offset). ``to`` None: a
    value without an API unit, which must be a number (dimensionless). ValueError names an
    unknown unit or two units that do not convert."""
    if unit == (to or "") and unit in ("", *API_UNITS.values()):
        return 1.0, 0.0      # the API's own unit (no registry to build)
    import pint

    ureg = _registry()
    try:
        src = ureg.Unit(unit)
    except (pint.errors.UndefinedUnitError, ValueError, TypeError, AttributeError,
            AssertionError) as exc:
        raise ValueError(f"unit {unit!r} is not a unit (pint: {exc}); e.g. degC, degF, K, "
                         f"W, kW, MW, Wh, kWh, MWh") from None
    if unit == (to or ""):
        return 1.0, 0.0
    dst = ureg.Unit(to or "dimensionless")
    if src.dimensionality != dst.dimensionality:
        raise ValueError(f"unit {unit!r} does not convert to the API's "
                         f"{to or 'plain number'} ({src.dimensionality} is not "
                         f"{dst.dimensionality})")
    # the scale from a difference (a temperature difference has no offset), the offset from 0
    step = ureg.Quantity(1.0, src) - ureg.Quantity(0.0, src)
    a = float(step.to((ureg.Quantity(1.0, dst) - ureg.Quantity(0.0, dst)).units).magnitude)
    b = float(ureg.Quantity(0.0, src).to(dst).magnitude)
    return a, b


# --- points ----------------------------------------------------------------------------------
class PointKind(StrEnum):
    measurement = "measurement"      # an API measurement (read)
    setpoint = "setpoint"            # an API input (written, read back)
    heartbeat = "heartbeat"          # a counter the gateway writes for the site's watchdog
    enable = "enable"                # 1: the EMS is in control; 0: local control
    alive_counter = "alive_counter"  # a counter the device increments; stopped → its values stale


class Fallback(StrEnum):
    release = "release"            # give the point back (BACnet relinquish; Modbus/OPC UA release_value)
    safe_value = "safe_value"      # write safe_value
    clear_enable = "clear_enable"  # clear the enable point: the site's local control takes over


DEFAULT_BACNET_PRIORITY = 8
"""BACnet's priority for manual operators' and supervisory programs' commands (Clause 19.2)."""


class Point(_Strict):
    """One mapped value. Engineering value = raw × scale + offset."""

    id: Ident = Field(description="the API point name for measurements and set-points "
                                  "(e.g. theta_degc[hall_a]); any unique id otherwise")
    device: Ident
    kind: PointKind
    address: Address
    unit: str = Field(default="", max_length=64, description="the unit of raw × scale + "
                      "offset as the device gives it (pint's names: degC, degF, K, W, kW, MW, "
                      "Wh, kWh, MWh …), converted to the API point's unit (degC, kW, kWh) on "
                      "read and back on write; default the API's unit. Limits, ranges and "
                      "rates are in the API's unit")
    scale: float = Field(default=1.0, description="value = raw × scale + offset")
    offset: float = 0.0
    valid_range: tuple[float, float] | None = Field(
        default=None, description="plausible engineering values; outside: quality out_of_range")
    stale_after_s: float | None = Field(default=None, gt=0, description="a value older than "
                                        "this is stale [s]; default 3 scan periods")
    limits: tuple[float, float] | None = Field(default=None, description="set-point: written "
                                               "values are clamped to [lo, hi] (engineering)")
    max_rate_per_s: float | None = Field(default=None, gt=0, description="set-point: largest "
                                         "change per second [unit/s]; None: unlimited")
    lease_s: float | None = Field(default=None, gt=0, description="set-point: after this long "
                                  "without a new write the fallback runs [s]; default 1.5 cycles")
    fallback: Fallback | None = Field(default=None, description="set-point: what runs when the "
                                      "lease ends")
    safe_value: float | None = Field(default=None, description="fallback safe_value: the value")
    enable_point: Ident | None = Field(default=None, description="fallback clear_enable: the "
                                       "enable point; default the one on the same device")
    release_value: float | None = Field(default=None, description="Modbus/OPC UA: the value "
                                        "that hands the point to local control (fallback release)")
    priority: int | None = Field(default=None, ge=1, le=16, description="BACnet: the priority "
                                 "written at and relinquished at on release (default 8)")
    readback_tolerance: float | None = Field(default=None, ge=0, description="set-point: "
                                             "largest read-back deviation [unit]; default one "
                                             "raw step for integers, 1e-4 relative for floats")

    @model_validator(mode="after")
    def _rules(self) -> Self:
        if self.scale == 0 or not math.isfinite(self.scale) or not math.isfinite(self.offset):
            raise ValueError("scale must be finite and non-zero, offset finite")
        self._conversion()     # an unknown or incompatible unit is refused here
        for name in ("valid_range", "limits"):
            rng = getattr(self, name)
            if rng is not None and not rng[0] <= rng[1]:
                raise ValueError(f"{name} must be [low, high] with low <= high, got {list(rng)}")
        raw_lo, raw_hi = raw_range(self.address.type)
        for name in ("valid_range", "limits"):
            rng = getattr(self, name)
            if rng is None:
                continue
            for v in rng:
                r = self._raw_of(v)
                if not raw_lo <= r <= raw_hi:
                    raise ValueError(f"{name} value {v} {self.api_unit_text} is raw {r:g}, "
                                     f"outside the range of {self.address.type} "
                                     f"[{raw_lo:g}, {raw_hi:g}]")
        for name in ("safe_value", "release_value"):
            v = getattr(self, name)
            if v is not None:
                r = self._raw_of(v)
                if not raw_lo <= r <= raw_hi:
                    raise ValueError(f"{name} {v} is raw {r:g}, outside the range of "
                                     f"{self.address.type}")
        setpoint_only = ("limits", "max_rate_per_s", "lease_s", "fallback", "safe_value",
                         "enable_point", "release_value")
        if self.kind is PointKind.setpoint:
            if self.limits is None:
                raise ValueError("a setpoint needs limits [low, high]")
            if self.fallback is None:
                raise ValueError("a setpoint needs a fallback (release, safe_value or "
                                 "clear_enable): what runs when its lease ends")
            if self.fallback is Fallback.safe_value:
                if self.safe_value is None:
                    raise ValueError("fallback safe_value needs safe_value")
                if not self.limits[0] <= self.safe_value <= self.limits[1]:
                    raise ValueError(f"safe_value {self.safe_value} lies outside the limits "
                                     f"{list(self.limits)}")
        else:
            extra = [n for n in setpoint_only if getattr(self, n) is not None]
            if extra:
                raise ValueError(f"{', '.join(extra)}: only set-points have these")
        if self.kind in (PointKind.setpoint, PointKind.heartbeat, PointKind.enable) and \
                not self.address.writable:
            raise ValueError(f"a {self.kind.value} point is written: its address must be writable")
        if self.kind in (PointKind.heartbeat, PointKind.alive_counter) and \
                not is_integer(self.address.type):
            raise ValueError(f"a {self.kind.value} is a counter: use an integer type")
        if self.priority is not None and not isinstance(self.address, BacnetAddress):
            raise ValueError("priority is BACnet's write priority: only BACnet points have it")
        return self

    @property
    def write_priority(self) -> int:
        """The BACnet priority this point is written and relinquished at (default 8)."""
        return self.priority if self.priority is not None else DEFAULT_BACNET_PRIORITY

    @property
    def api_unit(self) -> str | None:
        """The API's unit of this point (None for the gateway's own signals)."""
        if self.kind in (PointKind.heartbeat, PointKind.enable, PointKind.alive_counter):
            return None
        return api_unit(self.id)

    @property
    def api_unit_text(self) -> str:
        """The unit of the values the gateway reports and takes (for messages and the API)."""
        return self.api_unit or self.unit

    def _conversion(self) -> tuple[float, float]:
        """(a, b): API value = a · device value + b (:func:`unit_conversion`)."""
        to = self.api_unit
        if to is None and self.kind in (PointKind.measurement, PointKind.setpoint):
            # not an API name (``check`` against the building says so): its unit stands
            if self.unit:
                unit_conversion(self.unit, self.unit)
            return 1.0, 0.0
        return unit_conversion(self.unit or (to or ""), to)

    def _raw_of(self, value: float) -> float:
        a, b = self._conversion()
        return ((value - b) / a - self.offset) / self.scale

    def to_raw(self, value: float) -> float:
        """API value → raw value (unit converted back, integers rounded)."""
        r = self._raw_of(value)
        return float(round(r)) if is_integer(self.address.type) else r

    def to_eng(self, raw: float) -> float:
        """Raw value → the API's value: raw × scale + offset in the point's unit, converted."""
        a, b = self._conversion()
        return a * (raw * self.scale + self.offset) + b

    def tolerance(self, value: float) -> float:
        """The read-back tolerance at ``value`` [API unit]."""
        if self.readback_tolerance is not None:
            return self.readback_tolerance
        if is_integer(self.address.type):
            return abs(self.scale * self._conversion()[0]) * 1.0001
        return 1e-4 * max(1.0, abs(value))


class GatewayMapping(_Strict):
    """A whole mapping file."""

    version: Literal[1] = 1
    building: str | None = Field(default=None, description="the building description's name "
                                 "this file is made for (checked when given)")
    control_cycle_s: float | None = Field(
        default=None, gt=0, description="the controller's cycle [s]; set-point leases default "
        "to 1.5 cycles. Default: the building description's step (`ocp.ts_s`)")
    heartbeat_period_s: float = Field(default=5.0, gt=0, le=60,
                                      description="how often the heartbeat counter is written [s]")
    devices: list[Device] = Field(min_length=1)
    points: list[Point]

    @model_validator(mode="after")
    def _references(self) -> Self:
        problems: list[str] = []
        seen: set[str] = set()
        for i, d in enumerate(self.devices):
            if d.id in seen:
                problems.append(f"devices[{i}] {d.id!r}: duplicate device id")
            seen.add(d.id)
        devices = {d.id: d for d in self.devices}
        ids: set[str] = set()
        enables: dict[str, list[str]] = {}
        alive: dict[str, str] = {}
        objects: dict[tuple[str, str, int, str], str] = {}
        for i, p in enumerate(self.points):
            where = f"points[{i}] {p.id!r}"
            if p.id in ids:
                problems.append(f"{where}: duplicate point id")
            ids.add(p.id)
            dev = devices.get(p.device)
            if dev is None:
                problems.append(f"{where}: unknown device {p.device!r} (devices: "
                                f"{sorted(devices)})")
                continue
            want = _ADDRESS_OF[dev.protocol]
            if not isinstance(p.address, want):
                problems.append(f"{where}: device {dev.id!r} speaks {dev.protocol.value}, the "
                                f"address must be a {want.__name__}")
            if p.kind is PointKind.enable:
                enables.setdefault(p.device, []).append(p.id)
            if p.kind is PointKind.alive_counter:
                if p.device in alive:
                    problems.append(f"{where}: device {p.device!r} already has the alive "
                                    f"counter {alive[p.device]!r}")
                alive[p.device] = p.id
            if p.kind is PointKind.setpoint and p.fallback is Fallback.release and \
                    dev.protocol is not Protocol.bacnet_ip and p.release_value is None:
                problems.append(f"{where}: fallback release on a {dev.protocol.value} device "
                                f"needs release_value ({dev.protocol.value} has no relinquish)")
            if isinstance(p.address, BacnetAddress):
                if p.release_value is not None:
                    problems.append(f"{where}: release_value is for protocols without "
                                    f"relinquish; BACnet releases by writing NULL at the "
                                    f"point's priority")
                key = (p.device, p.address.object_type, p.address.instance, p.address.prop)
                if key in objects:
                    problems.append(f"{where}: {p.address.object_type} {p.address.instance} "
                                    f"{p.address.prop} is mapped already by {objects[key]!r}")
                objects.setdefault(key, p.id)
        problems += self._overlaps()
        by_id = {p.id: p for p in self.points}
        for i, p in enumerate(self.points):
            if p.kind is not PointKind.setpoint or p.fallback is not Fallback.clear_enable:
                continue
            where = f"points[{i}] {p.id!r}"
            if p.enable_point is not None:
                target = by_id.get(p.enable_point)
                if target is None or target.kind is not PointKind.enable:
                    problems.append(f"{where}: enable_point {p.enable_point!r} is not an "
                                    f"enable point")
            elif len(enables.get(p.device, [])) != 1:
                problems.append(f"{where}: fallback clear_enable needs an enable point on device "
                                f"{p.device!r} (found {len(enables.get(p.device, []))}) or "
                                f"enable_point")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def _overlaps(self) -> list[str]:
        """Points that share a field address: Modbus registers (or bits) per device and table,
        each value as wide as its type (a float32 takes two registers), the gateway's own
        heartbeat, enable and alive-counter points included; an OPC UA node mapped twice.
        Each problem names both entries."""
        problems: list[str] = []
        spans: dict[tuple[str, str], list[tuple[int, int, int]]] = {}
        nodes: dict[tuple[str, str], int] = {}
        for i, p in enumerate(self.points):
            a = p.address
            if isinstance(a, ModbusAddress):
                width = 1 if a.table in (ModbusTable.coil, ModbusTable.discrete) else \
                    register_count(a.type)
                spans.setdefault((p.device, a.table.value), []).append((a.reg, a.reg + width, i))
            elif isinstance(a, OpcuaAddress):
                key = (p.device, a.node_id)
                if key in nodes:
                    j = nodes[key]
                    problems.append(f"points[{i}] {p.id!r}: node {a.node_id} is mapped already "
                                    f"by points[{j}] {self.points[j].id!r}")
                nodes.setdefault(key, i)

        def span(table: str, lo: int, hi: int) -> str:
            return f"{table} {lo}" if hi - lo == 1 else f"{table} {lo}–{hi - 1}"

        for (_, table), entries in spans.items():
            entries.sort()
            reach: tuple[int, int, int] | None = None   # the entry that reaches furthest
            for lo, hi, i in entries:
                if reach is not None and lo < reach[1]:
                    j = reach[2]
                    p, q = self.points[i], self.points[j]
                    problems.append(f"points[{i}] {p.id!r}: {span(table, lo, hi)} "
                                    f"({p.address.type.value}) overlaps points[{j}] {q.id!r} at "
                                    f"{span(table, reach[0], reach[1])} "
                                    f"({q.address.type.value})")
                if reach is None or hi > reach[1]:
                    reach = (lo, hi, i)
        return problems

    # --- lookups -------------------------------------------------------------------------
    def device(self, device_id: str) -> Device:
        return next(d for d in self.devices if d.id == device_id)

    def point(self, point_id: str) -> Point:
        return next(p for p in self.points if p.id == point_id)

    def points_of(self, device_id: str) -> list[Point]:
        return [p for p in self.points if p.device == device_id]

    def of_kind(self, kind: PointKind) -> list[Point]:
        return [p for p in self.points if p.kind is kind]

    def lease_s(self, point: Point) -> float:
        """A set-point's lease [s]: its own, else 1.5 control cycles."""
        if point.lease_s is not None:
            return point.lease_s
        if self.control_cycle_s is None:
            raise MappingError(["control_cycle_s is not set and the mapping was not checked "
                                "against a building (whose step is the default)"], "mapping")
        return 1.5 * self.control_cycle_s

    def stale_after_s(self, point: Point) -> float:
        """When a point's value turns stale [s]: its own, else 3 scan periods of its device
        (a heartbeat, written not read: two heartbeat periods)."""
        if point.stale_after_s is not None:
            return point.stale_after_s
        if point.kind is PointKind.heartbeat:
            return 2.0 * self.heartbeat_period_s
        return 3.0 * self.device(point.device).scan_period_s

    def enable_point_of(self, point: Point) -> Point | None:
        """The enable point a clear_enable fallback clears."""
        if point.enable_point is not None:
            return self.point(point.enable_point)
        found = [p for p in self.points_of(point.device) if p.kind is PointKind.enable]
        return found[0] if len(found) == 1 else None


# --- the API's point names ---------------------------------------------------------------------
def zone_point(field: str, zone: str) -> str:
    return f"{field}[{zone}]"


def measurement_names(building: Building) -> tuple[list[str], list[str]]:
    """(required, optional) API measurement names for a building.

    Required: what ``Measurement`` carries. Optional as a group: ``delivered.*``, what the plant
    delivered over the last step (without it the controller's residual uses the planned inputs).
    """
    names = building.zone_names
    b_names = [names[i] for i in building.building_idx]
    s_names = [names[i] for i in building.server_idx]
    required = [zone_point("theta_degc", z) for z in names]
    required += ["e_bat_kwh", "theta_air_degc", "p_dem_kw"]
    required += [zone_point("p_server_kw", z) for z in s_names]
    required += ["p_pv_kw"]
    delivered = [zone_point("delivered.q_heat_kw", z) for z in b_names]
    delivered += [zone_point("delivered.q_cool_kw", z) for z in names]
    delivered += ["delivered.p_bat_kw", "delivered.p_chp_kw", "delivered.q_rad_kw",
                  "delivered.p_grid_kw"]
    return required, delivered


def setpoint_bounds(building: Building) -> dict[str, tuple[float, float]]:
    """API set-point names and the plant's bounds [kW] (``q_rad_kw`` is optional: the gateway
    derives it as max(Σ Q_heat − P_chp/c_cur, 0) when it is mapped)."""
    names = building.zone_names
    p = building.plant
    out = {zone_point("q_heat_kw", names[i]): (0.0, building.zones[i].q_heat_max_kw)
           for i in building.building_idx}
    out |= {zone_point("q_cool_kw", z.name): (-z.q_cool_max_kw, 0.0) for z in building.zones}
    out["p_bat_kw"] = (-p.p_bat_max_kw, p.p_bat_max_kw)
    out["p_chp_kw"] = (0.0, p.p_chp_max_kw)
    out["q_rad_kw"] = (0.0, p.q_rad_max_kw)
    return out


OPTIONAL_SETPOINTS = frozenset({"q_rad_kw"})


def check_against_building(mapping: GatewayMapping, building: Building) -> list[str]:
    """Problems of a valid mapping for this building: unknown API names, limits wider than the
    plant's bounds, and any point the controller needs that nothing maps."""
    problems: list[str] = []
    if mapping.building is not None and mapping.building != building.name:
        problems.append(f"building: the file is for {mapping.building!r}, the building "
                        f"description is {building.name!r}")
    required, delivered = measurement_names(building)
    bounds = setpoint_bounds(building)
    known_meas = set(required) | set(delivered)
    for i, p in enumerate(mapping.points):
        where = f"points[{i}] {p.id!r}"
        if p.kind is PointKind.measurement and p.id not in known_meas:
            problems.append(f"{where}: not a measurement of the gateway API (e.g. "
                            f"{required[0]!r}, {delivered[0]!r})")
        if p.kind is PointKind.setpoint:
            if p.id not in bounds:
                problems.append(f"{where}: not a set-point of the gateway API (e.g. "
                                f"{next(iter(bounds))!r})")
            elif p.limits is not None:
                lo, hi = bounds[p.id]
                if p.limits[0] < lo - 1e-9 or p.limits[1] > hi + 1e-9:
                    problems.append(f"{where}: limits {list(p.limits)} are wider than the "
                                    f"plant's bounds [{lo:g}, {hi:g}]")
    mapped = {p.id for p in mapping.points if p.kind in (PointKind.measurement,
                                                           PointKind.setpoint)}
    for name in required:
        if name not in mapped:
            problems.append(f"measurement {name!r}: the controller needs it and nothing maps it")
    some_delivered = [n for n in delivered if n in mapped]
    if some_delivered:
        for name in delivered:
            if name not in mapped:
                problems.append(f"measurement {name!r}: delivered values are mapped as a group "
                                f"and this one is missing")
    for name in bounds:
        if name not in mapped and name not in OPTIONAL_SETPOINTS:
            problems.append(f"setpoint {name!r}: the controller writes it and nothing maps it")
    return problems


def _format_errors(exc: ValidationError, data: Any) -> list[str]:
    out: list[str] = []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        where = ""
        if len(loc) >= 2 and loc[0] in ("points", "devices") and isinstance(loc[1], int):
            entries = data.get(loc[0]) if isinstance(data, dict) else None
            ident = None
            if isinstance(entries, list) and loc[1] < len(entries) and \
                    isinstance(entries[loc[1]], dict):
                ident = entries[loc[1]].get("id")
            where = f"{loc[0]}[{loc[1]}]" + (f" {ident!r}" if ident is not None else "")
            rest = [str(x) for x in loc[2:] if not str(x).endswith("Address")]
            if rest:
                where += " " + ".".join(rest)
        elif loc:
            where = ".".join(str(x) for x in loc)
        msg = str(err.get("msg", "")).removeprefix("Value error, ")
        out.append(f"{where}: {msg}" if where else msg)
    # one message per entry and text (the address union reports each alternative)
    return list(dict.fromkeys(out))


DRAFT_KEY = "draft"
"""The top-level block of a draft mapping (:mod:`shared.fieldmap.draft`) while it is not complete."""


def draft_problem(data: Any) -> str | None:
    """The message for a file that is still a draft (has the ``draft:`` block), else None."""
    if not isinstance(data, dict) or DRAFT_KEY not in data:
        return None
    block = data.get(DRAFT_KEY)
    unmapped = block.get("unmapped", []) if isinstance(block, dict) else []
    unmapped = unmapped if isinstance(unmapped, list) else []
    shown = ", ".join(str(u) for u in unmapped[:8]) + (", …" if len(unmapped) > 8 else "")
    return (f"draft: this is a draft from `ems gateway discover`, not yet complete — "
            f"{len(unmapped)} API point(s) still unmapped" + (f" ({shown})" if shown else "")
            + "; map them under points: and delete the draft: block")


def without_draft(data: Any) -> Any:
    if isinstance(data, dict) and DRAFT_KEY in data:
        return {k: v for k, v in data.items() if k != DRAFT_KEY}
    return data


def parse_mapping(data: Any, building: Building | None = None,
                  source: str = "mapping") -> GatewayMapping:
    """Validate parsed YAML; with ``building``, also :func:`check_against_building`. A draft
    from ``ems gateway discover`` (``shared.fieldmap.draft``) is refused as one, first."""
    draft = draft_problem(data)
    if draft is not None:
        problems = [draft]
        try:
            GatewayMapping.model_validate(without_draft(data))
        except ValidationError as exc:
            problems += _format_errors(exc, data)
        raise MappingError(problems, source)
    try:
        mapping = GatewayMapping.model_validate(data)
    except ValidationError as exc:
        raise MappingError(_format_errors(exc, data), source) from None
    if building is not None:
        problems = check_against_building(mapping, building)
        if problems:
            raise MappingError(problems, source)
        mapping = with_building_cycle(mapping, building)
    return mapping


def with_building_cycle(mapping: GatewayMapping, building: Building) -> GatewayMapping:
    """The mapping with its control cycle defaulted to the building's step."""
    if mapping.control_cycle_s is not None:
        return mapping
    return mapping.model_copy(update={"control_cycle_s": float(building.ocp.ts_s)})


def file_problems(mapping: GatewayMapping) -> list[str]:
    """The files a mapping names (OPC UA client certificate and key, the pinned server
    certificate) that this machine cannot read: missing, not a file, or not readable by this
    process. Relative paths are taken from the working directory, as the driver opens them."""
    problems: list[str] = []
    for i, d in enumerate(mapping.devices):
        for name in ("certificate", "private_key", "server_certificate", "password_file"):
            path = getattr(d, name)
            if path is None:
                continue
            where = f"devices[{i}] {d.id!r} {name}"
            if not path.exists():
                problems.append(f"{where}: {str(path)!r} does not exist")
            elif not path.is_file():
                problems.append(f"{where}: {str(path)!r} is not a file")
            else:
                try:
                    with path.open("rb") as fh:
                        fh.read(1)
                except OSError as exc:
                    problems.append(f"{where}: {str(path)!r} cannot be read by this process "
                                    f"({exc.strerror})")
    return problems


def load_mapping(path: str | Path, building: Building | None = None, *,
                 check_files: bool = False) -> GatewayMapping:
    """Read, validate and check a mapping file; :class:`MappingError` names each bad entry.

    ``check_files``: also that the certificate and key files it names can be read here
    (:func:`file_problems`; the gateway and ``check`` do, a virtual building serving the same
    file elsewhere need not)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise MappingError([f"cannot read the file: {exc.strerror}"], str(path)) from None
    except yaml.YAMLError as exc:
        raise MappingError([f"not valid YAML: {exc}"], str(path)) from None
    mapping = parse_mapping(data, building, str(path))
    if check_files:
        problems = file_problems(mapping)
        if problems:
            raise MappingError(problems, str(path))
    return mapping


def json_schema() -> dict[str, Any]:
    """The mapping file's JSON schema (committed as ``shared/data/gateway-points.schema.json``)."""
    schema = GatewayMapping.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "resEMS gateway point mapping"
    return schema


def json_schema_text() -> str:
    return json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"


# --- the Modbus register codec ------------------------------------------------------------------
def encode_registers(raw: float, data_type: DataType, byte_order: Order = Order.big,
                     word_order: Order = Order.big) -> list[int]:
    """A raw value as 16-bit registers (word and byte order as the device uses them)."""
    n, lo, hi, code = _TYPE_INFO[data_type]
    if data_type is DataType.bool:
        return [1 if raw else 0]
    if is_integer(data_type):
        iv = round(raw)
        if not lo <= iv <= hi:
            raise ValueError(f"raw value {raw} does not fit {data_type}")
        blob = struct.pack(">" + code, iv)
    else:
        blob = struct.pack(">" + code, raw)
    words = [blob[2 * i:2 * i + 2] for i in range(n)]
    if word_order is Order.little:
        words.reverse()
    if byte_order is Order.little:
        words = [w[::-1] for w in words]
    return [int.from_bytes(w, "big") for w in words]


def decode_registers(registers: list[int], data_type: DataType, byte_order: Order = Order.big,
                     word_order: Order = Order.big) -> float:
    """16-bit registers as a raw value (inverse of :func:`encode_registers`)."""
    n, _, _, code = _TYPE_INFO[data_type]
    if len(registers) != n:
        raise ValueError(f"{data_type} takes {n} registers, got {len(registers)}")
    if data_type is DataType.bool:
        return 1.0 if registers[0] else 0.0
    words = [int(r).to_bytes(2, "big") for r in registers]
    if byte_order is Order.little:
        words = [w[::-1] for w in words]
    if word_order is Order.little:
        words.reverse()
    return float(struct.unpack(">" + code, b"".join(words))[0])


def main(argv: list[str] | None = None) -> int:
    """``python -m services.gateway.mapping schema`` prints the JSON schema;
    ``… check FILE [--building B]`` validates a mapping file against a building description
    (exit 0 when valid, 2 with every problem otherwise)."""
    import argparse
    import sys

    from shared.building import load_building

    ap = argparse.ArgumentParser(prog="python -m services.gateway.mapping",
                                 description="the gateway's point-mapping files")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("schema", help="print the JSON schema of a mapping file")
    check = sub.add_parser("check", help="validate a mapping file")
    check.add_argument("file", type=Path)
    check.add_argument("--building", type=Path, default=None,
                       help="building description (default: the shipped one)")
    args = ap.parse_args(argv)
    if args.cmd == "schema":
        sys.stdout.write(json_schema_text())
        return 0
    try:
        m = load_mapping(args.file, load_building(args.building), check_files=True)
    except MappingError as exc:
        for problem in exc.problems:
            print(f"{args.file}: {problem}", file=sys.stderr)
        return 2
    kinds = {k.value: len(m.of_kind(k)) for k in PointKind}
    print(f"{args.file}: valid — {len(m.devices)} device(s), {len(m.points)} points {kinds}")
    return 0


if __name__ == "__main__":   # pragma: no cover
    raise SystemExit(main())
