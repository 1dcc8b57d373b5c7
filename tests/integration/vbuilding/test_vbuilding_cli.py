"""`ems vbuilding` as a process: its state file, the mapping it writes, the control API."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import httpx
import pytest

from services.orchestrator.stack.processes import free_ports
from shared.building import load_building
from shared.fieldmap.mapping import load_mapping


@pytest.mark.slow
def test_vbuilding_process_serves_and_takes_faults(tmp_path):
    port, control = free_ports(2)
    state, mapping = tmp_path / "vb.json", tmp_path / "mapping.yaml"
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_CLOCK_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "vbuilding", "--protocol", "modbus",
         "--engine", "fake", "--speed", "1800", "--port", str(port), "--control-port",
         str(control), "--mapping-out", str(mapping), "--state-file", str(state),
         "--data-dir", str(tmp_path), "--start", "2023-02-01T00:00:00Z"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while not state.exists():
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.monotonic() < deadline
            time.sleep(0.2)
        info = json.loads(state.read_text())
        assert info["port"] == port and info["clock_env"]["EMS_CLOCK_SPEED"] == "1800.0"
        m = load_mapping(mapping, load_building())
        assert m.devices[0].port == port and m.control_cycle_s == pytest.approx(1.0)
        url = f"http://127.0.0.1:{control}"
        deadline = time.monotonic() + 60
        while True:
            try:
                s = httpx.get(url + "/state", timeout=10).json()
                break
            except httpx.HTTPError:
                assert time.monotonic() < deadline
                time.sleep(0.2)
        assert s["protocol"] == "modbus_tcp" and s["mode"] == "local" and s["fault"] == "none"
        deadline = time.monotonic() + 60          # one step is a wall second at 1800×
        while httpx.get(url + "/state", timeout=10).json()["step"] < 1:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        r = httpx.post(url + "/fault", json={"fault": "hang"}, timeout=10)
        assert r.status_code == 200 and r.json()["fault"] == "hang"
        assert httpx.post(url + "/fault", json={"fault": "melt"}, timeout=10).status_code == 422
        assert httpx.get(url + "/state", timeout=10).json()["fault"] == "hang"   # unchanged
        steps = httpx.get(url + "/steps", params={"since": 0}, timeout=10).json()
        assert steps and all(x["mode"] == "local" for x in steps)
        assert httpx.post(url + "/shutdown", timeout=10).status_code == 202
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.mark.slow
def test_vbuilding_serves_a_secure_opcua_endpoint_the_gateway_reads(tmp_path):
    """``--opcua-security sign_and_encrypt`` with certificates made in the data directory: the
    mapping written for the gateway pins the building's certificate and names the gateway's
    client pair; the gateway's driver reads every measurement with it."""
    import asyncio

    from services.gateway.drivers.opcua import OpcuaDriver
    from shared.fieldmap.mapping import OpcuaSecurityMode, PointKind

    port, = free_ports(1)
    state, mapping = tmp_path / "vb.json", tmp_path / "mapping.yaml"
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_CLOCK_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "vbuilding", "--protocol", "opcua",
         "--opcua-security", "sign_and_encrypt", "--engine", "fake", "--speed", "60",
         "--port", str(port), "--mapping-out", str(mapping), "--state-file", str(state),
         "--data-dir", str(tmp_path), "--start", "2023-02-01T00:00:00Z"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not state.exists():
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.monotonic() < deadline
            time.sleep(0.2)
        m = load_mapping(mapping, load_building(), check_files=True)
        d = m.devices[0]
        pki = tmp_path / "vbuilding" / "opcua-pki"
        assert d.security_mode is OpcuaSecurityMode.sign_and_encrypt
        assert d.server_certificate == pki / "vbuilding-cert.der"
        assert d.certificate == pki / "gateway-cert.der"

        async def read() -> dict:
            drv = OpcuaDriver(d)
            await drv.connect()
            try:
                return await drv.read_many(m.of_kind(PointKind.measurement))
            finally:
                await drv.close()

        got = asyncio.run(read())
        assert got and all(r.error is None and r.value is not None for r in got.values())
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.mark.parametrize("args, option", [
    (["--protocol", "modbus", "--opcua-security", "sign"], "--opcua-security"),
    (["--protocol", "opcua", "--opcua-security", "encrypt"], "--opcua-security"),
    (["--protocol", "opcua", "--opcua-security", "sign", "--opcua-cert", "c.der"],
     "--opcua-cert/--opcua-key"),
    (["--protocol", "opcua", "--opcua-cert", "c.der", "--opcua-key", "k.pem"], "--opcua-cert"),
])
def test_vbuilding_refuses_bad_security_options_in_one_line(tmp_path, args, option):
    r = subprocess.run([sys.executable, "-m", "services.cli", "vbuilding", *args,
                        "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0], r.stderr
