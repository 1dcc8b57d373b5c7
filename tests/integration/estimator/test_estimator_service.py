"""The estimator service over HTTP (in-process TestClient) with a real SQLite registry.

Training data come from the in-memory fake of the datastore port.
"""

from __future__ import annotations

import json
import pickle
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose

from services.estimator.app import EstimatorPorts, create_app
from services.estimator.settings import EstimatorSettings
from services.estimator.sources import InMemoryTrainingSource
from services.estimator.synthetic import synthetic_features, synthetic_run
from shared.building import load_building
from shared.clients.estimator import EstimatorClient
from shared.errors import CorruptArtifact, EmptySelection, Gone, InvalidInput, NotFound
from shared.schemas.estimator import (
    FeatureFrame,
    LinearSpec,
    MlpSpec,
    PredictRequest,
    Selection,
    TrainRequest,
    XGBoostSpec,
)

B = load_building()
DAYS = 20
FAST_XGB = XGBoostSpec(n_estimators=20, max_depth=3)


def utc(*a: int) -> datetime:
    return datetime(*a, tzinfo=UTC)


@pytest.fixture(scope="module")
def source() -> InMemoryTrainingSource:
    return InMemoryTrainingSource({
        "s0-2022": synthetic_run(B, utc(2022, 1, 1), DAYS * 48, seed=1),
        "s2-2023": synthetic_run(B, utc(2023, 1, 1), DAYS * 48, seed=2),
    })


@pytest.fixture(autouse=True)
def no_pickle(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)


def _settings(tmp: Path) -> EstimatorSettings:
    return EstimatorSettings(data_dir=tmp)


@pytest.fixture
def make_client(tmp_path: Path, source) -> Iterator:
    opened: list[TestClient] = []

    def make() -> tuple[EstimatorClient, TestClient]:
        tc = TestClient(create_app(_settings(tmp_path), ports=_ports(source)))
        tc.__enter__()
        opened.append(tc)
        return EstimatorClient(http=tc), tc

    yield make
    for tc in opened:
        tc.__exit__(None, None, None)


def _req(*sels: Selection, **kw) -> TrainRequest:
    kw.setdefault("building", FAST_XGB)
    return TrainRequest(selections=list(sels), **kw)


def _horizon(n: int = 48) -> FeatureFrame:
    cols = synthetic_features(B, utc(2023, 2, 1), n, seed=5)[1]
    return FeatureFrame(columns={k: v.tolist() for k, v in cols.items()})


def test_train_list_and_lineage(make_client) -> None:
    c, _ = make_client()
    mv = c.train("run-a", _req(Selection(run_id="s0-2022")))
    assert (mv.name, mv.version) == ("run-a", 1)
    assert mv.n_rows == DAYS * 48 and mv.rows_per_run == {"s0-2022": DAYS * 48}
    assert mv.n_holdout == DAYS * 48 // 5 and mv.zone_names == B.zone_names
    assert len(mv.data_fingerprint_sha256) == 64
    groups = {g.group: g for g in mv.groups}
    assert groups["building"].spec.kind == "xgboost" and groups["server"].spec.kind == "linear"
    assert groups["building"].zone_idx == B.building_idx.tolist()
    assert groups["server"].features[-1] == f"p_server_{len(B.server_idx)}_kw"
    assert all(len(g.holdout_mae_k) == len(g.zone_idx) for g in mv.groups)
    assert [m.name for m in c.list_models()] == ["run-a"]
    assert c.version("run-a", 1) == mv
    assert [v.version for v in c.versions("run-a")] == [1]


def test_versions_are_immutable_and_aliases_move(make_client) -> None:
    c, _ = make_client()
    v1 = c.train("m", _req(Selection(run_id="s0-2022")))
    a = c.set_alias("m", "active", 1)
    assert a.version == 1 and a.previous_version is None
    v2 = c.train("m", _req(Selection(run_id="s0-2022"), Selection(run_id="s2-2023"),
                           building=MlpSpec(hidden_layer_sizes=[8], max_iter=10)))
    assert v2.version == 2 and v2.rows_per_run == {"s0-2022": DAYS * 48, "s2-2023": DAYS * 48}
    assert c.version("m", 1) == v1  # training again never rewrites an old version
    assert c.get_alias("m", "active").version == 1
    assert c.set_alias("m", "active", 2).previous_version == 1     # promote
    p = c.predict(PredictRequest(model="m", alias="active", features=_horizon()))
    assert p.version == 2 and p.alias == "active"
    assert c.set_alias("m", "active", 1).previous_version == 2     # roll back
    p = c.predict(PredictRequest(model="m", alias="active", features=_horizon()))
    assert p.version == 1
    assert c.version("m", 2) == v2
    summary = c.list_models()[0]
    assert summary.latest_version == 2 and summary.aliases == {"active": 1}


