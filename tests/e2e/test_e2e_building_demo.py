"""`ems building-demo` end to end: every process started, cycles on the wall clock, a summary."""

from __future__ import annotations

import pytest

from services.gateway.vbuilding.demo import run_demo


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["modbus", "bacnet"])
def test_building_demo_runs_an_hour(tmp_path, protocol):
    # 6 s per step: room for a first cycle on a loaded machine (it must write within its step)
    s = run_demo(protocol=protocol, hours=1.0, speed=300.0, day="2023-01-16",
                 dataset="synthetic-seed42", compare=False, data_dir=tmp_path, lead_s=15.0)
    assert s.steps_expected == 2 and s.cycles == 2
    assert s.released_cycles == 0 and s.held_cycles == 0
    assert s.writes >= 2 * 18                   # every set-point of every cycle, audited
    assert s.plc_steps_local == 0               # the building never fell back
    assert 0.0 < s.rmse_k < 5.0 and s.rmse_steps == 2
    assert (tmp_path / "building-demo" / s.run_id / "summary.json").exists()
    if protocol == "bacnet":
        # the EMS commanded at 8 — set-points, enable, heartbeat — and nothing else did; its
        # stop relinquished every set-point: the PLC's own program at 16 commands them all
        bus = s.field_bus
        assert set(bus["writes_by_priority"]) == {"8"} and bus["writes_by_priority"]["8"] >= 36
        assert bus["relinquished_by_priority"] == {"8": 19}
        assert bus["commanded_at"]["16"] == 18      # all but q_rad_kw, which the plant derives
