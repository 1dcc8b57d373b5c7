"""The site clock: real time is the identity, an accelerated clock scales from its epochs."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta

import pytest
from pydantic import ValidationError

from shared.clock import ClockSettings, SiteClock

WALL0 = datetime(2026, 1, 1, 12, 0, tzinfo=UTC)
SIM0 = datetime(2023, 1, 15, 23, 0, tzinfo=UTC)


def test_accelerated_clock_maps_wall_to_simulated_time_and_back():
    c = SiteClock(speed=900.0, wall_epoch_utc=WALL0, sim_epoch_utc=SIM0)
    assert c.to_sim(WALL0 + timedelta(seconds=2)) == SIM0 + timedelta(minutes=30)
    assert c.to_wall(SIM0 + timedelta(hours=1)) == WALL0 + timedelta(seconds=4)
    assert c.wall_s(1800) == 2.0 and c.sim_s(2.0) == 1800
    assert c.step(SIM0, 1800, now=SIM0 + timedelta(minutes=59)) == 1
    assert c.step(SIM0, 1800, now=SIM0 - timedelta(seconds=1)) == -1
    assert c.step_time(SIM0, 1800, 3) == SIM0 + timedelta(minutes=90)


def test_real_time_clock_is_the_wall_clock():
    c = SiteClock()
    assert c.real_time
    before = datetime.now(UTC)
    assert before <= c.now() <= datetime.now(UTC)
    assert c.to_wall(SIM0) == SIM0
    stop = threading.Event()
    stop.set()
    assert c.wait(3600, stop) is True   # returns at once when stopped


def test_settings_round_trip_and_refuse_half_an_epoch():
    c = SiteClock(speed=1800.0, wall_epoch_utc=WALL0, sim_epoch_utc=SIM0)
    env = c.settings().environment()
    assert env["EMS_CLOCK_SPEED"] == "1800.0"
    s = ClockSettings(**{k.removeprefix("EMS_").lower(): v for k, v in env.items()})
    assert s.clock() == c
    with pytest.raises(ValidationError, match="go together"):
        ClockSettings(clock_wall_epoch_utc=WALL0)
    with pytest.raises(ValidationError, match="accelerated"):
        ClockSettings(clock_speed=10.0)
    assert ClockSettings().clock().real_time
