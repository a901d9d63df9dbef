"""The real-time loop of console.runtime, around the real simulated plants."""

from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import wait_until

from console.runtime import Runtime
from plant.simulator import SimulatedPlant


class SlowPlant:
    """A real simulated Grub whose every step takes 3 ms of wall time: it cannot keep real time."""

    def __init__(self, name: str) -> None:
        self._sim = SimulatedPlant.create(name)

    def step(self) -> None:
        time.sleep(0.003)
        self._sim.step()

    def __getattr__(self, attr: str):
        return getattr(self._sim, attr)


def test_a_plant_slower_than_real_time_drops_its_backlog_and_stays_responsive() -> None:
    with Runtime("grub", controller="open-loop", plant_factory=SlowPlant, max_catch_up_steps=5) as rt:
        wait_until(lambda: rt.snapshot().stats.overruns > 0, "an overrun")
        # Still responsive: a command is taken and held.
        u = rt.command
        u[0] = 80.0
        assert rt.set_command(u)[0] == 80.0
        assert rt.snapshot().u[0] == 80.0
        wall_start = time.monotonic()
        t_start = rt.snapshot().measurement.t_s
        time.sleep(0.5)
        advanced_s = rt.snapshot().measurement.t_s - t_start
        # A tick never runs more than max_catch_up_steps behind; sim time lags the wall clock.
        assert 0.0 < advanced_s < time.monotonic() - wall_start


def test_command_is_held_and_validated_against_the_running_plant() -> None:
    with Runtime("king-louie", controller="open-loop") as rt:
        rest = rt.command
        assert np.allclose(rest, rt.rest_input())
        with pytest.raises(ValueError, match=r"u\[7\].*above.*137\.9 kPa"):
            rt.set_command([35.0] * 7 + [500.0])
        with pytest.raises(ValueError, match="finite"):
            rt.set_command([35.0] * 7 + [float("inf")])
        with pytest.raises(ValueError, match="expects 8"):
            rt.set_command([35.0])
        assert np.array_equal(rt.command, rest)


def test_unknown_plant_leaves_the_old_one_running() -> None:
    with Runtime("grub") as rt:
        serial = rt.snapshot().plant_serial
        with pytest.raises(ValueError, match="'hexapod'.*grub, king-louie, baxter"):
            rt.switch_plant("hexapod")
        snap = rt.snapshot()
        assert snap.plant == "grub" and snap.plant_serial == serial
        t0 = snap.measurement.t_s
        wait_until(lambda: rt.snapshot().measurement.t_s > t0 + 0.05, "sim time to advance")


def test_payload_is_validated_and_applied() -> None:
    with Runtime("grub") as rt:
        max_kg = rt.info.max_payload_kg
        for bad in (-0.1, float("nan"), max_kg + 1.0):
            with pytest.raises(ValueError, match="payload"):
                rt.set_payload(bad)
        assert rt.set_payload(max_kg) == pytest.approx(max_kg)
        assert rt.snapshot().payload_kg == pytest.approx(max_kg)


def test_stop_ends_the_thread_and_freezes_sim_time() -> None:
    rt = Runtime("grub")
    rt.start()
    wait_until(lambda: rt.snapshot().measurement.t_s > 0.05, "sim time to advance")
    rt.stop()
    rt.stop()  # idempotent
    assert not rt.running
    assert not rt.snapshot().stats.running
    t_stopped = rt.snapshot().measurement.t_s
    time.sleep(0.05)
    assert rt.snapshot().measurement.t_s == t_stopped