def test_predict_shape_and_agreement_with_version(make_client) -> None:
    c, _ = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.set_alias("m", "active", 1)
    frame = _horizon(48)
    by_alias = c.predict(PredictRequest(model="m", alias="active", features=frame))
    by_version = c.predict(PredictRequest(model="m", version=1, features=frame))
    eps = np.asarray(by_alias.eps_k)
    assert eps.shape == (48, B.n_zones)
    assert_allclose(eps, np.asarray(by_version.eps_k), rtol=0, atol=0)
    assert by_alias.zone_names == B.zone_names and by_alias.degraded == []


def test_bad_predictions_are_4xx_problem_details(make_client) -> None:
    c, tc = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    good = _horizon(4).columns
    cases = [
        {"model": "m", "version": 1, "features": {"columns": {**good, "tod_h": [1.0, 2.0]}}},
        {"model": "m", "version": 1, "features": {"columns": {k: v for k, v in good.items()
                                                              if k != "p_server_2_kw"}}},
        {"model": "m", "version": 1, "features": {"columns": {**good, "tod_h": [25.0] * 4}}},
        {"model": "m", "version": 1, "features": {"columns": {**good, "dow": [1.5] * 4}}},
        {"model": "m", "version": 9, "features": {"columns": good}},
        {"model": "nope", "version": 1, "features": {"columns": good}},
        {"model": "m", "alias": "nope", "features": {"columns": good}},
        {"model": "m", "features": {"columns": good}},
        {"model": "m", "version": 1, "alias": "active", "features": {"columns": good}},
        {"model": "m", "version": 1, "features": {"columns": {}}},
        {"model": "m", "version": 1, "features": {"columns": {k: v * 2501 for k, v in
                                                              good.items()}}},  # > 10 000 rows
        {"model": "m", "version": 0, "features": {"columns": good}},
    ]
    for body in cases:
        r = tc.post("/predict", json=body)
        assert 400 <= r.status_code < 500, (body, r.status_code, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
    nan_body = json.dumps({"model": "m", "version": 1,
                           "features": {"columns": {**good, "p_dem_kw": [float("nan")] * 4}}})
    r = tc.post("/predict", content=nan_body.replace('"NaN"', "NaN"),
                headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    r = tc.post("/predict", content=nan_body.replace('NaN', "Infinity"),
                headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    with pytest.raises(InvalidInput):
        c.predict(PredictRequest(model="m", version=1, features=FeatureFrame(
            columns={k: v for k, v in good.items() if k != "dow"})))
    with pytest.raises(NotFound):
        c.predict(PredictRequest(model="m", version=7, features=FeatureFrame(columns=good)))
    for unknown in ({"model": "nope", "version": 1}, {"model": "nope", "alias": "active"},
                    {"model": "m", "alias": "nope"}):            # unknown model or alias: 404
        r = tc.post("/predict", json={**unknown, "features": {"columns": good}})
        assert r.status_code == 404 and r.json()["code"] == "not_found", r.text
    for path, body in [("/models/bad name!/versions", {"selections": [{"run_id": "x"}]}),
                       ("/models/m/versions", {"selections": []}),
                       ("/models/m/versions", {"selections": [{"run_id": "x"}],
                                               "building": {"kind": "svm"}}),
                       ("/models/m/versions", {"selections": [{"run_id": "x"}],
                                               "holdout_fraction": 0.9})]:
        r = tc.post(path, json=body)
        assert 400 <= r.status_code < 500, (path, body, r.text)
    assert [v.version for v in c.versions("m")] == [1]  # no state change


def test_empty_selection_is_422_and_creates_no_version(make_client) -> None:
    c, tc = make_client()
    with pytest.raises(EmptySelection):
        c.train("m", _req(Selection(run_id="s0-2022", start_utc=utc(2030, 1, 1))))
    r = tc.post("/models/m/versions", json={"selections": [{"run_id": "unknown-run"}]})
    assert r.status_code == 422 and r.json()["code"] == "empty_selection"
    # a valid selection next to an empty one is still an error: no silent shrinking
    with pytest.raises(EmptySelection):
        c.train("m", _req(Selection(run_id="s0-2022"), Selection(run_id="unknown-run")))
    assert c.list_models() == []
    c.train("m", _req(Selection(run_id="s0-2022")))
    assert [v.version for v in c.versions("m")] == [1]


def test_rolling_window_s3_and_s1(make_client) -> None:
    c, _ = make_client()
    # S3 at 11 Jan 2023 00:00 Berlin, last month: the prior run's 1–20 Jan 2022 lies outside
    as_of = utc(2023, 1, 10, 23)
    sels = [Selection(run_id="s0-2022", last_months=1),
            Selection(run_id="s2-2023", end_utc=as_of, last_months=1)]
    with pytest.raises(EmptySelection):
        c.train("s3", _req(*sels, as_of=as_of))
    mv = c.train("s3", _req(*sels[1:], as_of=as_of))
    assert mv.rows_per_run == {"s2-2023": 10 * 48 - 2}  # 1 Jan 00:00 UTC .. 10 Jan 23:00 UTC
    assert mv.resolved_selections[0].end_utc == as_of


def test_restart_keeps_registry_and_predictions(make_client) -> None:
    c, _ = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.train("m", _req(Selection(run_id="s2-2023")))
    c.set_alias("m", "active", 2)
    before = c.predict(PredictRequest(model="m", alias="active", features=_horizon()))
    c2, _ = make_client()  # a new app process on the same data_dir / database
    assert [v.version for v in c2.versions("m")] == [1, 2]
    assert c2.get_alias("m", "active").version == 2
    after = c2.predict(PredictRequest(model="m", alias="active", features=_horizon()))
    assert after.eps_k == before.eps_k
    assert c2.train("m", _req(Selection(run_id="s0-2022"))).version == 3


def test_artifacts_are_json_and_npz_only(make_client, tmp_path: Path) -> None:
    c, _ = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.train("m", _req(Selection(run_id="s0-2022"),
                      building=MlpSpec(hidden_layer_sizes=[4], max_iter=5)))
    files = sorted((tmp_path / "estimator" / "artifacts").iterdir())
    assert files and {f.suffix for f in files} <= {".json", ".npz"}
    for f in files:
        head = f.read_bytes()[:2]
        assert head in (b"{\"", b"PK"), f  # JSON object or zip (npz)
        assert not f.stat().st_mode & 0o222  # read-only


def test_tampered_artifact_is_rejected_and_the_previous_version_serves(make_client,
                                                                       tmp_path: Path) -> None:
    c, _ = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.set_alias("m", "active", 1)
    v2 = c.train("m", _req(Selection(run_id="s2-2023"), building=LinearSpec()))
    art = tmp_path / "estimator" / "artifacts" / v2.groups[0].artifact.file
    art.chmod(0o644)
    blob = bytearray(art.read_bytes())
    blob[-20] ^= 0xFF
    art.write_bytes(bytes(blob))
    # a fresh process (no cached copy) refuses to promote the tampered version
    c2, _ = make_client()
    with pytest.raises(CorruptArtifact):
        c2.set_alias("m", "active", 2)
    assert c2.get_alias("m", "active").version == 1
    assert c2.predict(PredictRequest(model="m", alias="active", features=_horizon())).version == 1
    with pytest.raises(CorruptArtifact):
        c2.predict(PredictRequest(model="m", version=2, features=_horizon()))


def test_alias_falls_back_when_its_target_breaks_after_promotion(make_client,
                                                                 tmp_path: Path) -> None:
    c, _ = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.set_alias("m", "active", 1)
    v2 = c.train("m", _req(Selection(run_id="s2-2023")))
    c.set_alias("m", "active", 2)
    (tmp_path / "estimator" / "artifacts" / v2.groups[1].artifact.file).unlink()
    c2, _ = make_client()
    p = c2.predict(PredictRequest(model="m", alias="active", features=_horizon()))
    assert p.version == 1 and p.degraded and "version 2" in p.degraded[0]
    assert c2.get_alias("m", "active").version == 2  # the alias itself did not move


def test_soft_delete(make_client) -> None:
    c, tc = make_client()
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.train("m", _req(Selection(run_id="s0-2022")))
    c.set_alias("m", "active", 2)
    assert tc.delete("/models/m/versions/2").status_code == 409
    d = c.delete_version("m", 1)
    assert d.deleted
    assert [v.version for v in c.versions("m")] == [2]
    assert [v.version for v in c.versions("m", include_deleted=True)] == [1, 2]
    assert c.version("m", 1).deleted   # the record stays readable and says it was deleted
    assert tc.get("/models/m/versions/1").json()["deleted"] is True
    # using a deleted version is 410 Gone, with the version's record
    with pytest.raises(Gone) as gone:
        c.predict(PredictRequest(model="m", version=1, features=_horizon()))
    assert gone.value.extra["version_record"]["version"] == 1
    assert gone.value.extra["version_record"]["deleted"] is True
    r = tc.put("/models/m/aliases/old", json={"version": 1})
    assert r.status_code == 410 and r.headers["content-type"].startswith("application/problem")
    assert r.json()["code"] == "gone" and r.json()["version_record"]["name"] == "m"
    with pytest.raises(NotFound):
        c.get_alias("m", "old")                          # nothing changed
    assert c.delete_version("m", 1).deleted              # deleting again: the same record
    assert c.train("m", _req(Selection(run_id="s0-2022"))).version == 3  # numbers not reused
    # the request audit trail: who trained and deleted which version (the version a training
    # made is named from its answer), a refused delete with its 409
    trail = [(r.method, r.route, r.resource_ids, r.status)
             for r in tc.app.state.audit_trail.recent() if r.route and "versions" in r.route]
    assert trail == [
        ("POST", "/models/{name}/versions", {"name": "m", "version": "1"}, 201),
        ("POST", "/models/{name}/versions", {"name": "m", "version": "2"}, 201),
        ("DELETE", "/models/{name}/versions/{version}", {"name": "m", "version": "2"}, 409),
        ("DELETE", "/models/{name}/versions/{version}", {"name": "m", "version": "1"}, 200),
        ("DELETE", "/models/{name}/versions/{version}", {"name": "m", "version": "1"}, 200),
        ("POST", "/models/{name}/versions", {"name": "m", "version": "3"}, 201)]


def test_concurrent_trainings_get_distinct_versions(make_client) -> None:
    c, _ = make_client()
    got: list[int] = []
    errors: list[BaseException] = []

    def one() -> None:
        try:
            got.append(c.train("m", _req(Selection(run_id="s0-2022"), building=LinearSpec(),
                                         holdout_fraction=0.0)).version)
        except BaseException as exc:  # collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and sorted(got) == [1, 2, 3, 4]


def test_training_is_deterministic(make_client) -> None:
    c, _ = make_client()
    r = _req(Selection(run_id="s0-2022"), building=XGBoostSpec(n_estimators=10, subsample=0.8),
             seed=4)
    a, b = c.train("m", r), c.train("m", r)
    assert a.data_fingerprint_sha256 == b.data_fingerprint_sha256
    assert [g.artifact.sha256 for g in a.groups] == [g.artifact.sha256 for g in b.groups]


def test_ready_and_openapi(make_client) -> None:
    _, tc = make_client()
    assert tc.get("/ready").json()["ready"] is True
    paths = tc.get("/openapi.json").json()["paths"]
    for p in ("/models", "/models/{name}/versions", "/models/{name}/versions/{version}",
              "/models/{name}/aliases/{alias}", "/predict"):
        assert p in paths


def test_alias_moved_by_another_process_is_seen_after_the_ttl(tmp_path: Path, source) -> None:
    settings = EstimatorSettings(data_dir=tmp_path, estimator_alias_ttl_s=0.0)
    with TestClient(create_app(settings, ports=_ports(source))) as ta, \
            TestClient(create_app(settings, ports=_ports(source))) as tb:
        a, b = EstimatorClient(http=ta), EstimatorClient(http=tb)
        a.train("m", _req(Selection(run_id="s0-2022")))
        a.train("m", _req(Selection(run_id="s2-2023")))
        a.set_alias("m", "active", 1)
        assert b.predict(PredictRequest(model="m", alias="active", features=_horizon())).version == 1
        a.set_alias("m", "active", 2)
        assert b.predict(PredictRequest(model="m", alias="active", features=_horizon())).version == 2


def _ports(source: InMemoryTrainingSource) -> EstimatorPorts:
    return EstimatorPorts(building=load_building(), training_source=source)
