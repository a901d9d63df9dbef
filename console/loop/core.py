"""The synchronous closed loop: a controller against a stepped plant, tick by tick, on the
plant's own clock.

An experiment (:mod:`console.experiments.runner`, and through it every tuning trial), the
bench (:mod:`console.bench`) and the tests run a controller against a simulated plant with
no wall clock in between: at each control tick ``k`` the plant integrates up to
``t = k / rate`` (:meth:`plant.simulator.SimulatedPlant.advance_to`), is read, the
controller steps towards the goal at ``t``, and its command is written; it takes effect at
the next physics step, as on the real valves. :func:`control_ticks` is that loop, written
once; it yields a :class:`Tick` per control period, which the caller records, times or
scores. The result depends on nothing but the plant, the controller and the goal: the same
on a loaded machine as on an idle one.

The console's real-time loop (:meth:`console.runtime.Runtime.advance` on a simulated clock,
its thread on the wall clock) runs the same read-step-write cycle with what a live robot
needs around it: the e-stop, the goal script's events, pause, deadline accounting and a
controller fault turned into the safe command (:class:`console.control.ClosedLoop`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from controllers.mpc import ControlOutput
from plant.interface import Command, Measurement, WriteStatus

__all__ = ["SteppedController", "SteppedPlant", "Tick", "control_ticks"]


class SteppedPlant(Protocol):
    """A plant that moves only when told: the simulators (the Python and the compiled one)."""

    @property
    def u(self) -> np.ndarray:
        """The command it holds."""
        ...

    def advance_to(self, t_s: float) -> None:
        """Integrate up to the last physics step at or before ``t_s``."""
        ...

    def read(self) -> Measurement: ...

    def write(self, command: Command) -> WriteStatus: ...


class SteppedController(Protocol):
    """What the loop needs of a controller (:mod:`controllers.registry`'s)."""

    def reset(self, u: np.ndarray) -> None: ...

    def step(self, x: np.ndarray, q_goal: np.ndarray) -> ControlOutput: ...


@dataclass(frozen=True)
class Tick:
    """What one control tick did.

    Attributes:
        k: the tick's index (0 first).
        t_s: its time, ``k / rate_hz``, s.
        measurement: the plant read at ``t_s``.
        q_goal_rad: the goal the controller tracked.
        output: the controller's step (its command ``output.u``, written to the plant, and plan).
        step_s: the step's compute time by the loop's timer, s.
        status: what the plant made of the command.
    """

    k: int
    t_s: float
    measurement: Measurement
    q_goal_rad: np.ndarray
    output: ControlOutput
    step_s: float
    status: WriteStatus


def control_ticks(
    plant: SteppedPlant,
    controller: SteppedController,
    goal: Callable[[float], np.ndarray],
    n_ticks: int,
    rate_hz: float,
    *,
    step: Callable[[np.ndarray, np.ndarray], ControlOutput] | None = None,
    timer: Callable[[], float] = time.perf_counter,
) -> Iterator[Tick]:
    """Run ``controller`` against ``plant`` for ``n_ticks`` control periods at ``rate_hz``.

    The controller is reset to the command the plant holds first (a controller that was run
    before keeps what it learned, e.g. an adaptive law's theta, and drops only its last plan).
    Each tick: the plant to ``t = k / rate_hz``, read it, step towards ``goal(t)``, write the
    command; then the :class:`Tick` is yielded (the command is already written, so a caller
    that stops iterating leaves the plant holding the last one).

    Args:
        goal: the goal joint angles at a time, rad (every joint of the plant).
        step: what steps the controller (default ``controller.step``; the bench passes a
            staged step that times each stage).
        timer: the clock the step's compute time is read on.
    """
    if n_ticks < 0:
        raise ValueError(f"n_ticks must be >= 0, got {n_ticks}")
    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    dt_s = 1.0 / rate_hz
    do_step = step or controller.step
    controller.reset(plant.u)
    for k in range(n_ticks):
        t_s = k * dt_s
        plant.advance_to(t_s)
        m = plant.read()
        q_goal = goal(t_s)
        t0 = timer()
        out = do_step(m.x, q_goal)
        step_s = timer() - t0
        status = plant.write(Command(out.u))
        yield Tick(k, t_s, m, q_goal, out, step_s, status)
