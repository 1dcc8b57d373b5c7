"""The gateway's trend log reaches the datastore (issue 29 item 7): the gateway app on an
accelerated clock samples while the datastore is down, keeps the samples, and delivers every
one of them once a datastore process answers on its port — with a token of scope ``control``
only, as for its set-point audit."""

from __future__ import annotations

import datetime as dt
import time
from collections import Counter
from contextlib import ExitStack
from pathlib import Path

from fastapi.testclient import TestClient
from gw_helpers import fast_mapping  # type: ignore[import-not-found]
from served_app import ServedApp, free_port  # type: ignore[import-not-found]

from services.datastore.app import create_app as datastore_app
from services.datastore.settings import DatastoreSettings
from services.gateway.app import GatewayPorts, create_app
from services.gateway.drivers.fake import FakeDriver, FakeField
from services.gateway.settings import GatewaySettings
from services.gateway.trends import TrendLog
from shared.auth import TOKEN_STORE_NAME, Scope, create_token
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.clock import SiteClock
from shared.fieldmap.mapping import PointKind, Protocol
from shared.forecast.persistence import PersistenceForecast
from shared.schemas.gateway import Quality
from shared.schemas.trends import TrendMode
from shared.tokens import TokenFileBody, write_private_json

DEV = "plant_modbus"
SIM_EPOCH = dt.datetime(2023, 3, 1, tzinfo=dt.UTC)
SPEED = 600.0            # a site minute every 0.1 s of wall time
REFUSED = "p_pv_kw"


class CountingDriver(FakeDriver):
    async def read_many(self, points):
        self.field.values["alive_counter"] = self.field.values.get("alive_counter", 0.0) + 1
        return await super().read_many(points)


def _until(pred, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def test_samples_wait_out_a_datastore_outage_and_arrive_once(tmp_path: Path) -> None:
    store = tmp_path / TOKEN_STORE_NAME
    token, _ = create_token(store, "gw-site", [Scope.CONTROL])
    token_file = tmp_path / "gw-token.json"
    write_private_json(token_file, TokenFileBody(current=token,
                                                 issued_utc=dt.datetime.now(dt.UTC)))
    port = free_port()
    m = fast_mapping(Protocol.modbus_tcp, control_cycle_s=1.0)
    f = FakeField(values={p.id: 0.0 for p in m.points})
    f.values["p_dem_kw"] = -250.0
    f.refused.add(REFUSED)
    settings = GatewaySettings(api_token="gateway-own-api-token-0123", token_store_file=store,
                               client_token_file=token_file,
                               gateway_audit_to_datastore=True, gateway_audit_id="site-a",
                               datastore_url=f"http://127.0.0.1:{port}",
                               gateway_trend_interval_s=60.0, gateway_tick_s=0.02,
                               gateway_start_utc=SIM_EPOCH, data_dir=tmp_path)
    clock = SiteClock.accelerated(SPEED, SIM_EPOCH)
    b = load_building()
    app = create_app(settings, ports=GatewayPorts.from_settings(
        settings, mapping=m, building=b, clock=clock, forecast=PersistenceForecast(b),
        drivers={DEV: CountingDriver(m.device(DEV), f)}))
    ds = datastore_app(DatastoreSettings(data_dir=tmp_path / "ds", database_url=None,
                                         db_schema=None, token_store_file=store))
    read_points = [p.id for p in m.points if p.kind is not PointKind.heartbeat]
    with ExitStack() as datastore_up:
        with TestClient(app):
            trends: TrendLog = app.state.trends
            queue = trends.remote.queue
            queue.flush_s = queue.max_backoff_s = 0.2
            # the datastore is away: the samples wait, the failures are counted
            _until(lambda: queue.failures >= 2 and trends.sampler.intervals >= 5)
            assert queue.sent == 0 and queue.pending() >= 5 * len(read_points)
            datastore_up.enter_context(ServedApp(ds, port))
            t0 = time.monotonic()
            assert queue.flush(30.0)
            delivered_s = time.monotonic() - t0
            _until(lambda: trends.sampler.intervals >= 12)
        # the gateway stopped: sampling ended, what was queued was delivered once more
        intervals = trends.sampler.intervals
        assert queue.pending() == 0 and queue.sent == intervals * len(read_points)
        reader = DatastoreClient(f"http://127.0.0.1:{port}", token=token)
        try:
            end = clock.now() + dt.timedelta(hours=1)
            got = {p: reader.read_trend(p, SIM_EPOCH, end, gateway="site-a", max_points=5000)
                   for p in read_points}
        finally:
            reader.close()
    assert delivered_s < 5.0
    for pid, series in got.items():
        assert series.mode is TrendMode.raw
        times = [s.time_utc for s in series.samples]
        assert len(times) == len(set(times)) == intervals, pid   # each once, none lost
        assert all(t.second == 0 and t.microsecond == 0 for t in times)
    assert Counter(s.quality for s in got[REFUSED].samples) == \
        Counter({Quality.comm_fail: intervals})
    assert all(s.value is None for s in got[REFUSED].samples)
    dem = [s for s in got["p_dem_kw"].samples if s.quality is Quality.good]
    assert dem and all(s.value == m.point("p_dem_kw").to_eng(-250.0) for s in dem)
