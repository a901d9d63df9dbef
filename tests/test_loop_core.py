"""The synchronous closed loop (console.loop.core): what an experiment, a tuning trial and the bench
run, on the plant's own clock."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from console.loop.core import control_ticks
from controllers.mpc import LinearizedMPC
from plant import Command, Measurement, load_model
from plant.simulator import SimulatedPlant


class _Plant:
    """Records what the loop does to it."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.u = np.array([1.0, 2.0])

    def advance_to(self, t_s: float) -> None:
        self.calls.append(("advance_to", t_s))

    def read(self) -> Measurement:
        self.calls.append(("read",))
        t = self.calls[-2][1]  # x[0], the first joint's velocity, says when it was read
        return Measurement(t_s=t, q_rad=np.zeros(1), qd_rad_s=np.array([t]), p_plus_kpa=np.zeros(1),
                           p_minus_kpa=np.zeros(1))

    def write(self, command: Command):
        self.calls.append(("write", float(command.u[0])))
        return "written"


class _Controller:
    def __init__(self, plant: _Plant) -> None:
        self.plant = plant

    def reset(self, u: np.ndarray) -> None:
        self.plant.calls.append(("reset", tuple(u)))

    def step(self, x: np.ndarray, q_goal: np.ndarray) -> SimpleNamespace:
        self.plant.calls.append(("step", float(x[0]), float(q_goal[0])))
        return SimpleNamespace(u=np.array([10.0 * x[0], 0.0]))


def test_each_tick_reads_at_its_time_steps_towards_its_goal_and_writes_before_the_next() -> None:
    plant = _Plant()
    ticks = list(control_ticks(plant, _Controller(plant), lambda t: np.array([-t]), 3, 4.0,
                               timer=itertools.count(0.0, 0.5).__next__))
    assert plant.calls == [
        ("reset", (1.0, 2.0)),  # from the command the plant holds
        ("advance_to", 0.0), ("read",), ("step", 0.0, -0.0), ("write", 0.0),
        ("advance_to", 0.25), ("read",), ("step", 0.25, -0.25), ("write", 2.5),
        ("advance_to", 0.5), ("read",), ("step", 0.5, -0.5), ("write", 5.0),
    ]
    assert [t.k for t in ticks] == [0, 1, 2] and [t.t_s for t in ticks] == [0.0, 0.25, 0.5]
    assert all(t.step_s == 0.5 for t in ticks)  # the step's time on the timer it was given
    assert [t.status for t in ticks] == ["written"] * 3 and ticks[2].q_goal_rad[0] == -0.5


def test_bad_counts_and_rates_are_refused() -> None:
    plant = _Plant()
    with pytest.raises(ValueError, match="n_ticks"):
        next(control_ticks(plant, _Controller(plant), lambda t: np.zeros(1), -1, 100.0))
    with pytest.raises(ValueError, match="rate_hz"):
        next(control_ticks(plant, _Controller(plant), lambda t: np.zeros(1), 1, float("nan")))


def test_ct_mpc_on_the_grub_through_the_loop_settles_near_a_20_deg_step() -> None:
    """The loop with the real simulator and controller: a user's step, settled on (the thesis's
    weights stop about 1.4 deg short: their pressure-target term gamma pulls towards rest)."""
    sim = SimulatedPlant.create("grub")
    ctl = LinearizedMPC(load_model("grub"), "ct", 0.01, 30)
    goal = np.deg2rad([20.0])
    last = None
    for last in control_ticks(sim, ctl, lambda t: goal, 600, 100.0):
        pass
    assert last is not None and abs(np.rad2deg(last.measurement.q_rad[0]) - 20.0) < 2.0
    assert abs(last.measurement.qd_rad_s[0]) < 1e-3  # settled, not passing through
