"""Contract: the estimator trains from the real datastore app through its typed client."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

pytest.importorskip("services.datastore.app")

from services.datastore.app import create_app as create_datastore
from services.datastore.settings import DatastoreSettings
from services.datastore.synthetic import WARMUP_STEPS, synthetic_steps
from services.estimator.app import EstimatorPorts
from services.estimator.app import create_app as create_estimator
from services.estimator.settings import EstimatorSettings
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.errors import EmptySelection
from shared.schemas.datastore import RunCreate
from shared.schemas.estimator import LinearSpec, Selection, TrainRequest, XGBoostSpec

B = load_building()
N_STEPS = WARMUP_STEPS + 200


def test_train_from_datastore_rows(tmp_path: Path) -> None:
    ds_settings = DatastoreSettings(data_dir=tmp_path / "ds")
    (tmp_path / "ds").mkdir()
    with TestClient(create_datastore(ds_settings)) as ds_tc:
        ds = DatastoreClient(http=ds_tc)
        ds.create_run(RunCreate(run_id="s0-2023", scenario="S0", year=2023,
                                dataset="synthetic", building_fingerprint=B.fingerprint(),
                                code_version="test"))
        ds.write_steps("s0-2023", synthetic_steps(N_STEPS, seed=3, n_zones=B.n_zones,
                                                  n_server=len(B.server_idx), horizon=None))
        est_settings = EstimatorSettings(data_dir=tmp_path / "est")
        with TestClient(create_estimator(est_settings, ports=_ports(ds))) as est_tc:
            est = EstimatorClient(http=est_tc)
            mv = est.train("run-s0", TrainRequest(
                selections=[Selection(run_id="s0-2023")],
                building=XGBoostSpec(n_estimators=5), server=LinearSpec()))
            # warm-up rows and the last step (no ε(j) yet) are left out by the datastore
            assert 0 < mv.n_rows <= N_STEPS - WARMUP_STEPS
            assert mv.rows_per_run == {"s0-2023": mv.n_rows}
            assert mv.source_fingerprint
            with pytest.raises(EmptySelection):
                est.train("run-s0", TrainRequest(selections=[Selection(
                    run_id="s0-2023", end_utc=datetime(2020, 1, 1, tzinfo=UTC))]))
            assert [v.version for v in est.versions("run-s0")] == [1]


def test_selections_without_usable_rows_are_422_naming_the_selection(tmp_path: Path) -> None:
    """Issue #11: a run unknown to the datastore was a 500 (KeyError); a run without steps, with
    warm-up steps only or with too few steps is a 422 ``empty_selection`` too."""
    (tmp_path / "ds").mkdir()
    with TestClient(create_datastore(DatastoreSettings(data_dir=tmp_path / "ds"))) as ds_tc:
        ds = DatastoreClient(http=ds_tc)
        for run_id in ("empty", "warm", "few"):
            ds.create_run(RunCreate(run_id=run_id, scenario="S0", year=2023, dataset="d",
                                    building_fingerprint=B.fingerprint(), code_version="t"))
        ds.write_steps("warm", synthetic_steps(40, seed=1, horizon=None))
        ds.write_steps("few", synthetic_steps(3, seed=1, horizon=None, warmup_steps=0))
        est_settings = EstimatorSettings(data_dir=tmp_path / "est")
        with TestClient(create_estimator(est_settings, ports=_ports(ds))) as tc:
            for run_id in ("no-such-run", "empty", "warm", "few"):
                r = tc.post("/models/m/versions", json={"selections": [{"run_id": run_id}]})
                assert r.status_code == 422, r.text
                assert r.headers["content-type"].startswith("application/problem+json")
                problem = r.json()
                assert problem["code"] == "empty_selection"
                assert problem["selection"]["run_id"] == run_id and run_id in problem["detail"]
            assert tc.get("/models").json() == []          # no version was created


def _ports(source: DatastoreClient) -> EstimatorPorts:
    return EstimatorPorts(building=load_building(), training_source=source)
