"""The site clock (DESIGN §11): real time at a site, an accelerated clock for a virtual building.

On a real site the building's time is the wall clock. A virtual building (``ems vbuilding``)
and the gateway and controller driving it run on an *accelerated* clock: simulated time
``sim_epoch_utc + (wall − wall_epoch_utc) · speed``. Every process of one accelerated run is
given the same ``EMS_CLOCK_*`` settings, so all of them agree on which step it is:
step k = ⌊(now − start) / ts⌋ on this clock, whichever process asks.

A *held* clock (``EMS_CLOCK_START_FILE``) stands at ``sim_epoch_utc`` until the file appears
and then runs from the wall-clock epoch written in it (:meth:`SiteClock.start`). Processes
started at different times — a slow one on a busy machine — get one clock whose step 0 begins
when the last of them is ready, not when the first was launched (``ems building-demo``).

:class:`SiteClock` satisfies the controller scheduler's ``Clock`` protocol: ``now()`` is
simulated time, ``wait(seconds)`` waits that many *simulated* seconds.
"""

from __future__ import annotations

import os
import tempfile
import threading
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

from pydantic import AwareDatetime, BaseModel, Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class ClockStart(BaseModel):
    """What a held clock's start file holds (JSON)."""

    wall_epoch_utc: AwareDatetime = Field(
        description="wall-clock time at which the simulated clock reads its sim epoch")


def start_held_clock(path: Path, wall_epoch_utc: datetime) -> None:
    """Start every held clock reading ``path``: write the file at once (rename, never half).

    :meth:`SiteClock.start` calls it; the file is written once (a held clock starts once).
    """
    text = ClockStart(wall_epoch_utc=wall_epoch_utc).model_dump_json()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_clock_start(path: Path) -> datetime | None:
    """The wall epoch in a start file, None while there is none."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    return ClockStart.model_validate_json(text).wall_epoch_utc.astimezone(UTC)


class ClockSettings(BaseSettings):
    """``EMS_CLOCK_SPEED``, ``EMS_CLOCK_WALL_EPOCH_UTC``, ``EMS_CLOCK_SIM_EPOCH_UTC``,
    ``EMS_CLOCK_START_FILE``."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    clock_speed: float = Field(default=1.0, gt=0, le=1e6,
                               description="simulated seconds per wall-clock second (1: real time)")
    clock_wall_epoch_utc: datetime | None = Field(
        default=None, description="wall-clock time at which the simulated clock reads "
                                  "clock_sim_epoch_utc (accelerated clocks only)")
    clock_sim_epoch_utc: datetime | None = Field(
        default=None, description="simulated time at clock_wall_epoch_utc")
    clock_start_file: Path | None = Field(
        default=None, description="a held clock: it stands at clock_sim_epoch_utc until this "
                                  "file appears, then runs from the wall epoch the file holds "
                                  "(JSON {\"wall_epoch_utc\": …}); instead of "
                                  "clock_wall_epoch_utc")

    @model_validator(mode="after")
    def _check(self) -> ClockSettings:
        if self.clock_start_file is not None:
            if self.clock_sim_epoch_utc is None or self.clock_wall_epoch_utc is not None:
                raise ValueError("EMS_CLOCK_START_FILE goes with EMS_CLOCK_SIM_EPOCH_UTC and "
                                 "instead of EMS_CLOCK_WALL_EPOCH_UTC")
        elif (self.clock_wall_epoch_utc is None) != (self.clock_sim_epoch_utc is None):
            raise ValueError("EMS_CLOCK_WALL_EPOCH_UTC and EMS_CLOCK_SIM_EPOCH_UTC go together")
        for t in (self.clock_wall_epoch_utc, self.clock_sim_epoch_utc):
            if t is not None and t.tzinfo is None:
                raise ValueError("clock epochs must be timezone-aware")
        if self.clock_speed != 1.0 and self.clock_sim_epoch_utc is None:
            raise ValueError("an accelerated clock (EMS_CLOCK_SPEED ≠ 1) needs "
                             "EMS_CLOCK_WALL_EPOCH_UTC (or EMS_CLOCK_START_FILE) and "
                             "EMS_CLOCK_SIM_EPOCH_UTC")
        return self

    def clock(self) -> SiteClock:
        return SiteClock(speed=self.clock_speed, wall_epoch_utc=self.clock_wall_epoch_utc,
                         sim_epoch_utc=self.clock_sim_epoch_utc, start_file=self.clock_start_file)

    def environment(self) -> dict[str, str]:
        """The ``EMS_CLOCK_*`` variables that give another process this clock."""
        env = {"EMS_CLOCK_SPEED": repr(self.clock_speed)}
        if self.clock_sim_epoch_utc is not None:
            env["EMS_CLOCK_SIM_EPOCH_UTC"] = self.clock_sim_epoch_utc.isoformat()
        if self.clock_wall_epoch_utc is not None:
            env["EMS_CLOCK_WALL_EPOCH_UTC"] = self.clock_wall_epoch_utc.isoformat()
        if self.clock_start_file is not None:
            env["EMS_CLOCK_START_FILE"] = str(self.clock_start_file)
        return env


