"""Orchestrator settings (DESIGN §8): where the services are, and how ``ems up`` starts them.

The same ``EMS_`` variable names as every service: ``EMS_API_TOKEN``, ``EMS_DATA_DIR``,
``EMS_BUILDING_FILE``, the four ``EMS_*_URL`` and ``EMS_DATABASE_URL``.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from shared.settings import DEFAULT_PORTS, SECRET, ClientUrls, ServiceSettings


class OrchestratorSettings(ServiceSettings, ClientUrls):
    """Settings of ``ems up`` / ``ems study`` / ``ems report``.

    The ``*_url`` fields say where already running services are (docker-compose, another
    host). ``ems up`` ignores them: it starts the services itself on ``host`` and the
    default ports (plus ``port_offset``), and hands each one the URLs of the others.
    """

    database_url: Annotated[str | None, SECRET] = Field(
        default=None,
        description="the datastore's SQLAlchemy URL for `ems up` (or from the file "
        "EMS_DATABASE_URL_FILE); default: an SQLite file in data_dir",
    )
    host: str = Field(default="127.0.0.1", description="interface `ems up` binds the services to")
    port_offset: int = Field(
        default=0, ge=0, le=50_000,
        description="`ems up` (and a stack `ems run`/`ems study` start for themselves) listens "
        "on the default ports (8701–8704, the page 8707) plus this: a second stack on one "
        "machine")
    ready_timeout_s: float = Field(
        default=120.0, gt=0, description="how long `ems up` waits for every /ready"
    )
    stop_timeout_s: float = Field(
        default=10.0, gt=0, description="grace period after SIGTERM before `ems down` kills"
    )
    service_log_level: str = Field(default="info", pattern="^(critical|error|warning|info|debug)$")
    access_log: bool = Field(default=False, description="uvicorn access logs (one line a request)")
    controller_workers: int = Field(
        default=2, ge=1, le=8,
        description="controller processes under `ems up` (parallel runs share its solves)",
    )
    auto_restart: bool = Field(
        default=True, description="the supervisor restarts a service that exits or is killed"
    )
    restart_backoff_s: float = Field(
        default=0.5, gt=0, le=60,
        description="first wait before restarting a dead service [s]; doubles per crash",
    )
    restart_backoff_max_s: float = Field(
        default=30.0, gt=0, le=3600, description="longest wait before a restart [s]"
    )
    service_wait_s: float = Field(
        default=300.0, gt=0, le=86_400,
        description="how long a step of `ems run`/`ems study` waits for a service it needs "
        "(EMS_SERVICE_WAIT_S): it sends the same step again meanwhile, with a note in the "
        "progress; past it the run stops, resumable [s]")
    train_timeout_s: float = Field(
        default=600.0, gt=0, le=86_400,
        description="read timeout of a training request (EMS_TRAIN_TIMEOUT_S): a training "
        "takes longer than other requests on a loaded machine; a retry after a time-out "
        "sends the same Idempotency-Key and gets the same version [s]")
    restart_stable_s: float = Field(
        default=30.0, gt=0,
        description="uptime after which a service's backoff starts again from the first [s]",
    )
    token_grace_s: float = Field(
        default=600.0, ge=0, le=7 * 86400,
        description="after `ems token rotate` (or a new EMS_API_TOKEN), how long every service "
        "still accepts the old token [s]",
    )

    @model_validator(mode="after")
    def _urls_follow_the_offset(self) -> OrchestratorSettings:
        """With a port offset, a service URL not set explicitly is the offset default one: a
        second stack's client never probes (and uses) the first stack's services."""
        if self.port_offset:
            for name in ClientUrls.model_fields:
                service = name.removesuffix("_url")
                if name not in self.model_fields_set and service in DEFAULT_PORTS:
                    self.__dict__[name] = (f"http://127.0.0.1:"
                                           f"{DEFAULT_PORTS[service] + self.port_offset}")
        return self

