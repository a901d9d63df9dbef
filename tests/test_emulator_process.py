"""EmulatorProcess (plant/hardware/emulator_process.py): the hardware emulator in a process
of its own, driven from Python as the end-to-end hardware tests and dry-run scripts do."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from conftest import process_alive
from plant.hardware.config import example_path, load_hardware_config
from plant.hardware.emulator import EmulatorError
from plant.hardware.emulator_process import EmulatorProcess
from plant.simulator import SimConfig, SimulatedPlant


def test_it_serves_the_robot_in_another_process_and_answers_for_it():
    config = load_hardware_config(example_path("grub"))
    with EmulatorProcess("grub", config, sim_config=SimConfig(initial_q_rad=(0.3,))) as emu:
        pid = emu._process.pid
        assert pid != os.getpid() and process_alive(pid)
        assert emu.url == f"ws://127.0.0.1:{emu.port}"
        time.sleep(0.3)
        stats = emu.stats()
        assert stats["plant"] == "grub" and stats["url"] == emu.url
        assert stats["topics"]["/grub/imu"]["published"] > 20  # publishing with nobody subscribed
        state = emu.sim_state()  # [q, qd, p+, p-]: vented, the joint has sagged from 0.3 rad in real time
        assert state.shape == (4,) and state[0] < 0.29 and stats["physics"]["t_s"] > 0.25
        np.testing.assert_allclose(emu.sim_u(), SimulatedPlant.create("grub").u)  # nothing commanded yet
        fault = emu.inject({"fault": "drop", "topic": "/grub/imu"})
        assert fault["id"] >= 1 and emu.stats()["faults"]
        emu.clear_faults()
        assert emu.stats()["faults"] == []
        assert emu.last_command_perf() is None  # nobody has commanded it
        assert emu.commands_after(0.0, None) == []  # and its command log says so
    deadline = time.monotonic() + 5.0
    while process_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not process_alive(pid)
    with pytest.raises(EmulatorError, match="not running"):
        emu.stats()


def test_bad_arguments_are_a_clear_error_and_leave_no_process():
    config = load_hardware_config(example_path("grub"))
    emu = EmulatorProcess("king-louie", config)  # the Grub's file for King Louie
    with pytest.raises(EmulatorError, match="is for 'grub'"):
        emu.start()
    assert emu._process.poll() is not None  # ended, not left behind
