"""``ems compare``: two runs' step records side by side (issue 18, reproducibility).

The I/O around :func:`services.orchestrator.study.records.compare_runs`: each run is read from the datastore of its
data directory — the one ``ems up`` runs there, or else one started for the read on a free port
and stopped afterwards.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    ServiceSpec,
    free_ports,
    load_handles,
    start_services,
    stop_services,
)
from services.orchestrator.study.records import RunComparison, compare_runs
from shared.clients.datastore import DatastoreClient


@contextlib.contextmanager
def datastore_of(settings: OrchestratorSettings) -> Iterator[DatastoreClient]:
    """A client of the datastore that holds ``settings.data_dir``'s runs."""
    with contextlib.ExitStack() as stack:
        handles = load_handles(settings.data_dir)
        if handles is None or "datastore" not in handles.services or \
                not handles.services["datastore"].alive():
            spec = ServiceSpec.default("datastore", free_ports(1, settings.host)[0])
            handles = start_services(settings, specs=[spec], write_state=False)
            stack.callback(stop_services, handles)
        client = DatastoreClient(handles.url("datastore"), token=handles.api_token,
                                 timeout_s=settings.http_timeout_s,
                                 tls=handles.client_tls or settings.client_tls())
        stack.callback(client.close)
        yield client


def compare_stored_runs(run_a: str, run_b: str, settings_a: OrchestratorSettings,
                        settings_b: OrchestratorSettings) -> RunComparison:
    """Read both runs' records (a run may be in two data directories) and compare them."""
    with datastore_of(settings_a) as client:
        records_a = client.read_steps(run_a)
        records_b = client.read_steps(run_b) if _same_dir(settings_a, settings_b) else None
    if records_b is None:
        with datastore_of(settings_b) as client:
            records_b = client.read_steps(run_b)
    return compare_runs(records_a, records_b, run_a=run_a, run_b=run_b)


def _same_dir(a: OrchestratorSettings, b: OrchestratorSettings) -> bool:
    return Path(a.data_dir).resolve() == Path(b.data_dir).resolve() and \
        a.database_url == b.database_url
