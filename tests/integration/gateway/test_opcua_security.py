"""The OPC UA driver with message security: Basic256Sha256 SignAndEncrypt against an asyncua
server that offers nothing else (client and server certificates made in the test); the
server's certificate pinned (a wrong pin named as such) or trusted only when said so; a
username and password identity (issue 29, defect 8)."""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

import pytest
from cryptography.x509.oid import ExtendedKeyUsageOID

from services.gateway.drivers.base import DeviceUnavailable, DriverError
from services.gateway.drivers.opcua import OpcuaDriver
from services.orchestrator.stack.processes import free_ports
from shared.fieldmap.mapping import parse_mapping

pytestmark = pytest.mark.slow


def _mapping(port: int, tmp: Path, mode: str, **extra: object) -> dict:
    device: dict = {"id": "plc", "protocol": "opcua", "port": port,
                    "endpoint": f"opc.tcp://127.0.0.1:{port}/secure/", "timeout_s": 1.0,
                    "retries": 0, "security_mode": mode}
    if mode != "none":
        device |= {"certificate": str(tmp / "client.der"),
                   "private_key": str(tmp / "client.pem")}
        if "server_certificate" not in extra:
            device["trust_any_server"] = True
    device |= extra
    return {"devices": [device], "points": [
        {"id": "theta", "device": "plc", "kind": "measurement",
         "address": {"node_id": "ns=2;s=theta", "type": "float64"}},
        {"id": "hb", "device": "plc", "kind": "heartbeat",
         "address": {"node_id": "ns=2;s=hb", "type": "uint16"}}]}


def test_sign_and_encrypt(tmp_path: Path) -> None:
    from asyncua import Server, ua
    from asyncua.crypto.cert_gen import setup_self_signed_certificate

    async def main() -> None:
        await setup_self_signed_certificate(
            tmp_path / "server.pem", tmp_path / "server.der", "urn:resems:test:server",
            "127.0.0.1", [ExtendedKeyUsageOID.SERVER_AUTH], {"commonName": "server"})
        await setup_self_signed_certificate(   # what an impostor, or a stale pin, holds
            tmp_path / "other.pem", tmp_path / "other.der", "urn:resems:test:other",
            "127.0.0.1", [ExtendedKeyUsageOID.SERVER_AUTH], {"commonName": "other"})
        await setup_self_signed_certificate(
            tmp_path / "client.pem", tmp_path / "client.der", "urn:freeopcua:client",
            "127.0.0.1", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "client"})
        port = free_ports(1)[0]
        server = Server()
        await server.init()
        server.set_endpoint(f"opc.tcp://127.0.0.1:{port}/secure/")
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        await server.load_certificate(str(tmp_path / "server.der"))
        await server.load_private_key(str(tmp_path / "server.pem"))
        idx = await server.register_namespace("urn:resems:building")
        theta = await server.nodes.objects.add_variable(ua.NodeId.from_string("ns=2;s=theta"),
                                                        ua.QualifiedName("theta", idx), 21.25)
        hb = await server.nodes.objects.add_variable(
            ua.NodeId.from_string("ns=2;s=hb"), ua.QualifiedName("hb", idx),
            ua.Variant(0, ua.VariantType.UInt16))
        await hb.set_writable()
        await server.start()
        try:
            secure = parse_mapping(_mapping(port, tmp_path, "sign_and_encrypt"))
            drv = OpcuaDriver(secure.devices[0])
            await drv.connect()
            got = await drv.read_many(secure.points)
            assert got["theta"].value == 21.25
            await drv.write(secure.point("hb"), 7)
            assert await hb.read_value() == 7
            assert (await hb.read_data_value()).Value.VariantType is ua.VariantType.UInt16
            await drv.close()
            # the right certificate pinned: connects; a wrong one: said so, at once
            pinned = parse_mapping(_mapping(port, tmp_path, "sign_and_encrypt",
                                            server_certificate=str(tmp_path / "server.der")))
            drv = OpcuaDriver(pinned.devices[0])
            await drv.connect()
            assert (await drv.read_many(pinned.points))["theta"].value == 21.25
            await drv.close()
            wrong = parse_mapping(_mapping(port, tmp_path, "sign_and_encrypt",
                                           server_certificate=str(tmp_path / "other.der")))
            drv = OpcuaDriver(wrong.devices[0])
            t0 = time.monotonic()
            with pytest.raises(DeviceUnavailable,
                               match="the server's certificate does not match the pinned one"):
                await drv.connect()
            assert time.monotonic() - t0 < drv.call_timeout_s     # not a timeout
            plain = parse_mapping(_mapping(port, tmp_path, "none"))
            with pytest.raises(DeviceUnavailable):
                drv2 = OpcuaDriver(plain.devices[0])
                await drv2.connect()
                await drv2.read_many(plain.points)
            assert await theta.read_value() == 21.25
        finally:
            await server.stop()

    asyncio.run(main())


