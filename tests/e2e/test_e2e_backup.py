"""`ems backup` while the services run, `ems restore` into an empty data directory, the same report.

A tiny S1 run (half a day of warm-up, 31 January .. 1 February 2023, trained at 1 February)
fills the store and the registry. `ems backup` saves them with the stack up (SQLite's online
backup API); `ems restore` writes them into a new data directory, where a datastore and an
estimator are started; `ems report` from each store gives the same files, and the restored
model predicts the same ε̃ as the original.
"""

from __future__ import annotations

import gzip
import json
from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import pytest
import typer
from typer.testing import CliRunner

from services.estimator.synthetic import synthetic_features
from services.orchestrator.cli.main import register
from services.orchestrator.run.runner import ACTIVE_ALIAS, RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from shared.building import load_building
from shared.clients.estimator import EstimatorClient
from shared.schemas.estimator import FeatureFrame, PredictRequest

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(600)]

BUILDING = load_building()
TZ = ZoneInfo(BUILDING.site.timezone)
START = datetime(2023, 1, 31, tzinfo=TZ)
PERIOD = Period(START, START + timedelta(days=1, hours=6), 0.5, BUILDING.ocp.ts_s)
SPEC = RunSpec("S1", 2023, PERIOD, "synthetic-seed42")
GENERATED = "Generated "  # the report's one line that names the wall-clock time


def _cli() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


def _report_files(out: Path) -> dict[str, bytes]:
    files = {}
    for f in sorted(out.rglob("*")):
        if f.is_file():
            data = f.read_bytes()
            if f.suffix == ".gz":  # the gzip header holds the time it was written
                data = gzip.decompress(data)
            if f.name == "report.md":
                data = b"\n".join(line for line in data.splitlines()
                                  if not line.lstrip(b"> *_").startswith(GENERATED.encode()))
            files[str(f.relative_to(out))] = data
    return files


def _prediction(stack: proc.ServiceHandles, model: str) -> list[list[float]]:
    cols = synthetic_features(BUILDING, datetime(2023, 2, 1, 6, tzinfo=UTC), 48, seed=5)[1]
    with EstimatorClient(stack.url("estimator"), token=stack.api_token) as client:
        return client.predict(PredictRequest(
            model=model, alias=ACTIVE_ALIAS,
            features=FeatureFrame(columns={k: v.tolist() for k, v in cols.items()}))).eps_k


def test_backup_while_running_restore_into_an_empty_dir_same_report(tmp_path: Path,
                                                                    with_datasets) -> None:
    runner, app = CliRunner(), _cli()
    data, backup, restored = tmp_path / "var", tmp_path / "backup", tmp_path / "restored"
    with_datasets(data)
    settings = OrchestratorSettings(data_dir=data, ready_timeout_s=180)
    specs = [proc.ServiceSpec.default(n, p)
             for n, p in zip(proc.SERVICE_ORDER, proc.free_ports(4), strict=True)]
    with proc.start_services(settings, specs=specs) as stack:
        clients = StackClients.from_settings(settings.model_copy(update={
            "api_token": stack.api_token, **stack.client_urls().model_dump()}))
        try:
            run = RunDriver(clients, BUILDING, data, options=RunOptions(seed=42, tag="bk"),
                            retry_timeout_s=60).run(SPEC)
        finally:
            clients.close()
        assert run.status.value == "finished"
        res = runner.invoke(app, ["backup", str(backup), "--data-dir", str(data)],
                            env={"COLUMNS": "200"})
        assert res.exit_code == 0, res.output
        original = tmp_path / "report-original"
        res = runner.invoke(app, ["report", run.run_id, "--data-dir", str(data),
                                  "--out", str(original)])
        assert res.exit_code == 0, res.output
        eps_original = _prediction(stack, run.run_id)
        # a second backup into the same directory is refused, nothing overwritten
        again = runner.invoke(app, ["backup", str(backup), "--data-dir", str(data)])
        # the message as a line of words (the console may wrap it anywhere)
        assert again.exit_code == 2 and "not empty" in " ".join(again.output.split())
        # restoring onto the running stack is refused
        busy = runner.invoke(app, ["restore", str(backup), "--data-dir", str(data)])
        assert busy.exit_code == 2 and "ems down" in busy.output

    manifest = json.loads((backup / "manifest.json").read_text())
    assert manifest["parts"]["datastore"]["rows"] == {"runs": 1, "steps": PERIOD.n_steps}
    assert manifest["parts"]["registry"]["rows"]["versions"] == 1
    assert len(manifest["artifacts"]) >= 1

    res = runner.invoke(app, ["restore", str(backup), "--data-dir", str(restored)],
                        env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    # into a store that now holds data: refused without --force
    twice = runner.invoke(app, ["restore", str(backup), "--data-dir", str(restored)])
    assert twice.exit_code == 2 and "already hold" in twice.output

    specs = [proc.ServiceSpec.default(n, p)
             for n, p in zip(("datastore", "estimator"), proc.free_ports(2), strict=True)]
    with proc.start_services(OrchestratorSettings(data_dir=restored, ready_timeout_s=180),
                             specs=specs) as again_stack:
        copy = tmp_path / "report-restored"
        res = runner.invoke(app, ["report", run.run_id, "--data-dir", str(restored),
                                  "--out", str(copy)])
        assert res.exit_code == 0, res.output
        eps_restored = _prediction(again_stack, run.run_id)

    first, second = _report_files(original), _report_files(copy)
    assert set(first) == set(second) and "report.md" in first and "kpis.csv" in first
    assert first == second
    assert eps_restored == eps_original   # the restored registry serves the same model
