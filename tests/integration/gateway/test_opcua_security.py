"""The OPC UA driver with message security: Basic256Sha256 SignAndEncrypt against an asyncua
server that offers nothing else (client and server certificates made in the test)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from cryptography.x509.oid import ExtendedKeyUsageOID

from services.gateway.drivers.base import DeviceUnavailable
from services.gateway.drivers.opcua import OpcuaDriver
from services.gateway.mapping import parse_mapping
from services.orchestrator.processes import free_ports

pytestmark = pytest.mark.slow


def _mapping(port: int, tmp: Path, mode: str) -> dict:
    device: dict = {"id": "plc", "protocol": "opcua", "port": port,
                    "endpoint": f"opc.tcp://127.0.0.1:{port}/secure/", "timeout_s": 1.0,
                    "retries": 0, "security_mode": mode}
    if mode != "none":
        device |= {"certificate": str(tmp / "client.der"),
                   "private_key": str(tmp / "client.pem")}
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
            plain = parse_mapping(_mapping(port, tmp_path, "none"))
            with pytest.raises(DeviceUnavailable):
                drv2 = OpcuaDriver(plain.devices[0])
                await drv2.connect()
                await drv2.read_many(plain.points)
            assert await theta.read_value() == 21.25
        finally:
            await server.stop()

    asyncio.run(main())


def test_security_needs_certificate_and_key(tmp_path: Path) -> None:
    data = _mapping(4840, tmp_path, "sign")
    del data["devices"][0]["private_key"]
    from services.gateway.mapping import MappingError

    with pytest.raises(MappingError, match="security mode sign needs certificate and private_key"):
        parse_mapping(data)
