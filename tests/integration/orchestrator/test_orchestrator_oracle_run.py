"""A short SO run (issue 17 item 4) driven in-process by the orchestrator's RunDriver against
the real twin FMU, controller and datastore apps: its ε̃ came from the twin's residual oracle,
and with sensor noise 0 its one-step prediction error is far below S0's over the same days."""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from inprocess_stack import DATASET, in_process_driver

from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.study import metrics
from services.orchestrator.study.datastore_io import read_run_frame
from shared.building import Building
from shared.schemas.controller import ORACLE_MODEL_NAME
from shared.step_frame import used_model_versions


@pytest.fixture(scope="module")
def runs(building: Building, tmp_path_factory: pytest.TempPathFactory, with_datasets):
    tmp = with_datasets(tmp_path_factory.mktemp("oracle-run"))
    tz = ZoneInfo(building.site.timezone)
    # 6 h of warm-up, then one winter day (local)
    period = Period(datetime(2023, 1, 17, tzinfo=tz), datetime(2023, 1, 18, tzinfo=tz), 0.25,
                    building.ocp.ts_s)
    with in_process_driver(building, tmp, "oracle-it", oracle=True) as (driver, ds):
        out = {}
        for name in ("S0", "SO"):
            run = driver.run(RunSpec(name, 2023, period, DATASET))
            assert run.status.value == "finished"
            out[name] = (run, read_run_frame(ds, run.run_id, building))
        yield out


def test_the_so_run_took_its_eps_tilde_from_the_oracle(runs) -> None:
    run, frame = runs["SO"]
    assert run.config["eps_source"] == "oracle" and "weight_monetary" not in run.config
    assert set(frame["model_name"]) == {ORACLE_MODEL_NAME}
    assert used_model_versions(frame) == [ORACLE_MODEL_NAME]
    assert all(not d for d in frame["degraded"])
    eps_cols = [c for c in frame.columns if c.startswith("eps_tilde_0_")]
    assert np.abs(frame[eps_cols].to_numpy()).max() > 1e-3   # a real, non-zero ε̃
    s0_run, s0_frame = runs["S0"]
    assert "eps_source" not in s0_run.config and s0_frame["model_name"].isna().all()


def test_the_so_runs_one_step_error_is_near_zero_and_far_below_s0s(runs, building) -> None:
    so = metrics.run_metrics(runs["SO"][1], building)
    s0 = metrics.run_metrics(runs["S0"][1], building)
    assert so["n_error_steps"] == s0["n_error_steps"] > 40
    # the oracle's ε̃(0|k) was formed along a plan whose first move differs from the one the
    # last re-solve applied only by what the last pass changed: a residual of that, no more
    assert so["wmare_k"] < 1e-4 < 1e-2 < s0["wmare_k"]
    assert so["wmare_k"] < 0.05 * s0["wmare_k"]
    print(f"WMARE S0 {s0['wmare_k'] * 1e3:.3f} mK, SO {so['wmare_k'] * 1e3:.5f} mK; "
          f"RMSE S0 {s0['rmse_k'] * 1e3:.1f} mK, SO {so['rmse_k'] * 1e3:.1f} mK")
