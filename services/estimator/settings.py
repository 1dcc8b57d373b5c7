"""Estimator settings (DESIGN §8): ``EMS_`` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field

from shared.settings import DEFAULT_PORTS, SECRET, ServiceSettings

REGISTRY_DB_FILE = "estimator-registry.sqlite"
ARTIFACT_DIR = Path("estimator") / "artifacts"


class EstimatorSettings(ServiceSettings):
    estimator_database_url: Annotated[str | None, SECRET] = Field(
        default=None,
        description="SQLAlchemy URL of the registry metadata (EMS_ESTIMATOR_DATABASE_URL, or "
        f"from the file EMS_ESTIMATOR_DATABASE_URL_FILE); default: an SQLite file "
        f"{REGISTRY_DB_FILE} in data_dir",
    )
    datastore_url: str = Field(default=f"http://127.0.0.1:{DEFAULT_PORTS['datastore']}",
                               description="where training data are read (EMS_DATASTORE_URL)")
    estimator_nthread: int = Field(default=1, ge=1, le=64,
                                   description="xgboost threads for training and prediction")
    estimator_cache_size: int = Field(default=32, ge=1, le=10_000,
                                      description="loaded model versions kept in memory")
    estimator_alias_ttl_s: float = Field(
        default=1.0, ge=0, le=3600,
        description="how long a prediction may reuse an alias read from the registry [s]; "
        "moves made through this process apply at once")
    estimator_max_predict_rows: int = Field(default=10_000, ge=1, le=1_000_000,
                                            description="largest horizon of one prediction")
    estimator_training_lease_s: float = Field(
        default=60.0, ge=1, le=3600,
        description="a training with an Idempotency-Key whose process gave no sign of life "
        "for this long (it died) is trained again by the next request with the key [s]")
    estimator_training_wait_s: float = Field(
        default=600.0, ge=0, le=86_400,
        description="how long a request waits for the training its Idempotency-Key names, "
        "running in another request, before it answers 503 (retry) [s]")

    @property
    def registry_url(self) -> str:
        if self.estimator_database_url:
            return self.estimator_database_url
        return f"sqlite:///{(self.data_dir / REGISTRY_DB_FILE).resolve()}"

    @property
    def artifact_dir(self) -> Path:
        return self.data_dir / ARTIFACT_DIR
