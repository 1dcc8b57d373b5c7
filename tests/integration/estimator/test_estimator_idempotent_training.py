"""Idempotent training (issue 26 item 5): one version per ``Idempotency-Key``.

The estimator app in process (TestClient) with a real SQLite registry in the test's directory;
training data from the in-memory fake of the datastore port, wrapped so a test can hold a
training in flight and count how often data were read (= how often a training ran).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from services.estimator.app import EstimatorPorts, create_app
from services.estimator.core import EstimatorService, request_sha256
from services.estimator.registry import TrainingClaim, TrainingRow
from services.estimator.settings import EstimatorSettings
from services.estimator.sources import InMemoryTrainingSource
from services.estimator.synthetic import synthetic_run
from shared.building import load_building
from shared.clients.estimator import EstimatorClient
from shared.errors import InvalidInput, Unavailable
from shared.schemas.datastore import TrainingQuery
from shared.schemas.estimator import LinearSpec, Selection, TrainRequest

B = load_building()
DAYS = 10
KEY = "S1-2023-quick-synthetic-seed42.step-1872"


def _req(seed: int = 0) -> TrainRequest:
    return TrainRequest(selections=[Selection(run_id="s0-2022")], building=LinearSpec(),
                        seed=seed, note="S1 2023 step 1872")


class GatedSource:
    """The in-memory source, counting reads; ``hold()`` makes the next read wait for
    ``release`` (a training in flight), ``fail_next`` makes it fail like a datastore away."""

    def __init__(self, inner: InMemoryTrainingSource) -> None:
        self.inner = inner
        self.reads = 0
        self.entered = threading.Event()
        self.release = threading.Event()
        self.release.set()
        self.fail_next = False

    def hold(self) -> None:
        self.entered.clear()
        self.release.clear()

    def training_data(self, query: TrainingQuery):
        self.reads += 1
        if self.fail_next:
            self.fail_next = False
            raise Unavailable("datastore unreachable (the test's outage)")
        self.entered.set()
        assert self.release.wait(60), "the test never released the training"
        return self.inner.training_data(query)


@pytest.fixture
def source() -> GatedSource:
    return GatedSource(InMemoryTrainingSource(
        {"s0-2022": synthetic_run(B, datetime(2022, 1, 1, tzinfo=UTC), DAYS * 48, seed=1)}))


@pytest.fixture
def start(tmp_path: Path, source: GatedSource) -> Iterator[Callable[..., TestClient]]:
    """``start(**settings)``: an estimator on the test's registry (again: a restart)."""
    opened: list[TestClient] = []

    def make(**kw: object) -> TestClient:
        tc = TestClient(create_app(EstimatorSettings(data_dir=tmp_path, **kw),
                                   ports=EstimatorPorts(building=B, training_source=source)))
        tc.__enter__()
        opened.append(tc)
        return tc

    yield make
    for tc in opened:
        tc.__exit__(None, None, None)


def _post(tc: TestClient, req: TrainRequest, key: str | None = KEY, name: str = "m"):
    headers = {"Content-Type": "application/json"}
    if key is not None:
        headers["Idempotency-Key"] = key
    return tc.post(f"/models/{name}/versions", content=req.model_dump_json(), headers=headers)


def _service(tc: TestClient) -> EstimatorService:
    return tc.app.state.estimator  # type: ignore[attr-defined]


def test_two_concurrent_requests_with_one_key_train_once(start, source: GatedSource) -> None:
    tc = start()
    svc = _service(tc)
    waiting = threading.Event()
    claim = svc.registry.claim_training

    def seen_claim(*a, **kw) -> TrainingClaim:
        out = claim(*a, **kw)
        if not out.mine and out.version is None:
            waiting.set()   # the second request found the first one's training running
        return out

    svc.registry.claim_training = seen_claim  # type: ignore[method-assign]
    source.hold()
    answers: dict[str, object] = {}

    def send(tag: str) -> None:
        answers[tag] = _post(tc, _req())

    first = threading.Thread(target=send, args=("first",))
    first.start()
    assert source.entered.wait(60)            # the first is training
    second = threading.Thread(target=send, args=("second",))
    second.start()
    assert waiting.wait(60)                   # the second waits for it instead of training
    source.release.set()
    first.join(60)
    second.join(60)
    a, b = answers["first"], answers["second"]
    assert (a.status_code, b.status_code) == (201, 200), (a.text, b.text)  # type: ignore[attr-defined]
    assert b.headers["Idempotent-Replayed"] == "true"  # type: ignore[attr-defined]
    assert a.json() == b.json() and a.json()["version"] == 1  # type: ignore[attr-defined]
    assert source.reads == 1
    assert [v.version for v in EstimatorClient(http=tc).versions("m")] == [1]


