"""The site clock (DESIGN §11): real time at a site, an accelerated clock for a virtual building.

On a real site the building's time is the wall clock. A virtual building (``ems vbuilding``)
and the gateway and controller driving it run on an *accelerated* clock: simulated time
``sim_epoch_utc + (wall − wall_epoch_utc) · speed``. Every process of one accelerated run is
given the same ``EMS_CLOCK_*`` settings, so all of them agree on which step it is:
step k = ⌊(now − start) / ts⌋ on this clock, whichever process asks.

:class:`SiteClock` satisfies the controller scheduler's ``Clock`` protocol: ``now()`` is
simulated time, ``wait(seconds)`` waits that many *simulated* seconds.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class ClockSettings(BaseSettings):
    """``EMS_CLOCK_SPEED``, ``EMS_CLOCK_WALL_EPOCH_UTC``, ``EMS_CLOCK_SIM_EPOCH_UTC``."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    clock_speed: float = Field(default=1.0, gt=0, le=1e6,
                               description="simulated seconds per wall-clock second (1: real time)")
    clock_wall_epoch_utc: datetime | None = Field(
        default=None, description="wall-clock time at which the simulated clock reads "
                                  "clock_sim_epoch_utc (accelerated clocks only)")
    clock_sim_epoch_utc: datetime | None = Field(
        default=None, description="simulated time at clock_wall_epoch_utc")

    @model_validator(mode="after")
    def _check(self) -> ClockSettings:
        if (self.clock_wall_epoch_utc is None) != (self.clock_sim_epoch_utc is None):
            raise ValueError("EMS_CLOCK_WALL_EPOCH_UTC and EMS_CLOCK_SIM_EPOCH_UTC go together")
        for t in (self.clock_wall_epoch_utc, self.clock_sim_epoch_utc):
            if t is not None and t.tzinfo is None:
                raise ValueError("clock epochs must be timezone-aware")
        if self.clock_speed != 1.0 and self.clock_wall_epoch_utc is None:
            raise ValueError("an accelerated clock (EMS_CLOCK_SPEED ≠ 1) needs "
                             "EMS_CLOCK_WALL_EPOCH_UTC and EMS_CLOCK_SIM_EPOCH_UTC")
        return self

    def clock(self) -> SiteClock:
        return SiteClock(speed=self.clock_speed, wall_epoch_utc=self.clock_wall_epoch_utc,
                         sim_epoch_utc=self.clock_sim_epoch_utc)

    def environment(self) -> dict[str, str]:
        """The ``EMS_CLOCK_*`` variables that give another process this clock."""
        env = {"EMS_CLOCK_SPEED": repr(self.clock_speed)}
        if self.clock_wall_epoch_utc is not None and self.clock_sim_epoch_utc is not None:
            env["EMS_CLOCK_WALL_EPOCH_UTC"] = self.clock_wall_epoch_utc.isoformat()
            env["EMS_CLOCK_SIM_EPOCH_UTC"] = self.clock_sim_epoch_utc.isoformat()
        return env


@dataclass(frozen=True)
class SiteClock:
    """Simulated time from the wall clock; the identity (real time) without epochs."""

    speed: float = 1.0
    wall_epoch_utc: datetime | None = None
    sim_epoch_utc: datetime | None = None

    @classmethod
    def accelerated(cls, speed: float, sim_epoch_utc: datetime,
                    wall_epoch_utc: datetime | None = None) -> SiteClock:
        """A clock reading ``sim_epoch_utc`` now (or at ``wall_epoch_utc``), ``speed`` × fast."""
        return cls(speed=speed, wall_epoch_utc=wall_epoch_utc or datetime.now(UTC),
                   sim_epoch_utc=sim_epoch_utc)

    @property
    def real_time(self) -> bool:
        return self.wall_epoch_utc is None

    def settings(self) -> ClockSettings:
        return ClockSettings(clock_speed=self.speed, clock_wall_epoch_utc=self.wall_epoch_utc,
                             clock_sim_epoch_utc=self.sim_epoch_utc)

    def to_sim(self, wall: datetime) -> datetime:
        """The simulated time at wall-clock time ``wall``."""
        if self.wall_epoch_utc is None or self.sim_epoch_utc is None:
            return wall.astimezone(UTC)
        return self.sim_epoch_utc + (wall - self.wall_epoch_utc) * self.speed

    def to_wall(self, sim: datetime) -> datetime:
        """The wall-clock time at which the simulated clock reads ``sim``."""
        if self.wall_epoch_utc is None or self.sim_epoch_utc is None:
            return sim.astimezone(UTC)
        return self.wall_epoch_utc + (sim - self.sim_epoch_utc) / self.speed

    def now(self) -> datetime:
        """Simulated time now (UTC)."""
        return self.to_sim(datetime.now(UTC))

    def wall_s(self, sim_s: float) -> float:
        """Wall-clock seconds that ``sim_s`` simulated seconds take."""
        return sim_s / self.speed

    def sim_s(self, wall_s: float) -> float:
        """Simulated seconds that pass in ``wall_s`` wall-clock seconds."""
        return wall_s * self.speed

    def wait(self, seconds: float, stop: threading.Event) -> bool:
        """Wait ``seconds`` of simulated time; True if ``stop`` was set meanwhile."""
        return stop.wait(max(self.wall_s(seconds), 0.0))

    def sleep_until(self, sim: datetime, stop: threading.Event | None = None) -> bool:
        """Sleep until the simulated clock reads ``sim``; True if ``stop`` was set meanwhile."""
        wall_left = (self.to_wall(sim) - datetime.now(UTC)).total_seconds()
        if stop is not None:
            return stop.wait(max(wall_left, 0.0))
        if wall_left > 0:
            time.sleep(wall_left)
        return False

    def step(self, start_utc: datetime, ts_s: float, now: datetime | None = None) -> int:
        """The step k = ⌊(now − start) / ts⌋ on this clock."""
        t = self.now() if now is None else now
        return int((t - start_utc).total_seconds() // ts_s)

    def step_time(self, start_utc: datetime, ts_s: float, k: int) -> datetime:
        """Simulated time at which step k begins."""
        return start_utc + timedelta(seconds=ts_s * k)
