"""The real services as processes (``start_services``, what ``ems up`` runs) and a short S0
run against them as ``ems run`` connects (``connect_or_start``): the run sends the stack's
``svc-runner`` token, not the admin one, and every service's request audit trail reaches the
datastore over HTTP with its own ``audit``-scoped token."""

from __future__ import annotations

import time
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import pytest
from typer.testing import CliRunner

from services.cli import make_app
from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from shared.auth import TOKEN_STORE_NAME, Scope, create_token
from shared.building import Building
from shared.clients.datastore import DatastoreClient
from shared.schemas.request_audit import RequestAuditRecord

DATASET = "synthetic-seed42"


def _trail(reader: DatastoreClient, **q: str) -> list[RequestAuditRecord]:
    out: list[RequestAuditRecord] = []
    cursor = None
    while True:
        page = reader.read_request_audit(cursor=cursor, limit=1000, **q)
        out += page.records
        if (cursor := page.next_cursor) is None:
            return out


@pytest.mark.slow
@pytest.mark.e2e
def test_a_run_against_the_stack_is_audited_under_the_runners_name(
        building: Building, tmp_path: Path, with_datasets) -> None:
    data_dir = with_datasets(tmp_path / "var")
    settings = OrchestratorSettings(data_dir=data_dir, ready_timeout_s=120)
    ports = proc.free_ports(4)
    specs = [proc.ServiceSpec.default(n, p)
             for n, p in zip(proc.SERVICE_ORDER, ports, strict=True)]
    handles = proc.start_services(settings, specs=specs)
    try:
        stack = proc.connect_or_start(settings, start=False)
        connected = settings.model_copy(update=stack.settings_update())
        assert connected.client_token_file is not None
        assert connected.client_token_file.name == "runner.json"
        clients = StackClients.from_settings(connected)
        try:
            tz = ZoneInfo(building.site.timezone)
            period = Period(datetime(2023, 1, 17, tzinfo=tz),
                            datetime(2023, 1, 17, 3, tzinfo=tz), 0.125, building.ocp.ts_s)
            run = RunDriver(clients, building, data_dir,
                            options=RunOptions(seed=42, tag="audit-e2e")
                            ).run(RunSpec("S0", 2023, period, DATASET))
        finally:
            clients.close()
        assert run.status.value == "finished"
        reader = DatastoreClient(handles.url("datastore"), token=handles.api_token)
        try:
            deadline = time.monotonic() + 60
            while True:     # the services' trails arrive in batches
                ctl = _trail(reader, service="controller", route="/cycles")
                twin = _trail(reader, service="twin", route="/simulations")
                if ctl and twin:
                    break
                assert time.monotonic() < deadline, "the trails did not arrive"
                time.sleep(0.5)
            mine = _trail(reader, service="datastore", resource=run.run_id)
        finally:
            reader.close()
        # `ems status` with nothing but a reader's token (a dashboard's), and with a wrong one
        read_token, _ = create_token(data_dir / TOKEN_STORE_NAME, "dashboard", [Scope.READ])
        status = {name: CliRunner().invoke(make_app(), ["status", "--data-dir", str(data_dir)],
                                           env={"EMS_API_TOKEN": token, "COLUMNS": "200"})
                  for name, token in (("read", read_token), ("wrong", "x" * 32))}
    finally:
        outcome = proc.stop_services(handles)
    assert set(outcome.values()) == {"terminated"}
    made = [(r.principal, r.method, r.route, r.status) for r in mine
            if r.route in ("/runs", "/runs/{run_id}")]
    assert made[0] == ("svc-runner", "POST", "/runs", 201)
    assert made[-1] == ("svc-runner", "PATCH", "/runs/{run_id}", 200)
    assert {r.principal for r in mine if r.route == "/runs/{run_id}/steps"} == \
        {"svc-controller"}
    assert {r.principal for r in ctl} == {"svc-runner"}
    assert {r.principal for r in twin} == {"svc-runner"}
    assert twin[0].resource_ids.get("sim_id")
    assert status["read"].exit_code == 0, status["read"].output
    assert status["wrong"].exit_code == 1, status["wrong"].output      # 401: not ready