def test_a_repeat_after_completion_and_after_a_restart_answers_the_same_version(
        start, source: GatedSource) -> None:
    tc = start()
    client = EstimatorClient(http=tc)
    mv = client.train("m", _req(), idempotency_key=KEY)
    again = _post(tc, _req())
    assert again.status_code == 200 and again.json() == mv.model_dump(mode="json")
    assert client.train("m", _req(), idempotency_key=KEY) == mv
    assert source.reads == 1
    # another key is another training; no key trains every time (as before)
    assert client.train("m", _req(), idempotency_key=KEY + ".b").version == 2
    assert client.train("m", _req()).version == 3
    tc.__exit__(None, None, None)

    restarted = start()                       # the key is in the registry, not in memory
    assert EstimatorClient(http=restarted).train("m", _req(), idempotency_key=KEY) == mv
    assert source.reads == 3
    assert [v.version for v in EstimatorClient(http=restarted).versions("m")] == [1, 2, 3]


def test_the_same_key_with_another_body_is_422_and_trains_nothing(start,
                                                                  source: GatedSource) -> None:
    tc = start()
    client = EstimatorClient(http=tc)
    client.train("m", _req(seed=1), idempotency_key=KEY)
    r = _post(tc, _req(seed=2))
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem")
    assert r.json()["field"] == "Idempotency-Key" and "another request body" in r.json()["detail"]
    with pytest.raises(InvalidInput):
        client.train("m", _req(seed=2), idempotency_key=KEY)
    assert source.reads == 1 and [v.version for v in client.versions("m")] == [1]
    # the key belongs to its model: another model may use it for its own training
    assert client.train("other", _req(seed=2), idempotency_key=KEY).version == 1


def test_a_failed_training_leaves_its_key_free(start, source: GatedSource) -> None:
    tc = start()
    source.fail_next = True
    r = _post(tc, _req())
    assert r.status_code == 503
    assert _post(tc, _req()).status_code == 201   # trained now, not replayed
    assert source.reads == 2


def test_a_claim_of_a_dead_process_passes_on_a_live_one_is_waited_for(
        start, source: GatedSource) -> None:
    tc = start(estimator_training_lease_s=5, estimator_training_wait_s=0.5)
    svc = _service(tc)
    sha = request_sha256(_req())
    assert svc.registry.claim_training("m", KEY, sha, "alive:1:x", stale_after_s=5).mine
    r = _post(tc, _req())                     # its owner beats: wait, then 503, no training
    assert r.status_code == 503 and "still running" in r.json()["detail"]
    assert source.reads == 0
    with svc.registry.engine.begin() as conn:  # the owner died a minute ago
        conn.execute(sa.update(TrainingRow).values(
            heartbeat_utc=datetime.now(UTC) - timedelta(minutes=1)))
    r = _post(tc, _req())
    assert r.status_code == 201 and r.json()["version"] == 1
    assert source.reads == 1
    assert _post(tc, _req()).json()["version"] == 1


def test_a_bad_key_is_422(start) -> None:
    tc = start()
    for bad in ("", "has space", "x" * 256, 'quo"te'):
        r = _post(tc, _req(), key=bad)
        assert r.status_code == 422, (bad, r.text)
    doc = tc.get("/openapi.json").json()["paths"]["/models/{name}/versions"]["post"]
    assert any(p["name"] == "Idempotency-Key" and p["in"] == "header"
               for p in doc["parameters"])
    assert "200" in doc["responses"] and "201" in doc["responses"]
