"""Residual regressors (DESIGN §5): fit, predict, and a non-executable artifact form.

Three kinds, each a multi-output regressor from a feature matrix X (rows × features) to the
residuals of a zone group Y (rows × zones):

* ``xgboost`` — gradient-boosted trees; artifact: XGBoost's own JSON model format.
* ``mlp`` — scikit-learn ``Pipeline(StandardScaler, MLPRegressor)`` fitted on standardised
  targets; artifact: an ``.npz`` of the scaler moments and the layer weights, rebuilt on load
  as a plain numpy forward pass.
* ``linear`` — multiple linear regression (OLS, or ridge); artifact: ``.npz`` of coef/intercept.

No artifact is ever pickled: ``.npz`` files are read with ``allow_pickle=False`` and XGBoost
JSON is parsed by XGBoost's JSON reader — neither can execute code.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from shared.errors import CorruptArtifact
from shared.schemas.estimator import LinearSpec, MlpSpec, RegressorSpec, XGBoostSpec

FORMAT_XGBOOST_JSON = "xgboost-json"
FORMAT_NPZ = "npz"
ARTIFACT_SCHEMA = 1
_MIN_SCALE = 1e-12  # a constant column or target must not divide by zero


class FittedRegressor(Protocol):
    @property
    def kind(self) -> str: ...

    @property
    def n_features(self) -> int: ...

    @property
    def n_targets(self) -> int: ...

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(rows × features) → (rows × targets)."""
        ...

    def to_artifact(self) -> tuple[bytes, str]:
        """(bytes, format) of the non-executable artifact."""
        ...


# ------------------------------------------------------------------------------------ npz


