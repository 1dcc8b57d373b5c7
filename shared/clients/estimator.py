"""Typed client of the estimator service (DESIGN §5, §7)."""

from __future__ import annotations

from typing import Any
from urllib.parse import quote

from pydantic import TypeAdapter

from shared.clients.base import ServiceClient
from shared.schemas.estimator import (
    IDEMPOTENCY_KEY_HEADER,
    Alias,
    AliasUpdate,
    ModelSummary,
    ModelVersion,
    Prediction,
    PredictRequest,
    TrainRequest,
)

_SUMMARIES = TypeAdapter(list[ModelSummary])
_VERSIONS = TypeAdapter(list[ModelVersion])


def _seg(s: str) -> str:
    return quote(s, safe="")


class EstimatorClient(ServiceClient):
    service = "estimator"

    def train(self, name: str, request: TrainRequest, *, idempotency_key: str | None = None,
              timeout_s: float | None = None) -> ModelVersion:
        """Train a new version of ``name`` from datastore selections.

        With ``idempotency_key`` the request is safe to repeat (a broken connection is sent
        once more here, a caller may retry after a time-out): every repeat answers the
        version the key's first training registered. ``timeout_s``: this request's read
        timeout instead of the client's (a training may take minutes on a loaded machine).
        """
        kwargs: dict[str, Any] = {}
        if idempotency_key is not None:
            kwargs["headers"] = {IDEMPOTENCY_KEY_HEADER: idempotency_key}
        if timeout_s is not None:
            kwargs["timeout"] = timeout_s
        return self.send_model("POST", f"/models/{_seg(name)}/versions", request, ModelVersion,
                               idempotent=idempotency_key is not None, **kwargs)

    def list_models(self) -> list[ModelSummary]:
        return _SUMMARIES.validate_python(self.request("GET", "/models").json())

    def versions(self, name: str, *, include_deleted: bool = False) -> list[ModelVersion]:
        resp = self.request("GET", f"/models/{_seg(name)}/versions",
                            params={"include_deleted": str(include_deleted).lower()})
        return _VERSIONS.validate_python(resp.json())

    def version(self, name: str, version: int) -> ModelVersion:
        return self.get_model(f"/models/{_seg(name)}/versions/{int(version)}", ModelVersion)

    def delete_version(self, name: str, version: int) -> ModelVersion:
        """Soft delete (409 while an alias points at it)."""
        return self.send_model("DELETE", f"/models/{_seg(name)}/versions/{int(version)}", None,
                               ModelVersion)

    def set_alias(self, name: str, alias: str, version: int) -> Alias:
        """Promote / roll back: point ``alias`` at ``version``."""
        return self.send_model("PUT", f"/models/{_seg(name)}/aliases/{_seg(alias)}",
                               AliasUpdate(version=version), Alias)

    def get_alias(self, name: str, alias: str) -> Alias:
        return self.get_model(f"/models/{_seg(name)}/aliases/{_seg(alias)}", Alias)

    def predict(self, request: PredictRequest) -> Prediction:
        """ε̃(n|k), n = 0..N−1, for the request's version or alias."""
        return self.send_model("POST", "/predict", request, Prediction, idempotent=True)
