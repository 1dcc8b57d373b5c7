"""Faults of a real site, on the virtual building behind the gateway (issue #12 item 8).

Field server killed, hung, restarted serving zeros, frozen: the gateway marks the points
(comm_fail / stale) and the controller does not act on them. The controller stopped: the
set-points' lease ends and their fallback hands the plant to local control within 1.5 cycles.
The gateway killed: the virtual PLC's watchdog hands over to local control.

All on an accelerated clock (1800×: a 30-minute step is 1 s of wall clock; the mapping's
wall-clock durations shrink with it, see ``services.twin.field.config.accelerated``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
from virtual_site import (  # type: ignore[import-not-found]
    DEFAULT_START,
    SITE_TOKEN,
    Site,
    virtual_site,
)

from services.controller.adapters import GatewayAdapter
from services.controller.cycle import Controller
from services.controller.fakes import FakeRecorder
from services.controller.solving import OcpPool
from services.orchestrator.stack.processes import free_ports
from services.twin.fake import fake_engine_factory
from services.twin.field.config import accelerated, write_mapping
from services.twin.field.plant import Mode, VirtualPlant
from services.twin.field.runner import BuildingThread, Fault, VirtualBuilding
from services.twin.synthetic import SyntheticBoundarySource
from shared.building import Building
from shared.clients.gateway import GatewayClient
from shared.clock import SiteClock
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import PointKind, Protocol
from shared.schemas.controller import CycleRequest
from shared.schemas.gateway import Inputs, Quality

SPEED = 1800.0
WAIT_S = 30.0   # generous bound on a wait for a condition (returns as soon as it holds)


@pytest.fixture
def site(building, tmp_path) -> Iterator[Site]:
    with virtual_site(building, Protocol.modbus_tcp, tmp_path, speed=SPEED) as s:
        yield s


def _until(pred, timeout_s: float, every_s: float = 0.02) -> float | None:
    """Seconds until ``pred()`` holds, None if it did not within ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        time.sleep(every_s)
    return None


def _theta_quality(site: Site, building: Building) -> Quality:
    return site.client.measurements("building").quality_of(
        f"theta_degc[{building.zone_names[0]}]")


def _inputs(building: Building, k: int) -> Inputs:
    nb = len(building.building_idx)
    return Inputs(step=k, q_heat_kw=[20.0] * nb, q_cool_kw=[0.0] * nb + [-20.0] * 2,
                  p_bat_kw=5.0, p_chp_kw=40.0)


def _fresh_step(site: Site, after: int | None = None) -> int:
    """The current step (later than ``after``), waiting for the next one unless most of it
    lies ahead."""
    from datetime import UTC, datetime

    info = site.client.get_simulation("building")
    while after is not None and info.step <= after:   # the clock starts when the site is up:
        info = site.client.advance("building", info.step)   # a test may still be in step 0
    left = (site.clock.to_wall(info.next_step_utc) - datetime.now(UTC)).total_seconds()
    if left < 0.7 * site.step_wall_s():
        site.client.advance("building", info.step)
        time.sleep(0.1 * site.step_wall_s())
        return info.step + 1
    return info.step


def _cycle(site: Site, building: Building, recorder: FakeRecorder, controller: Controller,
           after: int | None = None):
    k = _fresh_step(site, after)
    return controller.run_cycle(CycleRequest(run_id="r", simulation_id="building", step=k))


def _controller(site: Site, building: Building) -> tuple[Controller, FakeRecorder]:
    rec = FakeRecorder()
    rec.add_run("r")
    return Controller(building, GatewayAdapter(site.client), None, rec, pool=OcpPool(building),
                      horizon_steps=8), rec


@pytest.mark.slow
def test_field_server_killed_is_comm_fail_then_good_again(site, building):
    site.building.inject(Fault.stop)
    assert _until(lambda: _theta_quality(site, building) is Quality.comm_fail,
                  WAIT_S) is not None
    ctl, rec = _controller(site, building)
    out = _cycle(site, building, rec, ctl)
    assert any(f.startswith("released_to_local_control") and "comm_fail" in f
               for f in out.degraded)           # no previous plan: nothing written
    site.building.inject(Fault.none)
    assert _until(lambda: not site.client.measurements("building").not_good(),
                  WAIT_S) is not None


@pytest.mark.slow
def test_a_hung_device_is_comm_fail_and_does_not_block_the_api(site, building):
    site.building.inject(Fault.hang)
    assert _until(lambda: _theta_quality(site, building) is Quality.comm_fail,
                  WAIT_S) is not None
    # answered from the cache while the device hangs, each with the point's comm_fail (how
    # fast is not asserted: that would measure the machine; benchmarks/ time the gateway)
    for _ in range(5):
        m = site.client.measurements("building")
        assert m.quality_of(f"theta_degc[{building.zone_names[0]}]") is Quality.comm_fail
    site.building.inject(Fault.none)
    assert _until(lambda: not site.client.measurements("building").not_good(),
                  WAIT_S) is not None


