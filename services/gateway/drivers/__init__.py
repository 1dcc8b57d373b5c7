"""Field drivers behind one async interface (:mod:`services.gateway.drivers.base`)."""

from __future__ import annotations

from services.gateway.drivers.base import (
    DeviceUnavailable,
    Driver,
    DriverError,
    DriverHealth,
    PointRefused,
    RawReading,
)
from shared.clock import SiteClock
from shared.fieldmap.mapping import Device, Protocol

__all__ = ["DeviceUnavailable", "Driver", "DriverError", "DriverHealth", "PointRefused",
           "RawReading", "make_driver"]


def make_driver(device: Device, *, opcua_password: str | None = None,
                clock: SiteClock | None = None) -> Driver:
    """The driver for a device's protocol (``opcua_password``: the password of an OPC UA
    device with a username and none of its own in the mapping; ``clock``: the site clock its
    OPC UA server stamps values with, real time if none)."""
    if device.protocol is Protocol.modbus_tcp:
        from services.gateway.drivers.modbus import ModbusTcpDriver

        return ModbusTcpDriver(device)
    if device.protocol is Protocol.opcua:
        from services.gateway.drivers.opcua import OpcuaDriver

        return OpcuaDriver(device, password=opcua_password, clock=clock)
    if device.protocol is Protocol.bacnet_ip:
        from services.gateway.drivers.bacnet import BacnetDriver

        return BacnetDriver(device)
    raise DriverError(f"device {device.id!r}: no {device.protocol.value} driver in this build")
