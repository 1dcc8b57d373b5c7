"""`ems status/env/down/report` from "another shell" (the state file), and the real services."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
import typer
from typer.testing import CliRunner

from services.orchestrator.cli.main import register
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.errors import Unavailable
from shared.schemas.datastore import RunCreate

HERE = Path(__file__).parent
ENV = {"PYTHONPATH": str(HERE)}
pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def cli() -> tuple[CliRunner, typer.Typer]:
    app = typer.Typer()
    register(app)
    return CliRunner(), app


def _nowhere() -> dict[str, str]:
    return {f"{n}_url": f"http://127.0.0.1:{p}"
            for n, p in zip(proc.SERVICE_ORDER, proc.free_ports(4), strict=True)}


def test_status_env_down_from_another_shell(tmp_path: Path, cli) -> None:
    runner, app = cli
    data = tmp_path / "var"
    specs = [proc.ServiceSpec(n, f"orch_fake_app:create_{n}", p)
             for n, p in zip(proc.SERVICE_ORDER, proc.free_ports(4), strict=True)]
    handles = proc.start_services(OrchestratorSettings(data_dir=data, ready_timeout_s=30),
                                  specs=specs, extra_env=ENV)
    try:
        res = runner.invoke(app, ["status", "--data-dir", str(data)], env={"COLUMNS": "200"})
        assert res.exit_code == 0, res.output
        for name in proc.SERVICE_ORDER:
            assert name in res.output
        res = runner.invoke(app, ["env", "--data-dir", str(data)])
        assert f"export EMS_API_TOKEN={handles.api_token}" in res.output
        assert f"export EMS_TWIN_URL={handles.url('twin')}" in res.output

        stack = proc.connect_or_start(OrchestratorSettings(data_dir=data, **_nowhere()))
        assert not stack.started and stack.api_token == handles.api_token
        assert stack.urls.twin_url == handles.url("twin")
        stack.close()  # not ours: keeps running
        assert handles.services["twin"].alive()

        proc.kill_service(handles, "twin")
        res = runner.invoke(app, ["status", "--data-dir", str(data)], env={"COLUMNS": "200"})
        assert res.exit_code == 1 and "process not running" in res.output
    finally:
        res = runner.invoke(app, ["down", "--data-dir", str(data)])
    assert res.exit_code == 0
    assert "twin: not running" in res.output and "datastore: terminated" in res.output
    res = runner.invoke(app, ["status", "--data-dir", str(data)])
    assert res.exit_code == 3


def test_connect_without_services_and_without_start(tmp_path: Path) -> None:
    with pytest.raises(Unavailable, match="ems up"):
        proc.connect_or_start(OrchestratorSettings(data_dir=tmp_path, **_nowhere()), start=False)


def test_connect_to_configured_services_that_authenticate_reads(tmp_path: Path) -> None:
    """docker-compose's orchestrator: no ems-up.json, the services at EMS_*_URL, whose /ready
    needs a token. The probe asks with the configured token, so the running services are
    used; asked without one it saw 401, took them for absent and would start its own."""
    with proc.start_services(OrchestratorSettings(data_dir=tmp_path / "stack",
                                                  ready_timeout_s=60)) as handles:
        urls = {f"{n}_url": handles.url(n) for n in proc.SERVICE_ORDER}
        with httpx.Client() as http:   # reads are authenticated: the probe needs the token
            assert http.get(f"{handles.url('twin')}/ready").status_code == 401
        settings = OrchestratorSettings(data_dir=tmp_path / "client",
                                        api_token=handles.api_token, **urls)
        stack = proc.connect_or_start(settings, start=False)
        assert not stack.started and stack.urls.datastore_url == handles.url("datastore")
        stack.close()
        with pytest.raises(Unavailable, match="ems up"):   # a wrong token finds nothing
            proc.connect_or_start(settings.model_copy(update={"api_token": "x" * 40}),
                                  start=False)


def test_report_command_reads_the_datastore_alone(tmp_path: Path, cli) -> None:
    from orchestrator_records import make_records

    runner, app = cli
    data = tmp_path / "var"
    building = load_building()
    spec = proc.ServiceSpec.default("datastore", proc.free_ports(1)[0])
    with proc.start_services(OrchestratorSettings(data_dir=data, ready_timeout_s=60),
                             specs=[spec]) as handles:
        with DatastoreClient(handles.url("datastore"), token=handles.api_token) as client:
            for sc in ("S0", "S1"):
                client.create_run(RunCreate(run_id=f"{sc}-2023", scenario=sc, year=2023,
                                            dataset="synthetic-seed42", code_version="0.1.0",
                                            building_fingerprint=building.fingerprint()))
                client.write_steps(f"{sc}-2023", make_records(building, seed=len(sc)))
        out = tmp_path / "report"
        res = runner.invoke(app, ["report", "S0-2023", "S1-2023", "--data-dir", str(data),
                                  "--out", str(out), "--note", "the runs took 5 s",
                                  "--note", "second line"])
        assert res.exit_code == 0, res.output
        missing = runner.invoke(app, ["report", "nope", "--data-dir", str(data),
                                      "--out", str(tmp_path / "x")])
    assert (out / "report.md").exists() and (out / "ware_boxen.png").exists()
    assert "| S0 |" in (out / "summary.md").read_text()
    text = (out / "report.md").read_text()
    assert "> the runs took 5 s" in text and "> second line" in text
    assert missing.exit_code == 2 and "nope" in missing.output


@pytest.mark.slow
@pytest.mark.e2e
def test_the_real_services_come_up_and_down(tmp_path: Path) -> None:
    ports = proc.free_ports(4)
    specs = [proc.ServiceSpec.default(n, p) for n, p in zip(proc.SERVICE_ORDER, ports, strict=True)]
    handles = proc.start_services(OrchestratorSettings(data_dir=tmp_path / "var",
                                                       ready_timeout_s=120), specs=specs)
    try:
        status = proc.service_status(handles)
        assert all(s.ready for s in status), status
        for s in status:
            assert httpx.get(f"{s.url}/openapi.json").json()["info"]["title"] == f"resEMS {s.name}"
    finally:
        outcome = proc.stop_services(handles)
    assert set(outcome.values()) == {"terminated"}