def _npz_bytes(meta: dict, arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    payload: dict[str, Any] = {"__meta__": np.array(json.dumps(meta, sort_keys=True)), **arrays}
    np.savez(buf, **payload)
    return buf.getvalue()


def _npz_read(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
        meta = json.loads(str(arrays.pop("__meta__")))
    except Exception as exc:  # any parse failure is a corrupt artifact, never a crash
        raise CorruptArtifact(f"npz artifact unreadable: {type(exc).__name__}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("schema") != ARTIFACT_SCHEMA:
        raise CorruptArtifact("npz artifact has no valid metadata")
    for k, v in arrays.items():
        if v.dtype.kind not in "fiub":
            raise CorruptArtifact(f"npz artifact array {k!r} is not numeric")
    return meta, arrays


# --------------------------------------------------------------------------------- linear


@dataclass
class LinearRegressor:
    coef: np.ndarray       # (targets × features)
    intercept: np.ndarray  # (targets,)
    kind: str = "linear"

    @property
    def n_features(self) -> int:
        return int(self.coef.shape[1])

    @property
    def n_targets(self) -> int:
        return int(self.coef.shape[0])

    def predict(self, X: np.ndarray) -> np.ndarray:
        return X @ self.coef.T + self.intercept

    def to_artifact(self) -> tuple[bytes, str]:
        meta = {"schema": ARTIFACT_SCHEMA, "kind": self.kind}
        return _npz_bytes(meta, {"coef": self.coef, "intercept": self.intercept}), FORMAT_NPZ

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> LinearRegressor:
        coef = np.asarray(arrays["coef"], float)
        intercept = np.asarray(arrays["intercept"], float)
        if coef.ndim != 2 or intercept.shape != (coef.shape[0],):
            raise CorruptArtifact("linear artifact has inconsistent shapes")
        return cls(coef=coef, intercept=intercept)


def fit_linear(spec: LinearSpec, X: np.ndarray, Y: np.ndarray) -> LinearRegressor:
    from sklearn.linear_model import LinearRegression, Ridge

    est = (Ridge(alpha=spec.alpha, fit_intercept=spec.fit_intercept) if spec.alpha > 0
           else LinearRegression(fit_intercept=spec.fit_intercept))
    est.fit(X, Y)
    coef = np.atleast_2d(np.asarray(est.coef_, float)).reshape(Y.shape[1], X.shape[1])
    intercept = np.broadcast_to(np.asarray(est.intercept_, float), (Y.shape[1],)).copy()
    return LinearRegressor(coef=coef, intercept=intercept)


# ------------------------------------------------------------------------------------ mlp

_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "relu": lambda a: np.maximum(a, 0.0),
    "tanh": np.tanh,
    "logistic": lambda a: 1.0 / (1.0 + np.exp(-a)),
    "identity": lambda a: a,
}


@dataclass
class MlpRegressor:
    """The fitted MLP as arrays: x → (x−μx)/σx → hidden layers → linear output → ·σy + μy."""

    x_mean: np.ndarray
    x_scale: np.ndarray
    y_mean: np.ndarray
    y_scale: np.ndarray
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    activation: str
    kind: str = "mlp"

    @property
    def n_features(self) -> int:
        return int(self.x_mean.size)

    @property
    def n_targets(self) -> int:
        return int(self.y_mean.size)

    def predict(self, X: np.ndarray) -> np.ndarray:
        act = _ACTIVATIONS[self.activation]
        a = (X - self.x_mean) / self.x_scale
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            a = a @ w + b
            if i < last:  # MLPRegressor's output layer is linear
                a = act(a)
        return a * self.y_scale + self.y_mean

    def to_artifact(self) -> tuple[bytes, str]:
        meta = {"schema": ARTIFACT_SCHEMA, "kind": self.kind, "activation": self.activation,
                "n_layers": len(self.weights)}
        arrays = {"x_mean": self.x_mean, "x_scale": self.x_scale,
                  "y_mean": self.y_mean, "y_scale": self.y_scale}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"coefs_{i}"] = w
            arrays[f"intercepts_{i}"] = b
        return _npz_bytes(meta, arrays), FORMAT_NPZ

    @classmethod
    def from_arrays(cls, meta: dict, arrays: dict[str, np.ndarray]) -> MlpRegressor:
        activation = meta.get("activation")
        n_layers = meta.get("n_layers")
        if activation not in _ACTIVATIONS or not isinstance(n_layers, int) or n_layers < 1:
            raise CorruptArtifact("mlp artifact metadata is invalid")
        weights = [np.asarray(arrays[f"coefs_{i}"], float) for i in range(n_layers)]
        biases = [np.asarray(arrays[f"intercepts_{i}"], float) for i in range(n_layers)]
        model = cls(x_mean=np.asarray(arrays["x_mean"], float),
                    x_scale=np.asarray(arrays["x_scale"], float),
                    y_mean=np.asarray(arrays["y_mean"], float),
                    y_scale=np.asarray(arrays["y_scale"], float),
                    weights=weights, biases=biases, activation=activation)
        width = model.n_features
        for w, b in zip(weights, biases, strict=True):
            if w.ndim != 2 or w.shape[0] != width or b.shape != (w.shape[1],):
                raise CorruptArtifact("mlp artifact has inconsistent layer shapes")
            width = w.shape[1]
        if width != model.n_targets or model.y_scale.shape != model.y_mean.shape:
            raise CorruptArtifact("mlp artifact output layer does not match its targets")
        return model


def fit_mlp(spec: MlpSpec, X: np.ndarray, Y: np.ndarray, seed: int) -> MlpRegressor:
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    # Residuals are O(0.01 K): standardise the targets too, or the L2 penalty and the
    # adam step size would be tuned to the wrong scale.
    y_mean = Y.mean(axis=0)
    y_scale = np.maximum(Y.std(axis=0), _MIN_SCALE)
    pipe = Pipeline([
        ("scale", StandardScaler()),
        ("mlp", MLPRegressor(hidden_layer_sizes=tuple(spec.hidden_layer_sizes),
                             activation=spec.activation, alpha=spec.alpha,
                             learning_rate_init=spec.learning_rate_init, max_iter=spec.max_iter,
                             batch_size=min(spec.batch_size, X.shape[0]),
                             early_stopping=spec.early_stopping and X.shape[0] >= 50,
                             random_state=seed)),
    ])
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from threadpoolctl import threadpool_limits

    # One BLAS thread: small matrices, and the machine's cores belong to several services.
    with warnings.catch_warnings(), threadpool_limits(limits=1):
        warnings.simplefilter("ignore", ConvergenceWarning)  # max_iter is the user's budget
        pipe.fit(X, (Y - y_mean) / y_scale)
    scaler, mlp = pipe.named_steps["scale"], pipe.named_steps["mlp"]
    weights = [np.asarray(w, float) for w in mlp.coefs_]
    biases = [np.asarray(b, float) for b in mlp.intercepts_]
    return MlpRegressor(x_mean=np.asarray(scaler.mean_, float),
                        x_scale=np.asarray(scaler.scale_, float),
                        y_mean=y_mean, y_scale=y_scale, weights=weights, biases=biases,
                        activation=spec.activation)


# -------------------------------------------------------------------------------- xgboost


class XGBoostRegressor:
    kind = "xgboost"

    def __init__(self, booster, n_features: int, n_targets: int) -> None:
        self.booster = booster
        self.n_features = n_features
        self.n_targets = n_targets

    def predict(self, X: np.ndarray) -> np.ndarray:
        out = np.asarray(self.booster.inplace_predict(np.ascontiguousarray(X, float)), float)
        return out.reshape(X.shape[0], self.n_targets)

    def to_artifact(self) -> tuple[bytes, str]:
        return bytes(self.booster.save_raw(raw_format="json")), FORMAT_XGBOOST_JSON

    @classmethod
    def from_json(cls, data: bytes, nthread: int) -> XGBoostRegressor:
        import xgboost as xgb

        try:
            json.loads(data)  # well-formed JSON before handing it to xgboost
            booster = xgb.Booster(params={"nthread": nthread})
            booster.load_model(bytearray(data))
            n_targets = int(booster.attr("resems_n_targets") or 0)
            n_features = int(booster.num_features())
        except Exception as exc:
            raise CorruptArtifact(f"xgboost artifact unreadable: {type(exc).__name__}: {exc}") from exc
        if n_targets < 1 or n_features < 1:
            raise CorruptArtifact("xgboost artifact lacks its target count")
        return cls(booster, n_features, n_targets)


def fit_xgboost(spec: XGBoostSpec, X: np.ndarray, Y: np.ndarray, seed: int,
                nthread: int) -> XGBoostRegressor:
    import xgboost as xgb

    est = xgb.XGBRegressor(
        n_estimators=spec.n_estimators, max_depth=spec.max_depth,
        learning_rate=spec.learning_rate, subsample=spec.subsample,
        colsample_bytree=spec.colsample_bytree, min_child_weight=spec.min_child_weight,
        reg_lambda=spec.reg_lambda, max_bin=spec.max_bin, tree_method="hist",
        multi_strategy=spec.multi_strategy, n_jobs=nthread, random_state=seed,
        objective="reg:squarederror",
    )
    est.fit(X, Y)
    booster = est.get_booster()
    booster.set_attr(resems_n_targets=str(Y.shape[1]))
    booster.set_param({"nthread": nthread})
    return XGBoostRegressor(booster, X.shape[1], Y.shape[1])


# ------------------------------------------------------------------------------ dispatch


def fit_regressor(spec: RegressorSpec, X: np.ndarray, Y: np.ndarray, *, seed: int,
                  nthread: int = 1) -> FittedRegressor:
    """Fit the regressor ``spec`` describes on X (rows × features) → Y (rows × targets).

    BLAS runs on ``nthread`` threads too: a model must not depend on the machine's core count
    (issue 18), and XGBoost is given the same count.
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float).reshape(X.shape[0], -1)
    with threadpool_limits(limits=nthread, user_api="blas"):
        if isinstance(spec, XGBoostSpec):
            return fit_xgboost(spec, X, Y, seed, nthread)
        if isinstance(spec, MlpSpec):
            return fit_mlp(spec, X, Y, seed)
        return fit_linear(spec, X, Y)


def load_regressor(kind: str, data: bytes, fmt: str, *, nthread: int = 1) -> FittedRegressor:
    """Rebuild a regressor from its artifact bytes; anything malformed → CorruptArtifact."""
    if kind == "xgboost" and fmt == FORMAT_XGBOOST_JSON:
        return XGBoostRegressor.from_json(data, nthread)
    if fmt != FORMAT_NPZ or kind not in ("mlp", "linear"):
        raise CorruptArtifact(f"unknown artifact kind/format {kind!r}/{fmt!r}")
    meta, arrays = _npz_read(data)
    if meta.get("kind") != kind:
        raise CorruptArtifact(f"artifact holds a {meta.get('kind')!r} model, lineage says {kind!r}")
    try:
        if kind == "linear":
            return LinearRegressor.from_arrays(arrays)
        return MlpRegressor.from_arrays(meta, arrays)
    except KeyError as exc:
        raise CorruptArtifact(f"{kind} artifact lacks array {exc}") from exc
