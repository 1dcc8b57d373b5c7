"""The virtual building's field server for the discovery and commissioning tests: the one place
these tests import the virtual building from (it is moving into the twin's package)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import yaml

from services.orchestrator.stack.processes import free_ports
from shared.building import Building
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import GatewayMapping, Protocol

START = datetime(2023, 2, 1, tzinfo=UTC)
SPEED = 60.0   # one 30-min step every 30 s: values hold still during a test's reads


@dataclass
class ServedBuilding:
    mapping: GatewayMapping          # what it serves (``ems vbuilding --mapping-out``'s)
    fault: Callable[[str], None]     # inject a fault: none | stop | hang | zeros | freeze


@contextlib.contextmanager
def served_building(building: Building, protocol: Protocol) -> Iterator[ServedBuilding]:
    """The virtual building (fake twin, synthetic boundary) serving the shipped example of
    ``protocol`` on a free loopback port."""
    from services.twin.fake import fake_engine_factory
    from services.twin.field.config import accelerated
    from services.twin.field.plant import VirtualPlant
    from services.twin.field.runner import BuildingThread, VirtualBuilding
    from services.twin.synthetic import SyntheticBoundarySource
    from shared.clock import SiteClock

    port, = free_ports(1)
    mapping = accelerated(load_example(protocol, building), port=port, speed=SPEED)

    def make() -> VirtualBuilding:
        plant = VirtualPlant(building, fake_engine_factory,
                             SyntheticBoundarySource(building, seed=5), dataset="synthetic",
                             year=START.year, start_utc=START, engine_kind="fake",
                             sensor_noise_sigma_k=0.0)
        return VirtualBuilding(mapping, plant, SiteClock.accelerated(SPEED, START),
                               anchor_clock=True)

    with BuildingThread(make) as vb:
        yield ServedBuilding(mapping=mapping, fault=vb.inject)


def write_mapping_file(mapping: GatewayMapping, path: Path) -> Path:
    """The served mapping as a file (what ``ems vbuilding --mapping-out`` writes)."""
    data = mapping.model_dump(mode="json", by_alias=True, exclude_none=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path
