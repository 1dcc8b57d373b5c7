"""`ems up` process management with tiny real uvicorn processes (no other service needed)."""

from __future__ import annotations

import json
import socket
import stat
from pathlib import Path

import httpx
import pytest

from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc

HERE = Path(__file__).parent
ENV = {"PYTHONPATH": str(HERE)}
pytestmark = pytest.mark.timeout(120)


def _specs(factories: list[str]) -> list[proc.ServiceSpec]:
    names = list(proc.SERVICE_ORDER)[: len(factories)]
    return [proc.ServiceSpec(n, f"orch_fake_app:{f}", p)
            for n, f, p in zip(names, factories, proc.free_ports(len(factories)), strict=True)]


def _settings(tmp_path: Path, **kw: object) -> OrchestratorSettings:
    return OrchestratorSettings(data_dir=tmp_path / "var", ready_timeout_s=30, stop_timeout_s=5,
                                **kw)


def test_start_status_stop(tmp_path: Path) -> None:
    specs = _specs([f"create_{n}" for n in proc.SERVICE_ORDER])
    handles = proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)
    try:
        state = json.loads(handles.state_file.read_text())
        # the state may hold a database password; the token is in the token file, not in it
        assert stat.S_IMODE(handles.state_file.stat().st_mode) == 0o600
        assert handles.api_token not in handles.state_file.read_text()
        assert handles.token_file == (tmp_path / "var" / proc.TOKEN_FILE_NAME).resolve()
        assert stat.S_IMODE(handles.token_file.stat().st_mode) == 0o600
        assert set(state["services"]) == set(proc.SERVICE_ORDER)
        assert len(handles.api_token) >= 32
        # every service got the stack's settings through EMS_* only: the token file's path,
        # not the token (issue 26: a rotation reaches it; it survives any restart)
        for spec in specs:
            seen = httpx.get(f"{handles.url(spec.name)}/settings").json()
            assert seen["api_token"] is None
            assert seen["api_token_file"] == str(handles.token_file)
            assert Path(seen["data_dir"]) == (tmp_path / "var").resolve()
            for other in specs:
                assert seen[f"{other.name}_url"] == f"http://127.0.0.1:{other.port}"
            expected_db = handles.database_url if spec.name == "datastore" else None
            assert seen["database_url"] == expected_db
        assert handles.database_url.startswith("sqlite:///")
        # the token guards writes
        url = handles.url("twin")
        assert httpx.post(f"{url}/write").status_code == 401
        auth = {"Authorization": f"Bearer {handles.api_token}"}
        assert httpx.post(f"{url}/write", headers=auth).status_code == 200
        # another shell: read the state file, ask for the status
        other = proc.load_handles(tmp_path / "var")
        status = proc.service_status(other)
        assert [s.name for s in status] == list(proc.SERVICE_ORDER)
        assert all(s.alive and s.healthy and s.ready for s in status)
        # refuses to start twice
        with pytest.raises(proc.AlreadyRunning, match="ems down"):
            proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)
        # kill one and bring it back on the same port
        proc.kill_service(handles, "estimator")
        assert not handles.services["estimator"].alive()
        assert [s.ready for s in proc.service_status(other)][1] is False
        proc.restart_service(handles, "estimator", _settings(tmp_path))
        assert httpx.get(f"{handles.url('estimator')}/ready").json()["ready"] is True
    finally:
        outcome = proc.stop_services(proc.load_handles(tmp_path / "var") or handles, timeout_s=5)
    assert set(outcome.values()) == {"terminated"}
    assert not any(p.alive() for p in handles.services.values())
    assert not handles.state_file.exists()
    assert "Uvicorn running" in handles.services["twin"].log_file.read_text()


def test_stale_state_file_is_replaced(tmp_path: Path) -> None:
    specs = _specs(["create_datastore"])
    first = proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)
    proc.kill_service(first, "datastore")  # dies without `ems down`: the state file stays
    assert first.state_file.exists()
    second = proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)
    try:
        assert second.api_token == first.api_token  # issue 26: the token survives a new start
        assert second.services["datastore"].pid != first.services["datastore"].pid
    finally:
        proc.stop_services(second)


def test_a_taken_port_is_refused(tmp_path: Path) -> None:
    specs = _specs(["create_datastore"])
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", specs[0].port))
        busy.listen()
        with pytest.raises(proc.AlreadyRunning, match="ports in use"):
            proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)


def test_not_ready_times_out_naming_the_log(tmp_path: Path) -> None:
    specs = _specs(["create_datastore", "create_never_ready"])
    settings = OrchestratorSettings(data_dir=tmp_path / "var", ready_timeout_s=4)
    with pytest.raises(proc.ServiceStartError, match=r"estimator was not ready.*dependency") as e:
        proc.start_services(settings, specs=specs, extra_env=ENV)
    assert "estimator.log" in str(e.value)
    # nothing is left running, no state remains
    assert not (tmp_path / "var" / proc.STATE_FILE_NAME).exists()
    for spec in specs:
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"http://127.0.0.1:{spec.port}/health", timeout=1)


def test_a_crashing_service_fails_fast_with_its_log(tmp_path: Path) -> None:
    specs = _specs(["create_broken"])
    with pytest.raises(proc.ServiceStartError, match="broken on purpose") as e:
        proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)
    assert "exited during start" in str(e.value)


def test_shell_settings_pass_but_the_stacks_win(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("EMS_DATASTORE_URL", "http://stale.example:1")
    monkeypatch.setenv("EMS_MAX_BODY_BYTES", "4096")
    specs = _specs(["create_datastore"])
    with proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV) as handles:
        seen = httpx.get(f"{handles.url('datastore')}/settings").json()
        big = httpx.post(f"{handles.url('datastore')}/write", content=b"x" * 5000,
                         headers={"Authorization": f"Bearer {handles.api_token}"})
    assert seen["datastore_url"] == handles.url("datastore")  # ems up's value, not the shell's
    assert big.status_code == 413  # the exported EMS_MAX_BODY_BYTES reached the service
