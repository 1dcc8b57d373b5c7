"""`ems building-demo` end to end: every process started, cycles on the wall clock, a summary."""

from __future__ import annotations

import pytest

from services.orchestrator.building.demo import run_demo


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["modbus", "bacnet"])
def test_building_demo_runs_an_hour(tmp_path, with_datasets, protocol):
    with_datasets(tmp_path)
    # 6 s per step, the cycle 1.8 s into it; the clock starts when every process is ready,
    # so a slow start on a busy machine does not eat into the first step
    s = run_demo(protocol=protocol, hours=1.0, speed=300.0, day="2023-01-16",
                 dataset="synthetic-seed42", compare=False, data_dir=tmp_path)
    assert s.steps_expected == 2 and s.cycles == 2
    assert s.released_cycles == 0 and s.held_cycles == 0
    assert s.writes >= 2 * 18                   # every set-point of every cycle, audited
    assert s.plc_steps_local == 0               # the building never fell back
    assert 0.0 < s.rmse_k < 5.0 and s.rmse_steps == 2
    assert (tmp_path / "building-demo" / s.run_id / "summary.json").exists()
    # who did what (issue 28): the demo's writes are in the request audit trail — the run
    # made, each cycle's set-points written through the gateway and its step recorded
    assert s.audited["datastore api-token POST /runs 201"] == 1
    assert s.audited["gateway api-token PUT /simulations/{sim_id}/inputs 200"] == s.cycles
    assert s.audited["datastore api-token POST /runs/{run_id}/steps 200"] == s.cycles
    if protocol == "bacnet":
        # the EMS commanded at 8 — set-points, enable, heartbeat — and nothing else did; its
        # stop relinquished every command of its own (19 set-points, the enable and the
        # heartbeat): none is left at 8, the PLC's own program at 16 commands the set-points
        bus = s.field_bus
        assert set(bus["writes_by_priority"]) == {"8"} and bus["writes_by_priority"]["8"] >= 36
        assert bus["relinquished_by_priority"] == {"8": 21}
        assert "8" not in bus["commanded_at"]
        assert bus["commanded_at"]["16"] == 18      # all but q_rad_kw, which the plant derives