@dataclass(frozen=True)
class SiteClock:
    """Simulated time from the wall clock; the identity (real time) without epochs.

    With ``sim_epoch_utc`` but no ``wall_epoch_utc`` the clock is *held*: it reads
    ``sim_epoch_utc`` until :meth:`start` is called on it, or, with ``start_file``, until that
    file holds the wall epoch (another process called :meth:`start` on its copy).
    """

    speed: float = 1.0
    wall_epoch_utc: datetime | None = None
    sim_epoch_utc: datetime | None = None
    start_file: Path | None = None
    # a held clock's wall epoch once it started (it starts once, for good)
    _started: list[datetime] = field(default_factory=list, compare=False, repr=False)

    @classmethod
    def accelerated(cls, speed: float, sim_epoch_utc: datetime,
                    wall_epoch_utc: datetime | None = None) -> SiteClock:
        """A clock reading ``sim_epoch_utc`` now (or at ``wall_epoch_utc``), ``speed`` × fast."""
        return cls(speed=speed, wall_epoch_utc=wall_epoch_utc or datetime.now(UTC),
                   sim_epoch_utc=sim_epoch_utc)

    @classmethod
    def held(cls, speed: float, sim_epoch_utc: datetime,
             start_file: Path | None = None) -> SiteClock:
        """A clock standing at ``sim_epoch_utc`` until :meth:`start` (here or via the file)."""
        return cls(speed=speed, sim_epoch_utc=sim_epoch_utc, start_file=start_file)

    @property
    def real_time(self) -> bool:
        return self.sim_epoch_utc is None

    def start(self, wall_epoch_utc: datetime | None = None) -> datetime:
        """Start a held clock: it reads its sim epoch at ``wall_epoch_utc`` (default now) and
        runs from there — in every process that reads the same start file."""
        if self.real_time or self.wall_epoch_utc is not None:
            raise ValueError("only a held clock is started")
        if self.wall_epoch() is not None:
            raise ValueError("this clock has started already")
        wall = (wall_epoch_utc or datetime.now(UTC)).astimezone(UTC)
        if self.start_file is not None:
            start_held_clock(self.start_file, wall)
        self._started.append(wall)
        return wall

    def wall_epoch(self) -> datetime | None:
        """When the simulated clock reads ``sim_epoch_utc``; None while a held clock waits."""
        if self.wall_epoch_utc is not None or self.real_time:
            return self.wall_epoch_utc
        if not self._started and self.start_file is not None:
            t = read_clock_start(self.start_file)
            if t is not None:
                self._started.append(t)
        return self._started[0] if self._started else None

    @property
    def started(self) -> bool:
        """False only for a held clock that has not started yet."""
        return self.real_time or self.wall_epoch() is not None

    def settings(self) -> ClockSettings:
        """This clock's settings; a held clock that has started gives its wall epoch."""
        wall = self.wall_epoch()
        if wall is None and not self.real_time and self.start_file is None:
            raise ValueError("a held clock without a start file cannot be given to another "
                             "process before it starts")
        return ClockSettings(clock_speed=self.speed, clock_wall_epoch_utc=wall,
                             clock_sim_epoch_utc=self.sim_epoch_utc,
                             clock_start_file=self.start_file if wall is None else None)

    def to_sim(self, wall: datetime) -> datetime:
        """The simulated time at wall-clock time ``wall`` (a held clock's: its sim epoch)."""
        if self.sim_epoch_utc is None:
            return wall.astimezone(UTC)
        w0 = self.wall_epoch()
        if w0 is None:
            return self.sim_epoch_utc
        return self.sim_epoch_utc + (wall - w0) * self.speed

    def to_wall(self, sim: datetime) -> datetime:
        """The wall-clock time at which the simulated clock reads ``sim``.

        For a held clock the earliest it can be: the time if the clock started now. Who
        sleeps until then looks at the clock again on waking.
        """
        if self.sim_epoch_utc is None:
            return sim.astimezone(UTC)
        w0 = self.wall_epoch() or datetime.now(UTC)
        return w0 + (sim - self.sim_epoch_utc) / self.speed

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
        stop = stop or threading.Event()
        while self.now() < sim:
            # a held clock's to_wall is a lower bound: wake, look again
            wall_left = (self.to_wall(sim) - datetime.now(UTC)).total_seconds()
            if stop.wait(max(wall_left, 0.0)):
                return True
        return stop.is_set()

    def step(self, start_utc: datetime, ts_s: float, now: datetime | None = None) -> int:
        """The step k = ⌊(now − start) / ts⌋ on this clock."""
        t = self.now() if now is None else now
        return int((t - start_utc).total_seconds() // ts_s)

    def step_time(self, start_utc: datetime, ts_s: float, k: int) -> datetime:
        """Simulated time at which step k begins."""
        return start_utc + timedelta(seconds=ts_s * k)
