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


def test_a_held_clock_stands_until_started_then_runs_from_its_start(tmp_path):
    start_file = tmp_path / "clock-start.json"
    c = SiteClock.held(900.0, SIM0, start_file=start_file)
    assert not c.real_time and not c.started
    assert c.now() == SIM0 and c.to_sim(WALL0 + timedelta(hours=5)) == SIM0   # stands still
    assert c.step(SIM0, 1800) == 0
    # the earliest a later time can come: as if it started now (who sleeps looks again)
    before = datetime.now(UTC)
    assert c.to_wall(SIM0 + timedelta(minutes=30)) >= before + timedelta(seconds=2)
    # another process's copy, from the environment, starts with it through the file
    env = c.settings().environment()
    assert env["EMS_CLOCK_START_FILE"] == str(start_file)
    assert "EMS_CLOCK_WALL_EPOCH_UTC" not in env
    other = ClockSettings(**{k.removeprefix("EMS_").lower(): v for k, v in env.items()}).clock()
    assert other == c and not other.started
    assert c.start(WALL0) == WALL0
    assert c.started and other.started and other.wall_epoch() == WALL0
    assert other.to_sim(WALL0 + timedelta(seconds=2)) == SIM0 + timedelta(minutes=30)
    assert other.to_wall(SIM0 + timedelta(hours=1)) == WALL0 + timedelta(seconds=4)
    # once started it is an accelerated clock like any other, and starts only once
    assert c.settings().environment()["EMS_CLOCK_WALL_EPOCH_UTC"] == WALL0.isoformat()
    with pytest.raises(ValueError, match="already"):
        c.start()
    with pytest.raises(ValueError, match="only a held clock"):
        SiteClock.accelerated(900.0, SIM0).start()


def test_a_held_clock_in_one_process_needs_no_file():
    c = SiteClock.held(1800.0, SIM0)
    assert c.now() == SIM0
    with pytest.raises(ValueError, match="start file"):
        c.settings()          # it could not reach another process
    wall = c.start()
    assert c.to_sim(wall + timedelta(seconds=1)) == SIM0 + timedelta(minutes=30)


def test_sleep_until_on_a_held_clock_waits_for_the_start(tmp_path):
    c = SiteClock.held(1800.0, SIM0, start_file=tmp_path / "start.json")
    other = ClockSettings(clock_speed=1800.0, clock_sim_epoch_utc=SIM0,
                          clock_start_file=tmp_path / "start.json").clock()
    stop = threading.Event()
    threading.Timer(0.2, c.start).start()
    # half a step: 0.5 s of wall time after the start, which comes 0.2 s from now
    t0 = datetime.now(UTC)
    assert other.sleep_until(SIM0 + timedelta(minutes=15), stop) is False
    assert other.started and other.now() >= SIM0 + timedelta(minutes=15)
    assert datetime.now(UTC) - t0 >= timedelta(seconds=0.2 + 0.5 - 0.01)


def test_start_file_settings_are_checked(tmp_path):
    with pytest.raises(ValidationError, match="START_FILE"):
        ClockSettings(clock_speed=10.0, clock_start_file=tmp_path / "s.json")
    with pytest.raises(ValidationError, match="START_FILE"):
        ClockSettings(clock_speed=10.0, clock_start_file=tmp_path / "s.json",
                      clock_sim_epoch_utc=SIM0, clock_wall_epoch_utc=WALL0)
