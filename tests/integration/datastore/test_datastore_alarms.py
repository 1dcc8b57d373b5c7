"""Alarms through the datastore (issue 30 item 1), on SQLite and PostgreSQL: a run whose zone
goes 8 K off its reference for more than the delay raises the alarm when its steps are
written; an operator acknowledges it (the record and the request audit trail name who and
which alarm); the zone comes back → cleared. The webhook (a local HTTP receiver) gets the
raise and the clear, late when it was down, and the URL's token is in no log line. A stale
point in the trend log raises too; bad input is 4xx and changes nothing."""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest
import sqlalchemy as sa
from alembic import command
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.db import Database, alembic_config
from services.datastore.settings import DatastoreSettings
from shared.auth import TOKEN_STORE_NAME, Scope, create_token
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError, ErrorCode
from shared.schemas.alarms import AlarmRule, Severity
from shared.schemas.datastore import RunCreate, StepRecord
from shared.schemas.gateway import Quality
from shared.schemas.trends import TrendSample

TS = timedelta(minutes=30)
ZONE = "office_north"
WEBHOOK_TOKEN = "hook-secret-" + uuid.uuid4().hex


def _step(k: int, t0: datetime, off_k: float = 0.0) -> StepRecord:
    b = load_building()
    n, nb = b.n_zones, len(b.building_idx)
    temps = [b.ocp.theta_set_degc if z.kind.value == "building" else 18.0 for z in b.zones]
    temps[b.zone_names.index(ZONE)] += off_k
    return StepRecord(step=k, time_utc=t0 + k * TS, warmup=False, theta_degc=temps,
                      e_bat_kwh=50.0, theta_air_degc=0.0, p_dem_kw=-100.0,
                      p_server_kw=[-10.0, -10.0], p_pv_kw=0.0, tod_h=0.0, dow=0,
                      q_heat_kw=[0.0] * nb, q_cool_kw=[0.0] * n, p_bat_kw=0.0, p_chp_kw=0.0,
                      p_grid_kw=100.0, x_hat_next_degc=temps, eps_tilde_0=[0.0] * n)


class Receiver:
    """A tiny webhook receiver: stores each POST's JSON; answers 503 while ``down``."""

    def __init__(self) -> None:
        self.bodies: list[dict[str, Any]] = []
        self.paths: list[str] = []
        self.down = False
        self.got = threading.Event()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers["Content-Length"]))
                if outer.down:
                    self.send_response(503)
                    self.end_headers()
                    return
                outer.paths.append(self.path)
                outer.bodies.append(json.loads(body))
                outer.got.set()
                self.send_response(204)
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook?token={WEBHOOK_TOKEN}"

    def events(self) -> list[dict[str, Any]]:
        return [e for b in self.bodies for e in b["events"]]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


@pytest.fixture
def api(settings: DatastoreSettings, tmp_path, receiver):
    store = tmp_path / TOKEN_STORE_NAME
    tokens = {s.value: create_token(store, f"t-{s.value}", [s])[0] for s in Scope}
    secured = settings.model_copy(update={"token_store_file": store,
                                          "alarm_webhook_url": receiver.url})
    with TestClient(create_app(secured)) as tc:
        clients = {name: DatastoreClient(http=tc, token=tok) for name, tok in tokens.items()}
        clients["app"] = tc  # type: ignore[assignment]
        yield clients


@pytest.fixture
def t0() -> datetime:
    """A time of the test's own (PostgreSQL's schema is shared by the session)."""
    return datetime(2023, 1, 2, tzinfo=UTC) + timedelta(hours=uuid.uuid4().int % 5000)


def _run(api, tag: str, t0: datetime) -> str:
    run_id = f"{tag}-{uuid.uuid4().hex[:8]}"
    api["control"].create_run(RunCreate(run_id=run_id, scenario=tag, year=2023,
                                        dataset="synthetic", building_fingerprint="abc",
                                        code_version="test"))
    return run_id


