"""`softarm serve --hardware FILE.toml`: the console drives a robot over rosbridge (issue 6).

The robot is the emulator (`plant.hardware.emulator_process.EmulatorProcess`, a process of
its own, on a free port); the console is a real `softarm serve` subprocess given a copy of the Grub's
example hardware file pointed at it. Checked: the console comes up on the robot and reports
its topics; a step goal moves the emulated joint; a dropped sensor latches the watchdog's safe
state (every chamber vented) and the fault is refused to clear while it lasts and clears after;
a robot that is not there stops the console at start-up with a clear error (exit 2).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT, call_json, free_port, get_json as get, send_json, wait_until
from test_browser import chromium  # noqa: F401 (a fixture)

from plant.hardware.config import example_path, load_hardware_config
from plant.hardware.emulator_process import EmulatorProcess

# The console, the emulator and Chromium share 2 cores here (in the full suite, beside pytest):
# give the watchdog and the robot's heartbeat timeout room for a stall (the robots' defaults are
# 50 ms and 100 ms; stalls of 110 ms and, as Chromium opened the page in a loaded run, 274 ms were
# seen here, and the watchdog rightly latched). The watchdog's timing has its own tests
# (test_hardware_plant, test_hardware_watchdog); this one is about the console showing it.
STALE_S = 1.0
HEARTBEAT_TIMEOUT_S = 2.0


def hardware_file(tmp_path: Path, port: int) -> Path:
    text = example_path("grub").read_text()
    text = re.sub(r"(?m)^port = 9090", f"port = {port}", text)
    text = re.sub(r"(?m)^stale_s = [0-9.]+ ", f"stale_s = {STALE_S} ", text)
    text = re.sub(r"(?m)^heartbeat_timeout_s = 0\.1 ", f"heartbeat_timeout_s = {HEARTBEAT_TIMEOUT_S} ", text)
    path = tmp_path / "grub-emulated.toml"
    path.write_text(text)
    config = load_hardware_config(path)
    assert (config.safety.stale_s, config.safety.heartbeat_timeout_s) == (STALE_S, HEARTBEAT_TIMEOUT_S)
    assert config.rosbridge.port == port and config.safety.heartbeat_timeout_s == HEARTBEAT_TIMEOUT_S
    return path


def post(url: str, body: dict | None = None) -> tuple[int, dict]:
    return call_json("POST", url, body or {})


def put(url: str, body: dict) -> dict:
    return send_json("PUT", url, body)


def wait_for_state(page, text: str, timeout_ms: float) -> None:
    """Wait for the Robot panel's state line to say ``text``; say what it said instead."""
    try:
        page.locator("#hardware-state", has_text=text).wait_for(timeout=timeout_ms)
    except Exception as err:  # noqa: BLE001 - playwright's TimeoutError: name what the page showed
        raise AssertionError(f"the Robot panel never said {text!r}; it says: "
                             f"{page.locator('#hardware-state').inner_text()!r}") from err


@pytest.fixture
def emulator():
    # the robot's heartbeat timeout as in the console's file (hardware_file)
    with EmulatorProcess("grub", load_hardware_config(example_path("grub")),
                         heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S) as emu:
        yield emu


@pytest.mark.browser
def test_the_console_drives_the_emulated_grub_and_its_watchdog_vents_on_a_dropped_sensor(
    emulator, tmp_path, start_serve, chromium, artifacts_dir  # noqa: F811
) -> None:
    path = hardware_file(tmp_path, emulator.port)
    with start_serve("--hardware", str(path), "--no-record") as served:
        served.wait_for_line(r"operator page:\s+(\S+)")
        api = served.base_url
        status = wait_until(lambda: (s := get(f"{api}/api/hardware"))["connected"] and s, "the connection")
        assert status["plant"] == "grub" and not status["fault"]
        assert set(status["topics"]) >= {"/grub/imu", "/grub/pressures"}
        assert get(f"{api}/api/health")["plant"] == "grub"
        code, answer = call_json("PUT", f"{api}/api/plant", {"name": "baxter"})
        assert code == 422 and "real grub" in answer["detail"]
        code, answer = post(f"{api}/api/run/pause")
        assert code == 422 and "cannot be paused" in answer["detail"]

        # CT-MPC on the robot: a 20 deg step moves the emulated joint
        put(f"{api}/api/goal", {"kind": "steps", "amplitude_deg": 20, "hold_s": 30})
        wait_until(lambda: get(f"{api}/api/state")["q_rad"][0] > 0.17, "the joint to follow the step", 30)

        # a dropped IMU: the watchdog latches the safe state, the chambers vent, the page says so
        status = get(f"{api}/api/hardware")
        assert not status["fault"], status["reason"]
        page = chromium.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(f"{api}/")
        wait_for_state(page, "watchdog ok", 30_000)
        assert page.locator("#hardware-topics tr", has_text="/grub/imu").count() == 1
        emulator.inject({"fault": "drop", "topic": "/grub/imu"})
        latched = wait_until(lambda: (s := get(f"{api}/api/hardware"))["fault"] and s, "the watchdog", 10)
        assert "imu" in latched["reason"]
        wait_for_state(page, "FAULT", 30_000)  # the page polls; a loaded run saw it take over 10 s
        page.locator("#status-panel").screenshot(path=str(artifacts_dir / "hardware-fault.png"))
        page.close()
        wait_until(lambda: get(f"{api}/api/hardware")["commands"]["last"] == [0.0, 0.0], "the vent", 10)
        code, answer = post(f"{api}/api/hardware/clear")
        assert code == 409 and "not cleared" in answer["detail"]
        emulator.clear_faults()
        wait_until(lambda: post(f"{api}/api/hardware/clear")[0] == 200, "the fault to clear", 15)
        wait_until(lambda: max(get(f"{api}/api/hardware")["commands"]["last"]) > 5.0, "control to resume", 15)
        assert served.interrupt() == 0, served.output()


def test_a_robot_that_is_not_there_stops_the_console_at_start_up(tmp_path) -> None:
    path = hardware_file(tmp_path, free_port())  # nothing listens there
    text = re.sub(r"(?m)^connect_timeout_s = 5\.0", "connect_timeout_s = 1.0", path.read_text())
    path.write_text(text)
    result = subprocess.run(
        [sys.executable, "-m", "console.cli", "serve", "--hardware", str(path), "--no-record",
         "--port", str(free_port()), "--viser-port", str(free_port())],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "softarm serve:" in result.stderr and "rosbridge" in result.stderr.lower()
    malformed = tmp_path / "bad.toml"
    malformed.write_text(example_path("grub").read_text().replace("[safety]", "[safety]\nstale_seconds = 1"))
    result = subprocess.run(
        [sys.executable, "-m", "console.cli", "serve", "--hardware", str(malformed), "--no-record"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2 and "stale_seconds" in result.stderr
