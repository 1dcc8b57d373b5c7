"""The estimator service (DESIGN §5, §7): train residual regressors, keep them as versions,
serve ε̃(n|k) over a horizon.

``create_app(settings)`` wires the registry (SQL + artifact directory), the training source
(the datastore client unless one is injected) and the building description in its lifespan;
nothing is built at import time. Run it with ``ems serve estimator`` or
``uvicorn --factory services.estimator.app:create_app``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import (
    APIRouter,
    Depends,
    FastAPI,
    Header,
    Path,
    Query,
    Request,
    Response,
    status,
)
from starlette.concurrency import run_in_threadpool

from services.estimator.core import EstimatorService
from services.estimator.registry import ArtifactStore, Registry, make_engine
from services.estimator.settings import EstimatorSettings
from services.estimator.sources import TrainingSource
from shared.audit_trail import name_resource
from shared.auth import Requires, Scope
from shared.building import Building, load_building
from shared.clients.base import ServiceClient
from shared.clients.datastore import DatastoreClient
from shared.schemas.estimator import (
    ALIAS_PATTERN,
    IDEMPOTENCY_KEY_HEADER,
    IDEMPOTENCY_KEY_PATTERN,
    MODEL_NAME_PATTERN,
    Alias,
    AliasUpdate,
    ModelSummary,
    ModelVersion,
    Prediction,
    PredictRequest,
    TrainRequest,
)
from shared.service import COMPUTES, create_service_app, json_response, problem_responses

log = logging.getLogger("resems.estimator")

ModelName = Annotated[str, Path(pattern=MODEL_NAME_PATTERN, description="model name")]
AliasName = Annotated[str, Path(pattern=ALIAS_PATTERN, description="alias, e.g. active")]
VersionNo = Annotated[int, Path(ge=1, le=2**31 - 1, description="version number")]


def _service(request: Request) -> EstimatorService:
    return request.app.state.estimator


Svc = Annotated[EstimatorService, Depends(_service)]

router = APIRouter(tags=["estimator"])


@router.post("/models/{name}/versions", dependencies=[Requires(Scope.TRAIN)], response_model=ModelVersion,
             status_code=status.HTTP_201_CREATED, summary="train a new version",
             description="Reads the selections from the datastore (rolling windows relative to "
             "`as_of`), fits the building-zone and server-zone regressors, scores a "
             "chronological hold-out, stores the artifacts and returns the new immutable "
             "version with its lineage. A selection without usable rows (a run without "
             "stored steps or unknown to the datastore, a window before its start, only "
             "warm-up steps) → 422 `empty_selection` naming the selection (`selection`); "
             "no version is created.\n\n"
             "**Idempotent with an `Idempotency-Key` header** (a client's retry after a "
             "time-out never makes a second version): the first request with a key trains "
             "and answers 201; a repeat with the same key and the same body answers the "
             "version that training registered with 200 and `Idempotent-Replayed: true` — "
             "after it finished, also after an estimator restart (the key is kept in the "
             "registry), or, while it is still running, once it finishes (the repeat waits "
             "up to `EMS_ESTIMATOR_TRAINING_WAIT_S`, then 503: send it again). A training "
             "that failed leaves no trace of its key; one whose process died is trained "
             "again by the next repeat once its claim is older than "
             "`EMS_ESTIMATOR_TRAINING_LEASE_S`. The same key with another body → 422 naming "
             "`Idempotency-Key`, nothing is trained.",
             responses={200: {"model": ModelVersion,
                              "description": "a repeat: the version its key registered"},
                        **problem_responses(409)})
def train(name: ModelName, body: TrainRequest, svc: Svc, request: Request, response: Response,
          idempotency_key: Annotated[str | None, Header(
              alias=IDEMPOTENCY_KEY_HEADER, pattern=IDEMPOTENCY_KEY_PATTERN,
              description="names this training: a repeat with the same key answers the "
              "version the first registered instead of training again (a client derives it "
              "from what it trains, e.g. the run, the as-of time, the selections, the seed)",
          )] = None) -> ModelVersion:
    if idempotency_key is None:
        mv = svc.train(name, body)
    else:
        mv, replayed = svc.train_idempotent(name, body, idempotency_key)
        if replayed:
            response.status_code = status.HTTP_200_OK
            response.headers["Idempotent-Replayed"] = "true"
    name_resource(request, version=str(mv.version))    # the audit names the version made
    return mv


@router.get("/models", dependencies=[Requires(Scope.READ)], response_model=list[ModelSummary], summary="list models",
            description="Every model name with its latest live version, count and aliases.")
def list_models(svc: Svc) -> list[ModelSummary]:
    return svc.list_models()


@router.get("/models/{name}/versions", dependencies=[Requires(Scope.READ)], response_model=list[ModelVersion],
            summary="list versions with lineage",
            description="Versions of a model in ascending order; soft-deleted ones only with "
            "`include_deleted=true`.")
def list_versions(name: ModelName, svc: Svc,
                  include_deleted: Annotated[bool, Query()] = False) -> list[ModelVersion]:
    return svc.versions(name, include_deleted)


@router.get("/models/{name}/versions/{version}", dependencies=[Requires(Scope.READ)], response_model=ModelVersion,
            summary="one version's lineage",
            description="The version's record. A soft-deleted version is still answered (200): "
            "its lineage stays readable, and `deleted: true` says it was deleted. Using a "
            "deleted version — predicting from it, pointing an alias at it — is 410 Gone "
            "with the version's record in the problem's `version_record`.")
def get_version(name: ModelName, version: VersionNo, svc: Svc) -> ModelVersion:
    return svc.version(name, version)


@router.delete("/models/{name}/versions/{version}", dependencies=[Requires(Scope.ADMIN)], response_model=ModelVersion,
               summary="soft-delete a version",
               description="Marks the version deleted (its lineage and artifacts stay) and "
               "answers its record with `deleted: true` (again for a version deleted before); "
               "refused with 409 while an alias points at it.",
               responses=problem_responses(409))
def delete_version(name: ModelName, version: VersionNo, svc: Svc) -> ModelVersion:
    return svc.delete_version(name, version)


@router.put("/models/{name}/aliases/{alias}", dependencies=[Requires(Scope.TRAIN)], response_model=Alias,
            summary="promote / roll back: move an alias",
            description="Points the alias at a version after checking that the version's "
            "artifacts load and match their sha256; a corrupt version → 422 "
            "`corrupt_artifact` and the alias keeps its previous version; a deleted version → "
            "410 with its record. Versions are never rewritten.",
            responses=problem_responses(409, 410))
def set_alias(name: ModelName, alias: AliasName, body: AliasUpdate, svc: Svc) -> Alias:
    return svc.set_alias(name, alias, body.version)


@router.get("/models/{name}/aliases/{alias}", dependencies=[Requires(Scope.READ)], response_model=Alias, summary="read an alias")
def get_alias(name: ModelName, alias: AliasName, svc: Svc) -> Alias:
    return svc.get_alias(name, alias)


@router.post("/predict", dependencies=[Requires(Scope.READ)], openapi_extra=COMPUTES, response_model=Prediction, summary="ε̃(n|k) over a horizon",
             description="One row of `eps_k` per feature row (n = 0..N−1), one column per "
             "zone in the description's order [K]. Missing feature columns, unequal lengths, "
             "NaN/inf, out-of-range ToD/DoW → 422; an unknown model, version or alias → 404; "
             "a deleted version → 410 with its record. If an alias's target fails its "
             "artifact check, the alias's previous target answers and `degraded` says so.",
             responses=problem_responses(404, 410))
async def predict(body: PredictRequest, svc: Svc) -> Response:
    # Runs on the event loop, not in the thread pool: a prediction is ~1 ms of numpy/xgboost
    # on cached models (and one indexed read for an alias), and the thread hand-off would
    # cost as much again. Serialised once, here, instead of re-validated by FastAPI.
    t0 = time.perf_counter()
    out = svc.predict(body)
    took_ms = (time.perf_counter() - t0) * 1e3
    return json_response(out, headers={"Server-Timing": f"predict;dur={took_ms:.3f}"})


@dataclass
class EstimatorPorts:
    """What the estimator is wired with: its building and where training data come from.

    :meth:`from_settings` builds the datastore client (owned: ``/ready`` probes it and
    shutdown closes it); tests give an in-memory or in-process source.
    """

    building: Building
    training_source: TrainingSource
    clients: list[ServiceClient] = field(default_factory=list)

    @classmethod
    def from_settings(cls, settings: EstimatorSettings) -> EstimatorPorts:
        client = DatastoreClient(settings.datastore_url, token=settings.client_token(),
                                 timeout_s=settings.http_timeout_s, tls=settings.client_tls())
        return cls(building=load_building(settings.building_file), training_source=client,
                   clients=[client])


def create_app(settings: EstimatorSettings | None = None, *,
               ports: EstimatorPorts | None = None) -> FastAPI:
    """The estimator app: settings in, ports built (or given), app returned."""
    settings = settings or EstimatorSettings()
    wired = ports or EstimatorPorts.from_settings(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(settings.registry_url)
        app.state.estimator = EstimatorService(
            registry=Registry(engine), artifacts=ArtifactStore(settings.artifact_dir),
            source=wired.training_source, building=wired.building,
            nthread=settings.estimator_nthread, cache_size=settings.estimator_cache_size,
            max_predict_rows=settings.estimator_max_predict_rows,
            alias_ttl_s=settings.estimator_alias_ttl_s,
            training_lease_s=settings.estimator_training_lease_s,
            training_wait_s=settings.estimator_training_wait_s,
        )
        try:
            yield
        finally:
            for client in wired.clients:
                client.close()
            engine.dispose()

    async def ready(app: FastAPI) -> dict[str, bool]:
        svc: EstimatorService = app.state.estimator
        checks = {}
        try:
            checks["registry"] = svc.registry.ping()
        except Exception:  # readiness reports, it does not raise
            log.exception("registry not reachable")
            checks["registry"] = False
        checks["training_source"] = all(
            [await run_in_threadpool(client.is_ready) for client in wired.clients])
        return checks

    app = create_service_app(
        service="estimator", settings=settings, lifespan=lifespan, ready_check=ready,
        dependency_unavailable=True,
        description="Residual estimators (DESIGN §5): training from datastore selections, a "
        "versioned model registry with aliases and lineage, and ε̃(n|k) over a horizon.",
    )
    app.include_router(router)
    return app
