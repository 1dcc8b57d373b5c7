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
