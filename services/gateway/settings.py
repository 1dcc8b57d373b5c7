"""Gateway service settings (``EMS_`` prefix, DESIGN §8; issue #12 items 1, 3, 6)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator

from shared.settings import DEFAULT_PORTS, SECRET, ServiceSettings

GATEWAY_PORT = DEFAULT_PORTS["gateway"]   # 8706: 8705 is the orchestrator's


class GatewaySettings(ServiceSettings):
    """``EMS_GATEWAY_*`` (and the shared ``EMS_API_TOKEN``, ``EMS_BUILDING_FILE``, …)."""

    gateway_mapping_file: Path | None = Field(
        default=None, description="the point-mapping YAML (shared/data/gateway-points.*.yaml "
                                  "are examples); required")
    gateway_read_only: bool = Field(
        default=False, description="never write set-points, heartbeat or enable (monitoring); "
                                   "PUT inputs answers 409")
    gateway_host: str = Field(default="127.0.0.1",
                              description="the interface the gateway binds (checked: a "
                                          "non-loopback bind needs TLS)")
    gateway_port: int = Field(default=GATEWAY_PORT, ge=1, le=65535)
    gateway_tls_cert_file: Path | None = Field(default=None,
                                               description="TLS certificate (PEM) of the API")
    gateway_tls_key_file: Path | None = Field(default=None,
                                              description="TLS private key (PEM) of the API")
    gateway_min_token_chars: int = Field(default=16, ge=1,
                                         description="shortest API token accepted")
    gateway_start_utc: datetime | None = Field(
        default=None, description="step 0 of the building's step count (a step boundary); "
                                  "default: midnight UTC of the day the gateway starts")
    gateway_control_cycle_s: float | None = Field(
        default=None, gt=0, description="overrides the mapping's control_cycle_s (wall "
                                        "seconds; leases default to 1.5 cycles)")
    gateway_max_advance_wait_s: float = Field(
        default=60.0, ge=0, le=3600, description="longest wall-clock wait of one POST advance")
    gateway_seed: int = Field(default=0, ge=0, description="seed of the reconnect backoff")
    gateway_tick_s: float = Field(default=0.1, gt=0, le=5,
                                  description="period of the lease/ramp loop [s]")
    gateway_audit_to_datastore: bool = Field(
        default=True, description="send the audit trail to the datastore (EMS_DATASTORE_URL)")
    gateway_audit_id: str | None = Field(
        default=None, description="the gateway's name in the audit trail (default: the "
                                  "building's name)")
    gateway_opcua_password: Annotated[str | None, SECRET] = Field(
        default=None, description="the password of OPC UA devices with a username and no "
                                  "password of their own in the mapping (also "
                                  "EMS_GATEWAY_OPCUA_PASSWORD_FILE); never logged")
    datastore_url: str = Field(default="http://127.0.0.1:8701",
                               description="where the audit trail and the trend log go")
    gateway_trend_interval_s: float = Field(
        default=60.0, ge=0, le=86_400,
        description="the trend log: one sample of every read point per this many seconds of "
                    "site-clock time, sent to the datastore (GET /trends); 0 turns it off, as "
                    "EMS_GATEWAY_AUDIT_TO_DATASTORE=false does")

    @field_validator("gateway_trend_interval_s")
    @classmethod
    def _trend_interval(cls, v: float) -> float:
        if 0 < v < 1:
            raise ValueError("EMS_GATEWAY_TREND_INTERVAL_S is 0 (off) or at least 1 s")
        return v