@pytest.mark.slow
def test_restart_with_zeros_is_stale_and_the_controller_does_not_act_on_it(site, building):
    ctl, rec = _controller(site, building)
    good = _cycle(site, building, rec, ctl)
    assert good.degraded == [] and good.record.theta_degc[0] > 10.0
    site.building.inject(Fault.zeros)
    # zeros are in the valid range; the alive counter standing at 0 makes them stale
    assert _until(lambda: _theta_quality(site, building) is Quality.stale, WAIT_S) is not None
    m = site.client.measurements("building")
    assert m.theta_degc[0] in (0.0, good.record.theta_degc[0]) or m.not_good()
    out = _cycle(site, building, rec, ctl, after=good.step)
    assert any(f.startswith(("held_previous_plan", "released_to_local_control"))
               and "stale" in f for f in out.degraded)
    assert out.record.cost_terms["state_not_good"] == 1.0
    site.building.inject(Fault.none)


@pytest.mark.slow
def test_frozen_values_with_a_stopped_alive_counter_are_stale(site, building):
    site.building.inject(Fault.freeze)
    waited = _until(lambda: _theta_quality(site, building) is Quality.stale, WAIT_S)
    alive = site.mapping.of_kind(PointKind.alive_counter)[0]
    # stale because the alive counter stood still for its staleness (the gateway's clock
    # decides, so no upper bound on the test's wait: that would measure the machine)
    assert waited is not None
    detail = site.client.measurements("building").quality[
        f"theta_degc[{building.zone_names[0]}]"].detail
    assert "alive counter" in (detail or ""), detail
    assert site.mapping.stale_after_s(alive) <= 2 * site.mapping.control_cycle_s
    site.building.inject(Fault.none)
    assert _until(lambda: _theta_quality(site, building) is Quality.good, WAIT_S) is not None


@pytest.mark.slow
def test_controller_stopped_the_lease_ends_and_the_fallback_runs_within_1_5_cycles(site, building):
    cycle_s = site.mapping.control_cycle_s                 # one step of wall clock
    k = _fresh_step(site)
    before_write = time.monotonic()
    site.client.put_inputs("building", _inputs(building, k))
    # the leases the gateway set run 1.5 cycles from the write (its arithmetic, not timed)
    status = site.http.get("/gateway/status", headers=site.auth).json()
    leases = [sp["lease_remaining_s"] for sp in status["setpoints"]
              if sp["lease_remaining_s"] is not None]
    assert leases and max(leases) <= 1.5 * cycle_s
    assert _until(lambda: site.building.state().mode is Mode.ems, WAIT_S) is not None
    # the controller writes nothing more: the lease ends, clear_enable runs — not before
    local = _until(lambda: site.building.state().mode is Mode.local, WAIT_S)
    assert local is not None
    assert time.monotonic() - before_write >= 1.5 * cycle_s
    assert site.building.state().reason == "enable point cleared"
    held = site.building.building._held                       # safe_value fallbacks
    assert _until(lambda: held["p_bat_kw"] == 0.0 and held["p_chp_kw"] == 0.0,
                  WAIT_S) is not None
    status = site.http.get("/gateway/status", headers=site.auth).json()
    assert status["fallbacks"] >= 1


@pytest.mark.slow
def test_gateway_killed_the_plcs_watchdog_hands_over_to_local_control(building, tmp_path):
    port, gw_port = free_ports(2)
    mapping = accelerated(load_example(Protocol.modbus_tcp, building), port=port, speed=SPEED)
    mapping_file = write_mapping(mapping, tmp_path / "mapping.yaml")
    clock = SiteClock.accelerated(SPEED, DEFAULT_START)

    def make() -> VirtualBuilding:
        plant = VirtualPlant(building, fake_engine_factory, SyntheticBoundarySource(building, 5),
                             dataset="synthetic", year=2023, start_utc=DEFAULT_START,
                             engine_kind="fake", sensor_noise_sigma_k=0.0)
        return VirtualBuilding(mapping, plant, clock)

    env = {**os.environ, **clock.settings().environment(),
           "EMS_GATEWAY_MAPPING_FILE": str(mapping_file), "EMS_API_TOKEN": SITE_TOKEN,
           "EMS_GATEWAY_START_UTC": DEFAULT_START.isoformat(), "EMS_DATA_DIR": str(tmp_path),
           "EMS_GATEWAY_AUDIT_TO_DATASTORE": "false", "EMS_GATEWAY_MAX_ADVANCE_WAIT_S": "10"}
    with BuildingThread(make) as vb:
        proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "services.gateway.app:create_app", "--factory",
             "--host", "127.0.0.1", "--port", str(gw_port), "--log-level", "warning"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True)
        try:
            client = GatewayClient(f"http://127.0.0.1:{gw_port}", token=SITE_TOKEN, timeout_s=5)
            assert _until(lambda: _answers(client), 30.0, 0.2) is not None
            assert _until(lambda: not client.measurements("building").not_good(), WAIT_S)
            k = client.get_simulation("building").step
            client.put_inputs("building", _inputs(building, k))
            assert _until(lambda: vb.state().mode is Mode.ems, WAIT_S) is not None
            os.killpg(proc.pid, signal.SIGKILL)          # no shutdown, no fallback: killed
            proc.wait(5)
            assert _until(lambda: vb.state().mode is Mode.local, WAIT_S) is not None
            # the watchdog handed over because no heartbeat came for its time (the PLC's
            # own reckoning; how soon the test saw it would measure the machine)
            state = vb.state()
            assert "heartbeat stopped" in state.reason
            assert state.heartbeat_age_s is not None
            assert state.heartbeat_age_s >= vb.building.watchdog_s
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


def _answers(client: GatewayClient) -> bool:
    try:
        client.get_simulation("building")
        return True
    except Exception:
        return False
