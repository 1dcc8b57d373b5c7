"""Typed client of a building gateway (DESIGN §7, §11): the twin's API, served for a site.

The gateway API is the twin's (``shared/schemas/gateway.py``), so :class:`GatewayClient` is a
:class:`~shared.clients.twin.TwinClient` that names itself ``gateway`` in its errors. On a
``real_time`` gateway ``advance`` waits for the next step boundary (see the schema module).
"""

from __future__ import annotations

from shared.clients.twin import TwinClient

BUILDING_SIMULATION_ID = "building"
"""The id under which a building gateway serves its one building (EMS_SCHEDULE_SIMULATION_ID)."""


class GatewayClient(TwinClient):
    service = "gateway"
