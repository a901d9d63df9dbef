"""``softarm bench --soak`` (console.bench_soak) on a short run without extra loads: it drives
the emulated Grub through `softarm serve --hardware`, reports every field, and when the robot
is killed the console must show the latched safe state, keep answering and refuse the clear.
The latch count is reported, not judged (the machine is shared)."""

from __future__ import annotations

import pytest

from console.bench_soak import SoakConfig, format_soak_bench, run_soak_bench

pytestmark = pytest.mark.realtime  # the loop, its loads and its clients in processes of their own, on the wall clock


def test_a_short_soak_reports_and_the_robot_killed_leaves_the_console_safe_and_up() -> None:
    doc = run_soak_bench(SoakConfig(plant="grub", duration_s=3.0, cpu_hogs=0, chromium=False, poll_s=0.2))
    assert doc["commands_received"] > 300  # 300 Hz commands reached the robot
    assert set(doc["max_gap_ms"]) == {"/grub/imu", "/grub/pressures"}
    assert all(gap > 0 for gap in doc["max_gap_ms"].values())
    assert doc["latch_count"] == sum(x["count"] for x in doc["latches"])
    gone = doc["robot_gone"]
    assert gone["latched"] and gone["still_latched"], gone  # the safe state holds
    assert gone["safe_state"] == "vent" and gone["last_command"] == [0.0, 0.0]
    assert gone["console_answers"] and gone["clear_status"] == 409, gone  # no clear while the robot is gone
    assert "rosbridge" in gone["clear_detail"] or "stale" in gone["clear_detail"]
    table = format_soak_bench(doc)
    for label in ("watchdog latches", "longest gap", "heartbeat timeouts", "deadlines met", "robot killed"):
        assert label in table, label
