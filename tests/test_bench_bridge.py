"""``softarm bench --bridge`` (console.bench_bridge) on a short run: the console's loop on the
simulator, then through rosbridge to the emulator in its own process. No timing is judged (the
machine is shared): that both phases measured, that the commands and the sensor data really
went through the bridge, and that the table shows it."""

from __future__ import annotations

import json
import math

import pytest

from console.bench_bridge import BridgeBenchConfig, format_bridge_bench, run_bridge_bench
from console.cli import main

KL_TOPICS = {"/king_louie/left_arm/pressures", "/vive/tracker_torso", "/vive/tracker_upper_arm",
             "/vive/tracker_forearm", "/vive/tracker_hand"}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "bridge.json"
    doc = run_bridge_bench(BridgeBenchConfig(duration_s=2.0, warm_up_s=1.0, hold_s=0.5, probe_writes=20,
                                             estop_tries=3), json_path=path)
    return doc, path


def test_both_phases_ran_the_loop_and_account_for_every_tick(bench) -> None:
    doc, path = bench
    assert json.loads(path.read_text())["config"]["plant"] == "king-louie"
    for phase in ("simulated", "bridge"):
        r = doc[phase]
        assert r["control_rate_asked_hz"] == 300.0
        assert r["control_ticks_per_s"] > 50.0, (phase, r)  # the loop ran (300 asked; not judged)
        assert 0.0 <= r["deadlines_met"] <= 1.0 and r["faults"] == 0
        for key in ("start_latency", "latency", "jitter", "step_time"):
            s = r[key]
            assert 0.0 <= s["p50_us"] <= s["p99_us"] <= s["max_us"] and math.isfinite(s["max_us"]), (phase, key)


def test_the_commands_and_the_sensors_went_through_the_bridge(bench) -> None:
    doc, _ = bench
    hw = doc["bridge"]
    assert hw["robot"]["commands_per_s"] > 50.0  # the robot received the loop's commands
    assert set(hw["topics"]) == KL_TOPICS
    for name, topic in hw["topics"].items():
        assert topic["messages"] > 0 and topic["rate_hz"] > 10.0, name
        assert hw["robot"]["published_hz"][name] > 10.0
    for name in KL_TOPICS - {"/king_louie/left_arm/pressures"}:  # stamped: their latency is known
        assert 0.0 < hw["topics"][name]["latency_ms"]["p50"] < 1000.0
    lat = hw["command_latency"]
    assert lat["writes"] == 20 and 0.0 < lat["p50_ms"] <= lat["p95_ms"] <= lat["max_ms"] < 2000.0


def test_the_estop_phase_times_each_request_to_the_robots_receipt_of_zeros(bench) -> None:
    doc, path = bench
    e = doc["bridge"]["estop"]
    assert json.loads(path.read_text())["bridge"]["estop"] == e
    assert e["tries"] == 3 and e["safe_state"] == "vent" and e["command_period_ms"] == pytest.approx(1e3 / 300)
    assert len(e["latencies_ms"]) == 3 and 0.0 < min(e["latencies_ms"])
    assert e["median_ms"] <= e["worst_ms"] == max(e["latencies_ms"]) < 2000.0
    # each try: the first command sent after the request was the vent, or the one tick under way, then it
    assert e["first_messages_safe"] + e["ticks_under_way_first"] == e["tries"]
    assert e["every_first_message_safe"] == (e["first_messages_safe"] == e["tries"])
    assert e["every_hold_safe"]  # nothing but 0 kPa once it had come, until released
    line = next(x for x in format_bridge_bench(doc).splitlines() if x.startswith("e-stop"))
    assert f"median {e['median_ms']:.2f} ms, worst {e['worst_ms']:.2f} ms" in line
    assert f"{e['first_messages_safe']}/3" in line


def test_the_table_puts_the_phases_side_by_side(bench) -> None:
    text = format_bridge_bench(bench[0])
    header = text.splitlines()[1]
    assert "simulated" in header and "through rosbridge" in header and "ratio" in header
    for label in ("control ticks / s", "deadlines met", "write latency", "command latency", "heartbeat timeouts"):
        assert label in text
    assert all(name in text for name in KL_TOPICS)


def test_bad_options_are_refused_before_anything_runs(capsys) -> None:
    with pytest.raises(ValueError, match="estop_tries"):
        BridgeBenchConfig(estop_tries=0)
    assert main(["bench", "--bridge", "--controller", "pid-magic"]) == 2
    assert "pid-magic" in capsys.readouterr().err
    assert main(["bench", "--bridge", "--duration", "-1"]) == 2
    assert "duration_s" in capsys.readouterr().err
    assert main(["bench", "--bridge", "--load"]) == 2
    assert "pick one" in capsys.readouterr().err