def _wait(receiver: Receiver, app: TestClient) -> list[dict[str, Any]]:
    assert app.app.state.alarm_webhook.queue.flush(10.0)
    return receiver.events()


def test_raise_ack_clear_with_the_audit_trail_and_the_webhook(api, receiver, tag, t0, caplog):
    caplog.set_level(logging.DEBUG)
    run_id = _run(api, tag, t0)
    ctl, app = api["control"], api["app"]
    # steps 0–1 at the reference, 2–7 8 K above it (3 h), then back
    steps = [_step(k, t0, 8.0 if 2 <= k <= 7 else 0.0) for k in range(12)]
    ctl.write_steps(run_id, steps[:3])
    assert api["read"].list_alarms(run_id=run_id) == []            # off 0 min: nothing yet
    ctl.write_steps(run_id, steps[3:5])                             # off 1 h at step 4
    (alarm,) = api["read"].list_alarms(run_id=run_id, active=True)
    assert (alarm.rule, alarm.subject, alarm.severity) == (AlarmRule.zone_band, ZONE,
                                                            Severity.warning)
    assert alarm.start_utc == t0 + 4 * TS and alarm.condition_since_utc == t0 + 2 * TS
    assert alarm.run_id == run_id and alarm.active and alarm.acked_by is None
    assert "+8.0 K" in alarm.text
    ctl.write_steps(run_id, steps[3:5])                  # re-sent: unchanged, nothing new
    assert len(api["read"].list_alarms(run_id=run_id)) == 1

    # acknowledge: operate only; the record and the audit trail say who and which alarm
    for who in ("read", "control"):
        with pytest.raises(EmsError) as err:
            api[who].ack_alarm(alarm.alarm_id)
        assert err.value.code is ErrorCode.FORBIDDEN
    before = datetime.now(UTC)
    acked = api["operate"].ack_alarm(alarm.alarm_id)
    assert acked.acked_by == "t-operate" and acked.acked_utc is not None
    assert before - timedelta(seconds=1) <= acked.acked_utc <= datetime.now(UTC)
    assert acked.active                                  # acknowledged, not ended
    again = api["admin"].ack_alarm(alarm.alarm_id)       # the first acknowledgement stays
    assert (again.acked_by, again.acked_utc) == (acked.acked_by, acked.acked_utc)
    deadline = time.monotonic() + 10      # the trail's records travel through its queue
    while True:
        trail = api["admin"].read_request_audit(route="/alarms/{alarm_id}/ack").records
        mine = [r for r in trail if r.resource_ids.get("alarm_id") == str(alarm.alarm_id)]
        if len(mine) >= 4 or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert [(r.principal, r.status, r.scope) for r in mine] == [
        ("t-read", 403, "operate"), ("t-control", 403, "operate"),
        ("t-operate", 200, "operate"), ("t-admin", 200, "operate")]

    # the condition goes: cleared at the first step back
    ctl.write_steps(run_id, steps[5:])
    (done,) = api["read"].list_alarms(run_id=run_id)
    assert not done.active and done.end_utc == t0 + 8 * TS and done.acked_by == "t-operate"
    assert api["read"].list_alarms(run_id=run_id, active=True) == []
    assert api["read"].list_alarms(run_id=run_id, since=t0 + 9 * TS) == []
    assert len(api["read"].list_alarms(run_id=run_id, since=t0 + 8 * TS)) == 1

    # the webhook got the raise and the clear, and its token is in no log line
    events = _wait(receiver, app)
    assert [(e["event"], e["alarm"]["alarm_id"]) for e in events] == [
        ("raised", alarm.alarm_id), ("cleared", alarm.alarm_id)]
    assert events[1]["alarm"]["end_utc"] is not None
    assert all(p.startswith("/hook?token=") for p in receiver.paths)
    assert WEBHOOK_TOKEN not in caplog.text


