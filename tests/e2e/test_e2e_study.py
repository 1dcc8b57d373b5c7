"""End to end: every service as its own process over HTTP on loopback (DESIGN §1, §10).

A few simulated days across the January/February boundary with one retraining (scenario S1
trains on its own data at 1 February), a killed and restarted estimator, and a killed and
resumed orchestrator.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    ServiceHandles,
    kill_service,
    restart_service,
)
from shared.building import load_building
from shared.errors import Unavailable
from shared.schemas.estimator import ModelVersion, TrainRequest

from e2e_stack import live_settings, stack_on_free_ports  # isort: skip

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

BUILDING = load_building()
BERLIN = ZoneInfo(BUILDING.site.timezone)
TS_S = BUILDING.ocp.ts_s
DATASET = "synthetic-seed42"
N = BUILDING.n_zones
# 1 day of warm-up, then 29 January .. 2 February 2023 (local): 1 February is a month start.
PERIOD = Period(datetime(2023, 1, 29, tzinfo=BERLIN), datetime(2023, 2, 2, tzinfo=BERLIN), 1.0,
                TS_S)
FEB_1_STEP = PERIOD.warmup_steps + 3 * 48


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory, with_datasets) -> OrchestratorSettings:
    return OrchestratorSettings(data_dir=with_datasets(tmp_path_factory.mktemp("e2e")),
                                ready_timeout_s=180)


@pytest.fixture(scope="module")
def stack(settings: OrchestratorSettings) -> Iterator[ServiceHandles]:
    with stack_on_free_ports(settings) as handles:
        yield handles


_live = live_settings


@pytest.fixture
def clients(settings: OrchestratorSettings, stack: ServiceHandles) -> Iterator[StackClients]:
    c = StackClients.from_settings(_live(settings, stack))
    yield c
    c.close()


def _driver(clients: StackClients, settings: OrchestratorSettings, tag: str,
            **kw: object) -> RunDriver:
    return RunDriver(clients, BUILDING, settings.data_dir, options=RunOptions(seed=42, tag=tag),
                     retry_timeout_s=60, **kw)  # type: ignore[arg-type]


def _cols(clients: StackClients, run_id: str) -> dict:
    raw = clients.datastore.read_columns(run_id, None)
    out: dict = {"degraded": raw.pop("degraded")}
    for k, vals in raw.items():
        arr = np.empty(len(vals), dtype=object)
        arr[:] = [np.nan if v is None else v for v in vals]
        out[k] = arr
    return out


def _zones(cols: dict[str, np.ndarray], field: str) -> np.ndarray:
    return np.column_stack([cols[f"{field}_{i}"].astype(float) for i in range(1, N + 1)])


def test_month_boundary_retraining_compensates(stack: ServiceHandles, clients: StackClients,
                                               settings: OrchestratorSettings) -> None:
    spec = RunSpec("S1", 2023, PERIOD, DATASET)
    run = _driver(clients, settings, "e2e-comp").run(spec)
    assert run.status.value == "finished"
    cols = _cols(clients, run.run_id)
    steps = cols["step"].astype(int)
    # every step recorded exactly once, none missing
    np.testing.assert_array_equal(steps, np.arange(PERIOD.n_steps))
    assert run.last_step == PERIOD.n_steps - 1
    versions = cols["model_version"]
    before, after = steps < FEB_1_STEP, steps >= FEB_1_STEP
    assert all(v is None or (isinstance(v, float) and np.isnan(v)) for v in versions[before])
    assert {int(v) for v in versions[after]} == {1}
    eps0 = _zones(cols, "eps_tilde_0")
    assert np.all(eps0[before] == 0)
    assert np.abs(eps0[after]).max() > 1e-3
    # the remaining one-step error r(k) = x(k+1) − x̂(1|k) against the raw residual ε(k)
    theta = _zones(cols, "theta_degc")
    x_hat = _zones(cols, "x_hat_next_degc")
    eps_raw = _zones(cols, "residual_prev")[1:]          # row k+1 holds ε(k)
    r = theta[1:] - x_hat[:-1]
    w = BUILDING.metric_weights
    idx = np.flatnonzero(after[:-1])
    ware_comp = np.abs(r[idx]) @ w
    ware_raw = np.abs(eps_raw[idx]) @ w
    assert ware_comp.mean() < ware_raw.mean(), (ware_comp.mean(), ware_raw.mean())
    # ... and before the training, with ε̃ = 0, the two are the same quantity
    pre = np.flatnonzero(before[:-1] & (steps[:-1] > 0))
    np.testing.assert_allclose(r[pre], eps_raw[pre], atol=1e-6)


def test_killed_estimator_degrades_and_recovers(stack: ServiceHandles, clients: StackClients,
                                                settings: OrchestratorSettings) -> None:
    spec = RunSpec("S1", 2023, PERIOD, DATASET)
    # a building's degradation, which a study accepts only with --allow-degraded (issue 26;
    # a strict run waits for the estimator instead: test_orchestrator_strict_run.py)
    driver = _driver(clients, settings, "e2e-fault", allow_degraded=True)
    driver.run(spec, max_steps=FEB_1_STEP + 4)
    kill_service(stack, "estimator")
    outage = range(FEB_1_STEP + 4, FEB_1_STEP + 10)
    driver.run(spec, max_steps=len(outage))
    assert driver.steps_run == len(outage)
    restart_service(stack, "estimator", settings)
    run = driver.run(spec)
    assert run.status.value == "finished"
    assert driver.steps_run == PERIOD.n_steps - outage.stop
    assert driver.run(spec).status.value == "finished" and driver.steps_run == 0   # reused
    cols = _cols(clients, run.run_id)
    np.testing.assert_array_equal(cols["step"].astype(int), np.arange(PERIOD.n_steps))
    eps0 = _zones(cols, "eps_tilde_0")
    flags = cols["degraded"]
    for k in outage:
        assert np.all(eps0[k] == 0)
        assert any("estimator_unavailable" in f for f in flags[k]), flags[k]
    tail = range(outage.stop, PERIOD.n_steps)
    assert all(not any("estimator" in f for f in flags[k]) for k in tail)
    assert np.abs(eps0[list(tail)]).max() > 1e-3     # the registry survived the restart


def test_killed_orchestrator_resumes(stack: ServiceHandles, clients: StackClients,
                                     settings: OrchestratorSettings) -> None:
    env = {**os.environ, **stack.environment()}
    cmd = [sys.executable, "-m", "services.cli", "run", "--scenario", "S0", "--year", "2023",
           "--start", "2023-01-31", "--days", "2", "--warmup-days", "0.5",
           "--data-dir", str(settings.data_dir)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    run_id = "S0-2023-20230131-2d-" + DATASET   # a partial run: its first day in the id
    deadline = time.monotonic() + 180
    last = None
    while time.monotonic() < deadline:
        try:
            last = clients.datastore.run_status(run_id).last_step
        except Exception:
            last = None
        if last is not None and last >= 40:
            break
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        time.sleep(0.2)
    assert last is not None and last >= 40
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    done = subprocess.run([*cmd[:3], "run", "--resume", run_id, "--data-dir",
                           str(settings.data_dir)], env=env, capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    run = clients.datastore.get_run(run_id)
    n = 24 + 2 * 48
    assert run.status.value == "finished" and run.last_step == n - 1
    cols = _cols(clients, run_id)
    np.testing.assert_array_equal(cols["step"].astype(int), np.arange(n))
    # the same run without the interruption measures the same temperatures: the resumed twin
    # continued from its snapshot and nothing was applied twice
    period = Period(datetime(2023, 1, 31, tzinfo=BERLIN), datetime(2023, 2, 2, tzinfo=BERLIN), 0.5,
                    TS_S)
    ref = _driver(clients, settings, "e2e-ref").run(RunSpec("S0", 2023, period, DATASET))
    ref_cols = _cols(clients, ref.run_id)
    np.testing.assert_allclose(_zones(cols, "theta_degc"), _zones(ref_cols, "theta_degc"),
                               atol=1e-3)


def test_a_training_whose_answer_was_lost_is_not_repeated(
        stack: ServiceHandles, clients: StackClients, settings: OrchestratorSettings) -> None:
    """The estimator trains, but its answer never reaches the orchestrator (a timeout): the
    resumed step takes the version that training registered instead of training again."""
    spec = RunSpec("S1", 2023, PERIOD, DATASET)
    real_train = clients.estimator.train
    trained: list[int] = []

    def answer_lost_once(name: str, req: TrainRequest, **kw: object) -> ModelVersion:
        mv = real_train(name, req, **kw)  # type: ignore[arg-type]
        trained.append(mv.version)
        if len(trained) == 1:
            raise Unavailable("estimator: read timed out (the test lost the answer)")
        return mv

    clients.estimator.train = answer_lost_once  # type: ignore[method-assign]
    driver = _driver(clients, settings, "e2e-lost")
    run = driver.run(spec, max_steps=FEB_1_STEP + 4)
    assert trained == [1]
    assert [v.version for v in clients.estimator.versions(run.run_id)] == [1]
    cols = _cols(clients, run.run_id)
    after = cols["step"].astype(int) >= FEB_1_STEP
    assert {int(v) for v in cols["model_version"][after]} == {1}
