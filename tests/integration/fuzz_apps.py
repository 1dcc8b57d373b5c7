"""Every service's real app, in-process, wired to each other, for the fuzzing and its replay.

The controller and the ui talk to the real twin, estimator and datastore apps through
in-process clients; the gateway reads the in-memory field driver of the shipped Modbus example
on an accelerated site clock. Nothing listens on a port.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from fastapi import FastAPI
from fastapi.testclient import TestClient

from services.controller.adapters import EstimatorAdapter, GatewayAdapter, RecorderAdapter
from services.controller.app import ControllerPorts
from services.controller.app import create_app as controller_app
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as datastore_app
from services.datastore.settings import DatastoreSettings
from services.estimator.app import EstimatorPorts
from services.estimator.app import create_app as estimator_app
from services.estimator.settings import EstimatorSettings
from services.gateway.app import GatewayPorts
from services.gateway.app import create_app as gateway_app
from services.gateway.drivers.fake import FakeDriver, FakeField
from services.gateway.settings import GatewaySettings
from services.twin.app import create_app as twin_app
from services.twin.settings import TwinSettings
from services.ui.app import create_app as ui_app
from services.ui.settings import UiSettings
from services.ui.views import UiPorts
from shared.building import load_building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.clock import SiteClock
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import Protocol, parse_mapping
from shared.forecast.persistence import PersistenceForecast

TOKEN = "fuzz-token-0123456789"
"""The bearer token of every app (a gateway that writes needs 16 characters or more)."""
GATEWAY_EPOCH = dt.datetime(2023, 3, 1, tzinfo=dt.UTC)
GATEWAY_SPEED = 1800.0
"""The gateway's site clock: a step of 30 minutes per wall-clock second."""
GATEWAY_WAIT_S = 0.05
"""Longest wait of one ``POST advance`` [s]: the fuzzer's advances answer 409 with
``retry_after_s`` rather than wait out a step."""


def datastore(data_dir: Path) -> FastAPI:
    (data_dir / "ds").mkdir(parents=True, exist_ok=True)
    return datastore_app(DatastoreSettings(data_dir=data_dir / "ds", api_token=TOKEN))


def twin(data_dir: Path) -> FastAPI:
    return twin_app(TwinSettings(data_dir=data_dir / "twin", api_token=TOKEN))


def estimator(data_dir: Path, datastore_tc: TestClient) -> FastAPI:
    return estimator_app(EstimatorSettings(data_dir=data_dir / "est", api_token=TOKEN),
                         ports=EstimatorPorts(building=load_building(),
                                              training_source=DatastoreClient(
                                                  http=datastore_tc, token=TOKEN)))


def controller_ports(twin_tc: TestClient, estimator_tc: TestClient,
                     datastore_tc: TestClient) -> ControllerPorts:
    return ControllerPorts(
        building=load_building(),
        gateway=GatewayAdapter(TwinClient(http=twin_tc, token=TOKEN)),
        estimator=EstimatorAdapter(EstimatorClient(http=estimator_tc, token=TOKEN)),
        recorder=RecorderAdapter(DatastoreClient(http=datastore_tc, token=TOKEN)))


def controller(data_dir: Path, ports: ControllerPorts) -> FastAPI:
    return controller_app(ControllerSettings(data_dir=data_dir / "ctl", api_token=TOKEN),
                          ports=ports)


class CountingDriver(FakeDriver):
    """The in-memory device whose PLC counts its alive counter on every read (a frozen counter
    makes every reading stale)."""

    async def read_many(self, points):  # type: ignore[no-untyped-def]
        self.field.values["alive_counter"] = self.field.values.get("alive_counter", 0.0) + 1
        return await super().read_many(points)


def gateway() -> FastAPI:
    """The building gateway over the in-memory field of the shipped Modbus example: plausible
    readings (21 °C zones, 4.5 °C outside, the mean loads), a fast scan, no datastore audit."""
    building = load_building()
    mapping = load_example(Protocol.modbus_tcp)
    data = mapping.model_dump(mode="json", by_alias=True, exclude_none=True)
    data["devices"][0].update(scan_period_s=0.05, timeout_s=0.3, retries=0)
    mapping = parse_mapping(data, building)
    field = FakeField()
    for p in mapping.points:
        field.values[p.id] = 0.0
    readings = {f"theta_degc[{z}]": 21.0 for z in building.zone_names}
    readings |= {"e_bat_kwh": building.initial_state.e_bat_kwh, "theta_air_degc": 4.5,
                 "p_dem_kw": -building.plant.mean_load_kw}
    for z, mean in zip((building.zone_names[i] for i in building.server_idx),
                       building.plant.server_loads_mean_kw, strict=True):
        readings[f"p_server_kw[{z}]"] = -mean
    for name, value in readings.items():
        field.values[name] = mapping.point(name).to_raw(value)
    settings = GatewaySettings(api_token=TOKEN, gateway_audit_to_datastore=False,
                               gateway_max_advance_wait_s=GATEWAY_WAIT_S, gateway_tick_s=0.05,
                               gateway_start_utc=GATEWAY_EPOCH)
    clock = SiteClock.accelerated(GATEWAY_SPEED, GATEWAY_EPOCH + dt.timedelta(seconds=900))
    # a gateway that has run for a day: its persistence forecast has seen the site's readings
    # (before the first good one it answers 503, which a fuzzer counts as a server error)
    forecast = PersistenceForecast(building)
    servers = [-m for m in building.plant.server_loads_mean_kw]
    for k in range(-48, 0):
        forecast.record(GATEWAY_EPOCH + dt.timedelta(seconds=k * building.ocp.ts_s),
                        readings["theta_air_degc"], readings["p_dem_kw"], servers, 0.0)
    device = mapping.devices[0].id
    ports = GatewayPorts.from_settings(settings, mapping=mapping, building=building, clock=clock,
                                       drivers={device: CountingDriver(mapping.device(device),
                                                                       field)},
                                       forecast=forecast)
    return gateway_app(settings, ports=ports)


def ui(data_dir: Path, *, datastore_tc: TestClient, estimator_tc: TestClient,
       controller_tc: TestClient, twin_tc: TestClient) -> FastAPI:
    (data_dir / "ui").mkdir(parents=True, exist_ok=True)
    ports = UiPorts(datastore=DatastoreClient(http=datastore_tc, token=TOKEN),
                    estimator=EstimatorClient(http=estimator_tc, token=TOKEN),
                    controller=ControllerClient(http=controller_tc, token=TOKEN),
                    gateway=TwinClient(http=twin_tc, token=TOKEN))
    return ui_app(UiSettings(data_dir=data_dir / "ui", api_token=TOKEN), ports=ports)
