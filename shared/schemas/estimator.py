"""Estimator API schemas (DESIGN §5): features, predictions and the model registry."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import Field, model_validator

from shared.schemas.base import ApiModel, AwareDatetime

BUILDING_FEATURES = ("p_dem_kw", "theta_air_degc", "theta_air_lag1_degc", "theta_air_lag2_degc",
                     "tod_h", "dow")
SERVER_FEATURES = ("p_dem_kw", "theta_air_degc", "p_server_1_kw", "p_server_2_kw")


class FeatureFrame(ApiModel):
    """Regressor features as columns, one row per step (n = 0..N−1 over a horizon).

    Column names are those of ``BUILDING_FEATURES`` and ``SERVER_FEATURES``; server loads
    are ``p_server_<j>_kw`` for the j-th server zone (1-based).
    """

    columns: dict[str, list[float]] = Field(description="feature name → values, equal lengths")

    @model_validator(mode="after")
    def _rectangular(self) -> FeatureFrame:
        lengths = {len(v) for v in self.columns.values()}
        if len(lengths) > 1:
            raise ValueError(f"feature columns differ in length: {sorted(lengths)}")
        if lengths and 0 in lengths:
            raise ValueError("feature columns are empty")
        return self

    @property
    def n_rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0


VERSION_MAX = 2**31 - 1
"""Largest model version number."""


class PredictRequest(ApiModel):
    model: str = Field(description="model name, e.g. run-<id>")
    version: int | None = Field(default=None, ge=1, le=VERSION_MAX,
                                description="a version, or give an alias")
    alias: str | None = Field(default=None, description="an alias such as 'active'")
    features: FeatureFrame

    @model_validator(mode="after")
    def _one_ref(self) -> PredictRequest:
        if (self.version is None) == (self.alias is None):
            raise ValueError("give exactly one of version and alias")
        return self


class Prediction(ApiModel):
    model: str
    version: int
    eps_k: list[list[float]] = Field(description="ε̃(n|k) [K], one row per step, one per zone")
    alias: str | None = Field(default=None, description="the alias the request named, if any")
    zone_names: list[str] = Field(default=[], description="the zone of each column of eps_k")
    degraded: list[str] = Field(default=[], description="why a fallback version answered")


class Selection(ApiModel):
    """Training data: one run over a time window (None: open end)."""

    run_id: str
    start_utc: AwareDatetime | None = None
    end_utc: AwareDatetime | None = None
    last_months: int | None = Field(default=None, ge=1, le=120,
                                    description="rolling window: the last N calendar months")


# --------------------------------------------------------------------------- registry & training

MODEL_NAME_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
ALIAS_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
IDEMPOTENCY_KEY_HEADER = "Idempotency-Key"
"""Request header naming a training (``POST /models/{name}/versions``): a repeat with the same
key answers the version the first registered (IETF draft-ietf-httpapi-idempotency-key-header)."""
IDEMPOTENCY_KEY_PATTERN = r"^[A-Za-z0-9._:~+/=-]{1,255}$"


class RegressorKind(StrEnum):
    xgboost = "xgboost"
    mlp = "mlp"
    linear = "linear"


class XGBoostSpec(ApiModel):
    """Gradient-boosted trees (xgboost ``hist``). Default: one tree per round with a leaf
    vector over all zones of the group (``multi_output_tree``) — as accurate as one tree per
    zone in ``benchmarks/compare_regressors.py`` and half the prediction time."""

    kind: Literal["xgboost"] = "xgboost"
    n_estimators: int = Field(default=150, ge=1, le=5000, description="boosting rounds")
    max_depth: int = Field(default=6, ge=1, le=16)
    learning_rate: float = Field(default=0.1, gt=0, le=1)
    subsample: float = Field(default=1.0, gt=0, le=1)
    colsample_bytree: float = Field(default=1.0, gt=0, le=1)
    min_child_weight: float = Field(default=1.0, ge=0, le=1e4)
    reg_lambda: float = Field(default=1.0, ge=0, le=1e4)
    max_bin: int = Field(default=256, ge=2, le=4096)
    multi_strategy: Literal["one_output_per_tree", "multi_output_tree"] = "multi_output_tree"


class MlpSpec(ApiModel):
    """scikit-learn MLP on standardised inputs (and standardised targets)."""

    kind: Literal["mlp"] = "mlp"
    hidden_layer_sizes: list[int] = Field(default=[32, 32], min_length=1, max_length=8)
    activation: Literal["relu", "tanh", "logistic", "identity"] = "relu"
    alpha: float = Field(default=1e-4, ge=0, le=10, description="L2 penalty")
    learning_rate_init: float = Field(default=1e-3, gt=0, le=1)
    max_iter: int = Field(default=60, ge=1, le=5000, description="epochs (adam)")
    batch_size: int = Field(default=512, ge=1, le=100_000)
    early_stopping: bool = True

    @model_validator(mode="after")
    def _layers(self) -> MlpSpec:
        if any(n < 1 or n > 4096 for n in self.hidden_layer_sizes):
            raise ValueError("hidden layer sizes must be in 1..4096")
        return self


class LinearSpec(ApiModel):
    """Multiple linear regression (ordinary least squares; ridge when ``alpha`` > 0)."""

    kind: Literal["linear"] = "linear"
    alpha: float = Field(default=0.0, ge=0, le=1e6, description="ridge penalty; 0: OLS")
    fit_intercept: bool = True


RegressorSpec = Annotated[XGBoostSpec | MlpSpec | LinearSpec, Field(discriminator="kind")]


class TrainRequest(ApiModel):
    """Train a new version from one or more datastore selections (DESIGN §5, §6 S1–S5).

    ``as_of`` is the training time: a selection with ``last_months = N`` is cut to the N
    calendar months (the building's local time) before ``as_of``, so it needs ``as_of``;
    other selections keep their own window (S1: own run with ``end_utc = as_of``; S5: the
    whole S0 run of Y). Windows are half-open, ``start_utc <= time_utc < end_utc``; a row
    selected twice counts once; every selection must select at least one row.
    """

    selections: list[Selection] = Field(min_length=1, max_length=64)
    building: RegressorSpec = Field(default_factory=XGBoostSpec,
                                    description="regressor for the building zones")
    server: RegressorSpec = Field(default_factory=LinearSpec,
                                  description="regressor for the server zones")
    as_of: AwareDatetime | None = Field(default=None, description="training time (UTC inside)")
    holdout_fraction: float = Field(default=0.2, ge=0, le=0.5,
                                    description="chronological tail of the rows held out [-]")
    refit_full: bool = Field(default=True, description="after scoring the hold-out, refit the "
                             "served model on all rows")
    seed: int = Field(default=0, ge=0, le=2**31 - 1, description="seed of every random draw")
    note: str | None = Field(default=None, max_length=500)

    @model_validator(mode="after")
    def _rolling_needs_as_of(self) -> TrainRequest:
        if self.as_of is None and any(s.last_months for s in self.selections):
            raise ValueError("a selection with last_months needs as_of (the training time)")
        for s in self.selections:
            if s.start_utc and s.end_utc and s.start_utc >= s.end_utc:
                raise ValueError(f"selection of run {s.run_id!r}: start_utc must be < end_utc")
        return self


class ArtifactRef(ApiModel):
    file: str = Field(description="artifact file name under the registry's artifact directory")
    format: str = Field(description="xgboost-json or npz (never pickle)")
    sha256: str
    size_bytes: int


class GroupLineage(ApiModel):
    """One regressor of a version: which zones it predicts, from what, and how well."""

    group: Literal["building", "server"]
    spec: RegressorSpec
    features: list[str]
    zones: list[str] = Field(description="target zones, in the description's order")
    zone_idx: list[int] = Field(description="0-based zone indices of the targets")
    train_mae_k: list[float] = Field(description="MAE per target zone on the fitted rows [K]")
    holdout_mae_k: list[float] | None = Field(default=None, description="hold-out MAE per zone [K]")
    fit_time_s: float
    artifact: ArtifactRef


class ModelVersion(ApiModel):
    """An immutable trained version with its lineage (DESIGN §5 model registry)."""

    name: str
    version: int
    created_utc: AwareDatetime
    code_version: str
    building_fingerprint: str
    zone_names: list[str]
    selections: list[Selection] = Field(description="as requested")
    resolved_selections: list[Selection] = Field(description="absolute windows actually read")
    as_of: AwareDatetime | None = None
    holdout_fraction: float
    refit_full: bool
    seed: int
    n_rows: int
    n_train: int
    n_holdout: int
    rows_per_run: dict[str, int]
    data_start_utc: AwareDatetime
    data_end_utc: AwareDatetime
    data_fingerprint_sha256: str = Field(description="sha256 of the rows trained on "
                                         "(keys, features, targets)")
    source_fingerprint: str | None = Field(default=None,
                                           description="the datastore's fingerprint of the rows")
    groups: list[GroupLineage]
    note: str | None = None
    deleted: bool = False


class ModelSummary(ApiModel):
    name: str
    latest_version: int | None
    n_versions: int
    aliases: dict[str, int]


class AliasUpdate(ApiModel):
    version: int = Field(ge=1, le=VERSION_MAX)


class Alias(ApiModel):
    name: str
    alias: str
    version: int
    updated_utc: AwareDatetime
    previous_version: int | None = Field(default=None, description="the version it pointed at before")
