"""The real twin FMU, controller and datastore apps in process, and a RunDriver over them: the
stack of the short SO and S0i runs (issue 17). The estimator is never asked (S0, SO, S0i do
not train), so its client points nowhere."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from fastapi.testclient import TestClient

from services.controller.adapters import GatewayAdapter, OracleAdapter, RecorderAdapter
from services.controller.app import ControllerPorts
from services.controller.app import create_app as create_controller
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as create_datastore
from services.datastore.settings import DatastoreSettings
from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.twin.app import create_app as create_twin
from services.twin.settings import TwinSettings
from shared.building import Building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient

DATASET = "synthetic-seed42"
NOWHERE = "http://127.0.0.1:9"


@contextmanager
def in_process_driver(building: Building, data_dir: Path, tag: str, *,
                      oracle: bool = False) -> Iterator[tuple[RunDriver, DatastoreClient]]:
    """A RunDriver (sensor noise 0, seed 42, run tag ``tag``) and the datastore client;
    ``oracle``: the controller has the twin's residual oracle."""
    with TestClient(create_twin(TwinSettings(data_dir=data_dir, twin_engine="fmu"))) as twin_tc, \
            TestClient(create_datastore(DatastoreSettings(data_dir=data_dir, database_url=None,
                                                          db_schema=None))) as ds_tc:
        twin, ds = TwinClient(http=twin_tc), DatastoreClient(http=ds_tc)
        ports = ControllerPorts(building=building, gateway=GatewayAdapter(twin), estimator=None,
                                recorder=RecorderAdapter(ds),
                                oracle=OracleAdapter(twin) if oracle else None)
        with TestClient(create_controller(ControllerSettings(), ports=ports)) as ctl_tc:
            clients = StackClients(twin=twin, controller=ControllerClient(http=ctl_tc),
                                   estimator=EstimatorClient(NOWHERE), datastore=ds)
            yield RunDriver(clients, building, data_dir,
                            options=RunOptions(seed=42, sensor_noise_sigma_k=0.0, tag=tag)), ds
