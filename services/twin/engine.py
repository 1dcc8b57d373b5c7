"""The twin's simulator port (DESIGN §3): what the twin service needs from a building model.

A :class:`TwinEngine` advances the building by one communication step with boundary signals and
commands held constant, reports what it measured and delivered, and snapshots its state as
bytes. Implementations: the C twin FMU (:mod:`services.twin.fmu_model`), a user-supplied FMU
through a mapping file (:mod:`services.twin.mapped_fmu`) and the pure-Python fake
(:mod:`services.twin.fake`). Plain data in and out; no HTTP, no pandas.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from shared.building import Building

# the port's commands, defined with the building API's input validation (the gateway's too)
from shared.schemas.points import Command as Command


@dataclass(frozen=True)
class Effects:
    """Which of the twin's extra effects (beyond the gray-box model) are on (DESIGN §3)."""

    mass_node: bool = True
    ground_seasonal: bool = True
    server_heat_metered: bool = True
    plug_heat: bool = True
    occupants: bool = True
    ventilation: bool = True
    sun: bool = True
    battery_losses: bool = True

    @classmethod
    def gray_box(cls) -> Effects:
        """Every extra effect off: the twin then is the gray-box model of DESIGN §2.2."""
        return cls(**{name: False for name in cls.__dataclass_fields__})


@dataclass(frozen=True)
class EngineOptions:
    seed: int = 0
    sensor_noise_sigma_k: float = 0.0
    effects: Effects = field(default_factory=Effects)
    theta_start_degc: tuple[float, ...] | None = None
    e_bat_start_kwh: float | None = None

    def with_noise(self, sigma_k: float) -> EngineOptions:
        return replace(self, sensor_noise_sigma_k=sigma_k)


@dataclass(frozen=True)
class BoundaryRow:
    """Boundary signals held over one step (DESIGN §4 columns)."""

    theta_air_degc: float
    theta_ground_degc: float
    p_dem_kw: float                 # ≤ 0, servers included
    p_pv_kw: float                  # ≥ 0
    occupancy: float                # [0, 1]
    p_server_kw: np.ndarray         # ≤ 0, one per server zone
    irr_facade_w_m2: np.ndarray     # one per zone


@dataclass(frozen=True)
class DeliveredValues:
    q_heat_kw: np.ndarray           # per building zone
    q_cool_kw: np.ndarray           # per zone
    p_bat_kw: float
    p_chp_kw: float
    q_rad_kw: float
    p_grid_kw: float


@dataclass(frozen=True)
class EngineOutputs:
    theta_degc: np.ndarray                  # measured zone temperatures (with sensor noise)
    e_bat_kwh: float
    delivered: DeliveredValues | None       # None before the first step
    theta_air_node_degc: np.ndarray | None = None
    theta_mass_degc: np.ndarray | None = None
    gains_kw: dict[str, float] = field(default_factory=dict)


class TwinEngine(Protocol):
    """One simulated building. Not thread-safe: the service serialises calls per simulation."""

    kind: str

    def step(self, boundary: BoundaryRow, command: Command, dt_s: float) -> None: ...

    def outputs(self) -> EngineOutputs: ...

    def get_state(self) -> bytes: ...

    def set_state(self, blob: bytes) -> None: ...

    def close(self) -> None: ...


EngineFactory = Callable[[Building, EngineOptions], TwinEngine]
"""Builds a fresh engine at the start state for a building and options."""
