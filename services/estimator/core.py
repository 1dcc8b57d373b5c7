"""The estimator's use cases: train a version, serve ε̃ over a horizon, move aliases.

Framework-free: the FastAPI routes in ``app.py`` call these methods; the registry, the
artifact store and the training source are injected.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import socket
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from services.estimator.registry import ArtifactStore, Registry
from services.estimator.regressors import FittedRegressor, load_regressor
from services.estimator.sources import TrainingSource
from services.estimator.training import (
    data_fingerprint,
    dataset_from_training_data,
    resolve_selections,
    select_rows,
    train_groups,
)
from shared.building import Building
from shared.errors import (
    CorruptArtifact,
    EmptySelection,
    Gone,
    InvalidInput,
    NotFound,
    Unavailable,
)
from shared.schemas.datastore import TrainingQuery
from shared.schemas.estimator import (
    Alias,
    FeatureFrame,
    GroupLineage,
    ModelSummary,
    ModelVersion,
    Prediction,
    PredictRequest,
    TrainRequest,
)
from shared.version import code_version

log = logging.getLogger("resems.estimator")

TOD_MAX_H = 24.0
DOW_MAX = 6
HEARTBEATS_PER_LEASE = 6
"""A training's claim is renewed this many times per lease: a slow beat never loses it."""
KEY_POLL_S = 0.25
"""How often a request waiting for another process's training looks at the registry [s]."""


def request_sha256(req: TrainRequest) -> str:
    """sha256 of the request's canonical JSON (defaults filled in, fields in schema order): two
    bodies that mean the same training hash the same."""
    return hashlib.sha256(req.model_dump_json().encode()).hexdigest()


@dataclass(frozen=True)
class LoadedGroup:
    features: list[str]
    zone_idx: np.ndarray
    regressor: FittedRegressor


@dataclass(frozen=True)
class LoadedModel:
    version: ModelVersion
    groups: list[LoadedGroup]
    features: list[str]

    def predict(self, frame: FeatureFrame) -> np.ndarray:
        """ε̃(n|k) for every row of ``frame`` → (rows × zones) [K]."""
        cols = frame.columns
        n = frame.n_rows
        eps = np.zeros((n, len(self.version.zone_names)))
        for g in self.groups:
            X = np.empty((n, len(g.features)))
            for j, f in enumerate(g.features):
                X[:, j] = cols[f]
            eps[:, g.zone_idx] = g.regressor.predict(X)
        return eps


def validate_features(frame: FeatureFrame, required: list[str], max_rows: int) -> None:
    """Missing columns, too many rows and out-of-range ToD/DoW are the caller's errors."""
    missing = [f for f in required if f not in frame.columns]
    if missing:
        raise InvalidInput(f"features lack columns {missing}", missing=missing)
    if frame.n_rows > max_rows:
        raise InvalidInput(f"at most {max_rows} rows per prediction, got {frame.n_rows}")
    if "tod_h" in frame.columns:
        tod = np.asarray(frame.columns["tod_h"], float)
        if ((tod < 0) | (tod >= TOD_MAX_H)).any():
            raise InvalidInput("tod_h must be in [0, 24) [h]")
    if "dow" in frame.columns:
        dow = np.asarray(frame.columns["dow"], float)
        if ((dow < 0) | (dow > DOW_MAX) | (dow != np.round(dow))).any():
            raise InvalidInput("dow must be an integer in 0..6 (Monday = 0)")