def test_trust_any_server_is_logged_as_a_warning(tmp_path: Path,
                                                caplog: pytest.LogCaptureFixture) -> None:
    m = parse_mapping(_mapping(1, tmp_path, "sign"))
    assert m.devices[0].trust_any_server
    drv = OpcuaDriver(m.devices[0])
    assert drv.health().extra["trust_any_server"] == 1

    async def main() -> None:
        with caplog.at_level(logging.WARNING, logger="resems.gateway"),  \
                pytest.raises(DeviceUnavailable):
            await drv.connect()           # nothing listens at port 1
    asyncio.run(main())
    assert any("NOT checked" in r.getMessage() for r in caplog.records)


def test_username_and_password(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from asyncua import Server, ua
    from asyncua.crypto.permission_rules import User, UserRole
    from asyncua.server.user_managers import UserManager

    secret = "s3cret-Pa55word"

    class OneUser(UserManager):
        def get_user(self, iserver, username=None, password=None, certificate=None):
            return User(role=UserRole.User, name=username) \
                if (username, password) == ("ems", secret) else None

    async def main() -> None:
        port = free_ports(1)[0]
        server = Server(user_manager=OneUser())
        await server.init()
        server.set_endpoint(f"opc.tcp://127.0.0.1:{port}/secure/")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        server.set_security_IDs(["Username"])
        idx = await server.register_namespace("urn:resems:building")
        await server.nodes.objects.add_variable(ua.NodeId.from_string("ns=2;s=theta"),
                                                ua.QualifiedName("theta", idx), 19.5)
        await server.start()
        try:
            (tmp_path / "pw").write_text(secret + "\n")
            from_file = parse_mapping(_mapping(port, tmp_path, "none", username="ems",
                                               password_file=str(tmp_path / "pw")))
            drv = OpcuaDriver(from_file.devices[0])
            await drv.connect()
            assert (await drv.read_many(from_file.points[:1]))["theta"].value == 19.5
            await drv.close()
            from_settings = parse_mapping(_mapping(port, tmp_path, "none", username="ems"))
            drv = OpcuaDriver(from_settings.devices[0], password=secret)
            await drv.connect()
            await drv.close()
            wrong = OpcuaDriver(from_settings.devices[0], password="not-it")
            with pytest.raises(DeviceUnavailable):
                await wrong.connect()
            with pytest.raises(DriverError, match="user 'ems' has no password"):
                OpcuaDriver(from_settings.devices[0])
        finally:
            await server.stop()

    with caplog.at_level(logging.DEBUG):
        asyncio.run(main())
    assert not [r for r in caplog.records if secret in r.getMessage()]   # never logged
    assert secret not in repr(parse_mapping(_mapping(1, tmp_path, "none", username="ems",
                                                     password=secret)))


def test_a_secure_device_needs_a_pin_or_trust_any_server(tmp_path: Path) -> None:
    from shared.fieldmap.mapping import MappingError

    data = _mapping(4840, tmp_path, "sign")
    del data["devices"][0]["trust_any_server"]
    with pytest.raises(MappingError, match="would accept any server's certificate: pin it"):
        parse_mapping(data)
    with pytest.raises(MappingError, match="a password needs its username"):
        parse_mapping(_mapping(4840, tmp_path, "none", password="x"))


def test_security_needs_certificate_and_key(tmp_path: Path) -> None:
    data = _mapping(4840, tmp_path, "sign")
    del data["devices"][0]["private_key"]
    from shared.fieldmap.mapping import MappingError

    with pytest.raises(MappingError, match="security mode sign needs certificate and private_key"):
        parse_mapping(data)
