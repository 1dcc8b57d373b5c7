"""EMS_PORT_OFFSET: a second stack on one machine listens on the default ports plus the offset."""

from __future__ import annotations

import pytest

from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import SERVICE_ORDER, UI_SERVICE, default_specs
from shared.settings import DEFAULT_PORTS


def test_default_ports_without_an_offset() -> None:
    assert {s.name: s.port for s in default_specs(ui=True)} == {
        n: DEFAULT_PORTS[n] for n in (*SERVICE_ORDER, UI_SERVICE)}


def test_the_offset_moves_every_port(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EMS_PORT_OFFSET", "100")
    offset = OrchestratorSettings().port_offset
    assert offset == 100
    specs = default_specs(ui=True, port_offset=offset)
    assert [s.port for s in specs] == [DEFAULT_PORTS[s.name] + 100 for s in specs]
    assert specs[0].port == 8801


def test_a_negative_offset_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EMS_PORT_OFFSET", "-1")
    with pytest.raises(ValueError, match="port_offset"):
        OrchestratorSettings()


def test_the_offset_moves_the_urls_a_client_probes(monkeypatch: pytest.MonkeyPatch) -> None:
    """A second stack's `ems study` must not find (and use) the first stack's services at the
    default URLs: the URLs not set explicitly move with the offset; one set explicitly stays."""
    monkeypatch.setenv("EMS_PORT_OFFSET", "500")
    monkeypatch.setenv("EMS_TWIN_URL", "http://10.0.0.5:9000")
    s = OrchestratorSettings()
    assert s.datastore_url == f"http://127.0.0.1:{DEFAULT_PORTS['datastore'] + 500}"
    assert s.controller_url == f"http://127.0.0.1:{DEFAULT_PORTS['controller'] + 500}"
    assert s.twin_url == "http://10.0.0.5:9000"
    monkeypatch.delenv("EMS_PORT_OFFSET")
    assert OrchestratorSettings().datastore_url == f"http://127.0.0.1:{DEFAULT_PORTS['datastore']}"