class EstimatorService:
    def __init__(self, *, registry: Registry, artifacts: ArtifactStore,
                 source: TrainingSource | None, building: Building, nthread: int = 1,
                 cache_size: int = 32, max_predict_rows: int = 10_000,
                 alias_ttl_s: float = 1.0, training_lease_s: float = 60.0,
                 training_wait_s: float = 600.0) -> None:
        self.registry = registry
        self.artifacts = artifacts
        self.source = source
        self.building = building
        self.nthread = nthread
        self.cache_size = cache_size
        self.max_predict_rows = max_predict_rows
        self._cache: OrderedDict[tuple[str, int], LoadedModel] = OrderedDict()
        self._cache_lock = threading.Lock()
        # alias → (version, monotonic time read): this process's own moves update it at
        # once; another process's moves are seen after at most ``alias_ttl_s``.
        self.alias_ttl_s = alias_ttl_s
        self._aliases: dict[tuple[str, str], tuple[int, float]] = {}
        self.training_lease_s = training_lease_s
        self.training_wait_s = training_wait_s
        # Woken when a keyed training of this process ends, so a request waiting for it in
        # this process answers at once; one waiting for another process polls the registry.
        self._trainings_changed = threading.Condition()

    # ------------------------------------------------------------------------------ train

    def train_idempotent(self, name: str, req: TrainRequest, key: str
                         ) -> tuple[ModelVersion, bool]:
        """Train once per ``key``: the version the key's first training registered, and
        whether it was registered before this request (True) or by it (False).

        A repeat while that training runs (here or in another process on the registry) waits
        for it, up to ``training_wait_s``, then 503; a training whose process died (no
        heartbeat for ``training_lease_s``) is trained again by the next repeat.
        """
        sha = request_sha256(req)
        owner = f"{socket.gethostname()[:64]}:{os.getpid()}:{uuid.uuid4().hex[:16]}"
        deadline = time.monotonic() + self.training_wait_s
        while True:
            claim = self.registry.claim_training(name, key, sha, owner,
                                                 stale_after_s=self.training_lease_s)
            if claim.version is not None:
                return self.registry.get_version(name, claim.version), True
            if claim.mine:
                break
            left = deadline - time.monotonic()
            if left <= 0:
                raise Unavailable(
                    f"the training with Idempotency-Key {key!r} of model {name!r} is still "
                    f"running ({claim.owner}); send the same request again for its version",
                    retry_after_s=KEY_POLL_S * 8)
            with self._trainings_changed:
                self._trainings_changed.wait(min(KEY_POLL_S, left))
        try:
            with self._heartbeat(name, key, owner):
                return self._train(name, req, idempotency_key=key)
        except BaseException:
            self.registry.release_training(name, key, owner)
            raise
        finally:
            with self._trainings_changed:
                self._trainings_changed.notify_all()

    @contextlib.contextmanager
    def _heartbeat(self, name: str, key: str, owner: str) -> Iterator[None]:
        """Renew the claim of ``key`` while the training runs, from a thread of its own."""
        stop = threading.Event()
        every_s = self.training_lease_s / HEARTBEATS_PER_LEASE

        def beat() -> None:
            while not stop.wait(every_s):
                try:
                    if not self.registry.heartbeat_training(name, key, owner):
                        return
                except Exception:  # a failed beat is logged; the next one may succeed
                    log.exception("heartbeat of training %s/%s failed", name, key)

        thread = threading.Thread(target=beat, name=f"heartbeat-{name}", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def train(self, name: str, req: TrainRequest) -> ModelVersion:
        """Train both regressors from the selections → a new immutable version."""
        return self._train(name, req)[0]

    def _train(self, name: str, req: TrainRequest, *,
               idempotency_key: str | None = None) -> tuple[ModelVersion, bool]:
        """The training; with a claimed ``idempotency_key``, the version the key registered
        (this one, or one another attempt registered first) and whether it was before."""
        if self.source is None:
            raise Unavailable("no training source (datastore client) is configured")
        b = self.building
        resolved = resolve_selections(req.selections, req.as_of, b.site.timezone)
        for sel in resolved:
            if sel.start_utc and sel.end_utc and sel.start_utc >= sel.end_utc:
                raise EmptySelection(f"selection of run {sel.run_id!r} resolves to an empty "
                                     f"window [{sel.start_utc}, {sel.end_utc})",
                                     selection=sel.model_dump(mode="json"))
        log.info("training %s from %d selection(s)", name, len(resolved))
        try:
            data = self.source.training_data(TrainingQuery(selections=resolved))
        except NotFound as exc:
            # A selection of a run the datastore does not have holds no rows: the request's
            # fault (422 naming the selection), not a missing resource of this service.
            run_id = exc.extra.get("run_id")
            named = next((s for s in resolved if s.run_id == run_id), None)
            raise EmptySelection(
                f"selection of run {run_id!r} holds no training rows: {exc.detail}",
                selection=None if named is None else named.model_dump(mode="json")) from exc
        ds, dropped = dataset_from_training_data(data, b)
        if dropped:
            log.warning("training %s: dropped %d row(s) with non-finite values", name, dropped)
        ds = select_rows(ds, resolved)
        groups, n_fit, n_hold = train_groups(ds, req, b, nthread=self.nthread)
        all_features = sorted({f for g in groups for f in g.features})
        lineage = []
        loaded = []
        for g in groups:
            blob, fmt = g.regressor.to_artifact()
            ref = self.artifacts.put(blob, fmt)
            lineage.append(GroupLineage(
                group=g.group, spec=g.spec, features=g.features,
                zones=[b.zone_names[i] for i in g.zone_idx], zone_idx=g.zone_idx,
                train_mae_k=g.train_mae_k, holdout_mae_k=g.holdout_mae_k,
                fit_time_s=g.fit_time_s, artifact=ref))
            # serve what was stored, not the in-memory object
            loaded.append(LoadedGroup(g.features, np.asarray(g.zone_idx),
                                      load_regressor(g.spec.kind, blob, fmt, nthread=self.nthread)))
        runs, counts = np.unique(ds.run_id.astype(str), return_counts=True)
        draft = ModelVersion(
            name=name, version=1, created_utc=datetime.now(UTC), code_version=code_version(),
            building_fingerprint=b.fingerprint(), zone_names=b.zone_names,
            selections=req.selections, resolved_selections=resolved, as_of=req.as_of,
            holdout_fraction=req.holdout_fraction, refit_full=req.refit_full, seed=req.seed,
            n_rows=ds.n_rows, n_train=n_fit, n_holdout=n_hold,
            rows_per_run={str(r): int(c) for r, c in zip(runs, counts, strict=True)},
            data_start_utc=datetime.fromtimestamp(ds.time_ns[0] / 1e9, UTC),
            data_end_utc=datetime.fromtimestamp(ds.time_ns[-1] / 1e9, UTC),
            data_fingerprint_sha256=data_fingerprint(ds, all_features),
            source_fingerprint=getattr(data, "fingerprint", None) or None,
            groups=lineage, note=req.note,
        )
        mv, created = self.registry.register(draft, idempotency_key=idempotency_key)
        if not created:
            log.warning("model %s: the training with Idempotency-Key %s had been registered "
                        "as version %d by another attempt; this one is dropped", name,
                        idempotency_key, mv.version)
            return mv, True
        self._remember(LoadedModel(mv, loaded, all_features))
        log.info("model %s version %d: %d rows, fingerprint %s", name, mv.version, mv.n_rows,
                 mv.data_fingerprint_sha256[:12])
        return mv, False

    # ----------------------------------------------------------------------------- models

    def _remember(self, model: LoadedModel) -> None:
        key = (model.version.name, model.version.version)
        with self._cache_lock:
            self._cache[key] = model
            self._cache.move_to_end(key)
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)

    def load(self, name: str, version: int) -> LoadedModel:
        """The version's regressors, from the cache or from verified artifacts."""
        key = (name, version)
        with self._cache_lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        mv = self._live_version(name, version)
        groups = []
        for g in mv.groups:
            blob = self.artifacts.get(g.artifact)  # sha256-checked
            reg = load_regressor(g.spec.kind, blob, g.artifact.format, nthread=self.nthread)
            if reg.n_features != len(g.features) or reg.n_targets != len(g.zone_idx):
                raise CorruptArtifact(f"artifact {g.artifact.file} does not match its lineage")
            groups.append(LoadedGroup(g.features, np.asarray(g.zone_idx), reg))
        model = LoadedModel(mv, groups, sorted({f for g in mv.groups for f in g.features}))
        self._remember(model)
        return model

    def _live_version(self, name: str, version: int) -> ModelVersion:
        """The version's record; a soft-deleted version is :class:`Gone` (410) with it."""
        mv = self.registry.get_version(name, version)
        if mv.deleted:
            raise Gone(f"version {version} of model {name!r} was deleted; it cannot serve "
                       "or be aliased", version_record=mv.model_dump(mode="json"))
        return mv

    def list_models(self) -> list[ModelSummary]:
        return self.registry.list_models()

    def versions(self, name: str, include_deleted: bool = False) -> list[ModelVersion]:
        return self.registry.list_versions(name, include_deleted=include_deleted)

    def version(self, name: str, version: int) -> ModelVersion:
        return self.registry.get_version(name, version)

    def delete_version(self, name: str, version: int) -> ModelVersion:
        mv = self.registry.delete_version(name, version)
        with self._cache_lock:
            self._cache.pop((name, version), None)
        return mv

    # ---------------------------------------------------------------------------- aliases

    def set_alias(self, name: str, alias: str, version: int) -> Alias:
        """Promote / roll back: the target must load (artifact intact) before the alias moves."""
        self._live_version(name, version)
        self.load(name, version)
        moved = self.registry.set_alias(name, alias, version)
        self._aliases[(name, alias)] = (version, time.monotonic())
        return moved

    def alias_version(self, name: str, alias: str) -> int:
        hit = self._aliases.get((name, alias))
        now = time.monotonic()
        if hit is not None and now - hit[1] < self.alias_ttl_s:
            return hit[0]
        version = self.registry.alias_version(name, alias)
        self._aliases[(name, alias)] = (version, now)
        return version

    def get_alias(self, name: str, alias: str) -> Alias:
        return self.registry.get_alias(name, alias)

    # ---------------------------------------------------------------------------- predict

    def _resolve(self, req: PredictRequest) -> tuple[LoadedModel, list[str]]:
        if req.version is not None:
            return self.load(req.model, req.version), []
        assert req.alias is not None
        target = self.alias_version(req.model, req.alias)
        try:
            return self.load(req.model, target), []
        except (CorruptArtifact, NotFound, Gone) as exc:
            # The alias's target broke after it was promoted: the version it pointed at
            # before keeps serving, and the answer says so.
            for previous in self.registry.alias_history(req.model, req.alias):
                if previous == target:
                    continue
                try:
                    model = self.load(req.model, previous)
                except (CorruptArtifact, NotFound, Gone):
                    continue
                reason = (f"alias {req.alias!r} → version {target} cannot serve ({exc.detail}); "
                          f"version {previous}, its previous target, answered")
                log.error("model %s: %s", req.model, reason)
                return model, [reason]
            raise

    def predict(self, req: PredictRequest) -> Prediction:
        model, degraded = self._resolve(req)
        validate_features(req.features, model.features, self.max_predict_rows)
        eps = model.predict(req.features)
        if not np.isfinite(eps).all():
            raise InvalidInput("the features drive the model to non-finite residuals")
        mv = model.version
        return Prediction(model=mv.name, version=mv.version, eps_k=eps.tolist(),
                          alias=req.alias, zone_names=mv.zone_names, degraded=degraded)
