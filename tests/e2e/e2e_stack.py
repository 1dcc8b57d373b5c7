"""The e2e tests' stack: every service as its own process on free loopback ports."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from services.orchestrator.run.runner import StackClients
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    SERVICE_ORDER,
    ServiceHandles,
    ServiceSpec,
    free_ports,
    start_services,
    stop_services,
)


@contextlib.contextmanager
def stack_on_free_ports(settings: OrchestratorSettings) -> Iterator[ServiceHandles]:
    """Start the four services on free ports (never the defaults), stop them afterwards."""
    ports = free_ports(len(SERVICE_ORDER))
    specs = [ServiceSpec.default(n, p) for n, p in zip(SERVICE_ORDER, ports, strict=True)]
    handles = start_services(settings, specs=specs)
    try:
        yield handles
    finally:
        stop_services(handles)


def live_settings(settings: OrchestratorSettings, handles: ServiceHandles) -> OrchestratorSettings:
    """``settings`` pointed at a running stack, with its token."""
    return settings.model_copy(update={"api_token": handles.api_token,
                                       **handles.client_urls().model_dump()})


def stack_clients(settings: OrchestratorSettings, handles: ServiceHandles) -> StackClients:
    return StackClients.from_settings(live_settings(settings, handles))
