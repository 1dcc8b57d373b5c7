"""Estimator API schemas (DESIGN §5): features, predictions and the model registry."""

from __future__ import annotations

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


class PredictRequest(ApiModel):
    model: str = Field(description="model name, e.g. run-<id>")
    version: int | None = Field(default=None, ge=1, description="a version, or give an alias")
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


class Selection(ApiModel):
    """Training data: one run over a time window (None: open end)."""

    run_id: str
    start_utc: AwareDatetime | None = None
    end_utc: AwareDatetime | None = None
    last_months: int | None = Field(default=None, ge=1, le=120,
                                    description="rolling window: the last N calendar months")