def test_a_down_receiver_delays_the_events_and_loses_none(api, receiver, tag, t0):
    receiver.down = True
    run_id = _run(api, tag, t0)
    steps = [_step(k, t0, -8.0 if 1 <= k <= 4 else 0.0) for k in range(7)]
    api["control"].write_steps(run_id, steps)            # raise and clear in one batch
    queue = api["app"].app.state.alarm_webhook.queue
    assert not queue.flush(1.0) and receiver.events() == []   # waiting, the write was not
    receiver.down = False
    assert queue.flush(15.0)
    got = [(e["event"], e["alarm"]["rule"]) for e in receiver.events()]
    assert got == [("raised", "zone_band"), ("cleared", "zone_band")]
    assert queue.failures >= 1


def test_a_point_stale_for_the_delay_raises_from_the_trend_log(api, tag, t0):
    gw = f"gw-{tag}"
    samples = [TrendSample(gateway=gw, point="p_pv_kw", time_utc=t0 + i * timedelta(minutes=1),
                           value=1.0, quality=Quality.good if i < 2 or i > 20 else Quality.stale)
               for i in range(25)]
    api["control"].write_trends(samples[:10])
    assert [a for a in api["read"].list_alarms() if a.source == f"gateway:{gw}"] == []
    api["control"].write_trends(samples[10:])
    (a,) = [a for a in api["read"].list_alarms() if a.source == f"gateway:{gw}"]
    assert (a.rule, a.subject, a.run_id) == (AlarmRule.point_quality, "p_pv_kw", None)
    assert a.start_utc == t0 + 17 * timedelta(minutes=1)      # stale from 2, 15 min delay
    assert a.end_utc == t0 + 21 * timedelta(minutes=1)


def test_bad_input_is_4xx(api):
    app: TestClient = api["app"]
    h = {"Authorization": f"Bearer {api['operate']._token}"}
    with pytest.raises(EmsError) as err:
        api["operate"].ack_alarm(2**31 - 2)
    assert err.value.code is ErrorCode.NOT_FOUND
    for path in ("/alarms/0/ack", "/alarms/x/ack"):
        assert app.post(path, headers=h).status_code == 422
    before = api["read"].list_alarms()
    for q in ("active=maybe", "since=yesterday", "since=2023-01-01T00:00:00",
              "run_id=a%20b", "limit=0"):
        assert app.get(f"/alarms?{q}", headers=h).status_code == 422, q
    assert api["read"].list_alarms() == before


def test_0006_adds_the_alarm_tables_and_downgrades(settings):
    if settings.db_schema:
        settings = settings.model_copy(update={"db_schema": settings.db_schema + "_m6"})
    db = Database(settings, migrate=False)
    try:
        db.upgrade("0005")
        with db.read() as conn:
            assert "alarms" not in sa.inspect(conn).get_table_names()
        db.upgrade("0006")
        with db.read() as conn:
            insp = sa.inspect(conn)
            assert {"alarms", "alarm_conditions"} <= set(insp.get_table_names())
            assert insp.get_pk_constraint("alarm_conditions")["constrained_columns"] == [
                "rule", "subject", "source"]
        cfg = alembic_config()
        with db.locked_begin() as conn:
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, "0005")
        with db.read() as conn:
            names = set(sa.inspect(conn).get_table_names())
            assert "alarms" not in names and "trend_samples" in names
        db.upgrade()
        assert db.current_revision() == "0006"
    finally:
        if settings.db_schema:
            with db.write() as conn:
                conn.execute(sa.text(f'DROP SCHEMA IF EXISTS "{settings.db_schema}" CASCADE'))
        db.dispose()


def test_a_webhook_url_other_than_http_is_refused_without_repeating_it():
    from pydantic import ValidationError

    from shared.errors import validation_summary
    with pytest.raises(ValidationError) as err:
        DatastoreSettings(alarm_webhook_url=f"ftp://h/?token={WEBHOOK_TOKEN}", api_token=None)
    line = validation_summary(err.value.errors())
    assert "EMS_ALARM_WEBHOOK_URL must be an http:// or https:// URL" in line
    assert WEBHOOK_TOKEN not in line
