"""Regressors: artifacts rebuild the same model without pickle; corrupt artifacts are refused."""

from __future__ import annotations

import io
import json
import pickle

import numpy as np
import pytest
from numpy.testing import assert_allclose

from services.estimator.regressors import (
    FORMAT_NPZ,
    FORMAT_XGBOOST_JSON,
    fit_mlp,
    fit_regressor,
    load_regressor,
)
from shared.errors import CorruptArtifact
from shared.schemas.estimator import LinearSpec, MlpSpec, XGBoostSpec


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    X = rng.normal(size=(600, 4)) * [1.0, 5.0, 0.1, 20.0] + [0, 10, 0, -200]
    Y = np.column_stack([0.3 * X[:, 0] - 0.01 * X[:, 1], np.sin(X[:, 0]) + 0.002 * X[:, 3]])
    return X, Y + rng.normal(0, 0.01, Y.shape)


@pytest.fixture(autouse=True)
def no_pickle(monkeypatch: pytest.MonkeyPatch) -> None:
    """Loading an artifact must never unpickle anything."""

    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)


SPECS = [XGBoostSpec(n_estimators=30, max_depth=3), MlpSpec(hidden_layer_sizes=[16], max_iter=50),
         LinearSpec(), LinearSpec(alpha=0.5)]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.kind}")
def test_artifact_round_trip_predicts_identically(spec, data) -> None:
    X, Y = data
    model = fit_regressor(spec, X, Y, seed=3)
    blob, fmt = model.to_artifact()
    assert fmt == (FORMAT_XGBOOST_JSON if spec.kind == "xgboost" else FORMAT_NPZ)
    if fmt == FORMAT_XGBOOST_JSON:
        json.loads(blob)  # plain JSON
    else:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:  # no object arrays inside
            assert all(z[k].dtype.kind in "fiubU" for k in z.files)
    again = load_regressor(spec.kind, blob, fmt)
    assert (again.n_features, again.n_targets) == (4, 2)
    assert_allclose(again.predict(X[:48]), model.predict(X[:48]), rtol=1e-6, atol=1e-7)


def test_linear_matches_numpy_least_squares(data) -> None:
    X, Y = data
    model = fit_regressor(LinearSpec(), X, Y, seed=0)
    A = np.column_stack([X, np.ones(len(X))])
    coef, *_ = np.linalg.lstsq(A, Y, rcond=None)
    assert_allclose(model.predict(X), A @ coef, atol=1e-9)


def test_mlp_numpy_forward_pass_matches_sklearn_pipeline(data) -> None:
    """The rebuilt MLP (plain numpy) against scikit-learn's own Pipeline.predict."""
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    X, Y = data
    spec = MlpSpec(hidden_layer_sizes=[8, 8], activation="tanh", max_iter=30,
                   early_stopping=False)
    ours = fit_mlp(spec, X, Y, seed=5)
    y_mean, y_scale = Y.mean(axis=0), Y.std(axis=0)
    ref = Pipeline([("scale", StandardScaler()),
                    ("mlp", MLPRegressor(hidden_layer_sizes=(8, 8), activation="tanh",
                                         alpha=spec.alpha, learning_rate_init=spec.learning_rate_init,
                                         max_iter=30, batch_size=spec.batch_size, early_stopping=False,
                                         random_state=5))])
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref.fit(X, (Y - y_mean) / y_scale)
    rebuilt = load_regressor("mlp", *ours.to_artifact())
    assert_allclose(rebuilt.predict(X), ref.predict(X) * y_scale + y_mean, rtol=1e-6, atol=1e-8)


def test_same_seed_same_model(data) -> None:
    X, Y = data
    for spec in (XGBoostSpec(n_estimators=20, subsample=0.7), MlpSpec(hidden_layer_sizes=[8],
                                                                     max_iter=20)):
        a = fit_regressor(spec, X, Y, seed=11).to_artifact()[0]
        b = fit_regressor(spec, X, Y, seed=11).to_artifact()[0]
        pa = load_regressor(spec.kind, a, FORMAT_XGBOOST_JSON if spec.kind == "xgboost"
                            else FORMAT_NPZ).predict(X)
        pb = load_regressor(spec.kind, b, FORMAT_XGBOOST_JSON if spec.kind == "xgboost"
                            else FORMAT_NPZ).predict(X)
        assert_allclose(pa, pb, rtol=0, atol=0)


@pytest.mark.parametrize("spec", SPECS[:3], ids=lambda s: s.kind)
def test_corrupt_artifacts_are_refused(spec, data) -> None:
    X, Y = data
    blob, fmt = fit_regressor(spec, X, Y, seed=0).to_artifact()
    for bad in (b"", blob[: len(blob) // 2], b"\x00" * 64, b"not json"):
        with pytest.raises(CorruptArtifact):
            load_regressor(spec.kind, bad, fmt)
    with pytest.raises(CorruptArtifact):
        load_regressor("linear" if spec.kind != "linear" else "mlp", blob, fmt)


def test_npz_with_object_array_is_refused_without_unpickling() -> None:
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.array(json.dumps({"schema": 1, "kind": "linear"})),
             coef=np.array([{"evil": 1}], dtype=object), intercept=np.zeros(1))
    with pytest.raises(CorruptArtifact):
        load_regressor("linear", buf.getvalue(), FORMAT_NPZ)
