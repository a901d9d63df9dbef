"""The real-time loop: a simulated plant stepped against the wall clock in its own thread.

:class:`Runtime` owns one :class:`~plant.simulator.SimulatedPlant` and advances it
to wall-clock time, one physics step (``sim.dt_s``, 1 ms) at a time, holding the
operator's open-loop command between writes. When the thread falls behind (GIL
contention, a slow machine) it steps several times in one tick to catch up, but
never more than ``max_catch_up_steps``: beyond that it drops the backlog (counted
as an overrun) so the loop can never spiral.

Threads: the loop thread is the only one that steps the simulator. Every other
thread (FastAPI handlers, viser callbacks, the viewer) talks to the plant through
the thread-safe methods below, which hold the simulator lock only for a write or a
copy, never across a plant build.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from plant import PLANT_NAMES
from plant.interface import Command, Fault, InputKind, Measurement, PlantInfo
from plant.simulator import SimulatedPlant

__all__ = [
    "LoopStats",
    "Snapshot",
    "History",
    "Runtime",
    "PlantFactory",
    "validate_command",
    "validate_payload_kg",
]

logger = logging.getLogger(__name__)

PlantFactory = Callable[[str], SimulatedPlant]
"""Builds a simulated plant by name; raises ValueError (UnknownPlantError) for a bad one."""

# Absolute slack on input limits, so a value that went through deg <-> rad or a
# slider's float step is not refused for one ulp past its limit.
_LIMIT_TOLERANCE = 1e-9
# Shortest pause between two ticks, seconds (see Runtime._run).
_MIN_IDLE_S = 2e-4


@dataclass(frozen=True)
class LoopStats:
    """How the physics loop keeps up with the wall clock.

    Attributes:
        loop_rate_hz: physics steps per wall second over the last second
            (1000 Hz for a 1 ms step running in real time).
        real_time_factor: simulated seconds per wall second over the last second.
        overruns: ticks in which the loop had fallen more than
            ``max_catch_up_steps`` behind and dropped the backlog.
        steps: physics steps taken since the runtime started (all plants).
        running: whether the loop thread is alive.
    """

    loop_rate_hz: float
    real_time_factor: float
    overruns: int
    steps: int
    running: bool


@dataclass(frozen=True)
class Snapshot:
    """The latest state of the runtime, consistent within itself.

    Attributes:
        plant: plant name.
        info: the plant's description of itself.
        plant_serial: increments on every plant switch, so a viewer can tell a
            new plant from the same one.
        measurement: the latest measurement (``measurement.t_s`` is sim time).
        u: the input the plant holds now, shape (n_inputs,).
        payload_kg: the plant's true payload.
        faults: measurement faults of the last tick together with the faults of
            the last written command.
        stats: loop statistics.
    """

    plant: str
    info: PlantInfo
    plant_serial: int
    measurement: Measurement
    u: np.ndarray
    payload_kg: float
    faults: Fault
    stats: LoopStats


@dataclass(frozen=True)
class History:
    """Recent joint angles for plots, oldest first.

    Attributes:
        t_s: sample times (sim time), shape (m,).
        q_rad: joint angles, shape (m, n_joints).
    """

    t_s: np.ndarray
    q_rad: np.ndarray


class _Ring:
    """A fixed-size ring buffer of (t, q) rows; not thread-safe on its own."""

    def __init__(self, capacity: int, n_joints: int) -> None:
        self._t_s = np.zeros(capacity)
        self._q_rad = np.zeros((capacity, n_joints))
        self._next = 0
        self._count = 0

    def append(self, t_s: float, q_rad: np.ndarray) -> None:
        self._t_s[self._next] = t_s
        self._q_rad[self._next] = q_rad
        self._next = (self._next + 1) % len(self._t_s)
        self._count = min(self._count + 1, len(self._t_s))

    def ordered(self) -> History:
        capacity = len(self._t_s)
        if self._count < capacity:
            return History(self._t_s[: self._count].copy(), self._q_rad[: self._count].copy())
        order = np.r_[self._next : capacity, 0 : self._next]
        return History(self._t_s[order], self._q_rad[order])


def _default_factory(seed: int) -> PlantFactory:
    def build(name: str) -> SimulatedPlant:
        return SimulatedPlant.create(name, payload_kg=0.0, seed=seed)

    return build


def _unit(info: PlantInfo) -> str:
    return "kPa" if info.input_kind == InputKind.PRESSURE else "rad"


def validate_command(u: object, info: PlantInfo) -> np.ndarray:
    """``u`` as a float array of shape (n_inputs,), or a ValueError saying what is wrong.

    Refuses the wrong length, NaN/inf and values outside ``info.u_min .. info.u_max``;
    each message names the element, its label and the limit.
    """
    try:
        arr = np.asarray(u, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"command u must be a list of numbers, got {u!r}") from None
    if arr.ndim != 1 or arr.shape[0] != info.n_inputs:
        got = arr.shape[0] if arr.ndim == 1 else f"shape {arr.shape}"
        raise ValueError(
            f"command u has {got} elements; {info.name} expects {info.n_inputs} "
            f"({', '.join(info.input_names)})"
        )
    unit = _unit(info)
    for i, value in enumerate(arr):
        label = info.input_names[i]
        if not math.isfinite(value):
            raise ValueError(f"u[{i}] ({label}) is {value}; every element must be a finite number")
        lo, hi = float(info.u_min[i]), float(info.u_max[i])
        if value < lo - _LIMIT_TOLERANCE:
            raise ValueError(f"u[{i}] ({label}) = {value:g} {unit} is below its limit {lo:g} {unit}")
        if value > hi + _LIMIT_TOLERANCE:
            raise ValueError(f"u[{i}] ({label}) = {value:g} {unit} is above its limit {hi:g} {unit}")
    return np.clip(arr, info.u_min, info.u_max)


def validate_payload_kg(kg: object, info: PlantInfo) -> float:
    """``kg`` as a float in ``0 .. info.max_payload_kg``, or a ValueError saying why not."""
    try:
        value = float(kg)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"payload must be a number of kg, got {kg!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"payload must be a finite number of kg, got {value}")
    if value < 0.0:
        raise ValueError(f"payload must be >= 0 kg, got {value:g} kg")
    if value > info.max_payload_kg + _LIMIT_TOLERANCE:
        raise ValueError(
            f"payload {value:g} kg exceeds {info.name}'s maximum of {info.max_payload_kg:.3f} kg"
        )
    return min(value, info.max_payload_kg)


class Runtime:
    """A simulated plant running in real time in its own thread.

    Args:
        plant: name of the initial plant ("grub", "king-louie", "baxter").
        seed: seed for every plant this runtime builds.
        tick_s: period of the loop thread; each tick steps the simulator up to
            wall-clock time (usually one ``sim.dt_s`` step).
        max_catch_up_steps: most physics steps in one tick; a larger backlog is
            dropped and counted in ``LoopStats.overruns``.
        history_s: length of the (t, q) history kept for plots.
        history_rate_hz: sample rate of that history (sim time).
        plant_factory: builds a plant by name (tests may pass their own); the
            default is ``SimulatedPlant.create(name, seed=seed)``.

    Use as a context manager, or call :meth:`start` and :meth:`stop`.
    """

    def __init__(
        self,
        plant: str = "king-louie",
        *,
        seed: int = 0,
        tick_s: float = 0.001,
        max_catch_up_steps: int = 100,
        history_s: float = 12.0,
        history_rate_hz: float = 100.0,
        plant_factory: PlantFactory | None = None,
    ) -> None:
        if tick_s <= 0.0 or not math.isfinite(tick_s):
            raise ValueError(f"tick_s must be a positive number of seconds, got {tick_s}")
        if max_catch_up_steps < 1:
            raise ValueError(f"max_catch_up_steps must be >= 1, got {max_catch_up_steps}")
        if not (history_s > 0.0 and history_rate_hz > 0.0):
            raise ValueError(f"history_s and history_rate_hz must be positive, got {history_s}, {history_rate_hz}")
        self._factory = plant_factory or _default_factory(seed)
        self._tick_s = float(tick_s)
        self._max_catch_up_steps = int(max_catch_up_steps)
        self._history_capacity = max(2, int(round(history_s * history_rate_hz)))
        self._history_period_s = 1.0 / history_rate_hz

        # Guards the simulator and everything the loop changes while stepping.
        self._sim_lock = threading.Lock()
        # Guards what the loop publishes (latest measurement, history, stats).
        self._pub_lock = threading.Lock()
        # Serializes plant switches (a build can take a second; the loop keeps going).
        self._switch_lock = threading.Lock()

        self._sim = self._factory(plant)
        self._plant_serial = 0
        self._write_faults = Fault.NONE
        self._anchor_wall_s = 0.0
        self._steps_since_anchor = 0
        self._total_steps = 0
        self._overruns = 0
        self._rate_samples: collections.deque[tuple[float, int]] = collections.deque()
        self._loop_rate_hz = 0.0

        self._info = self._sim.info
        self._dt_s = float(self._sim.dt_s)
        self._latest = self._sim.read()
        self._u = self._sim.u
        self._payload_kg = float(self._sim.payload_kg)
        self._history = _Ring(self._history_capacity, self._info.n_joints)
        self._next_history_t_s = self._latest.t_s
        self._record_history(self._latest)

        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start the loop thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_event.clear()
        with self._sim_lock:
            self._reanchor()
        self._thread = threading.Thread(target=self._run, name="softarm-runtime", daemon=True)
        self._thread.start()
        logger.info("runtime started: %s at %.0f Hz physics", self.plant, 1.0 / self._sim.dt_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop thread and wait for it (idempotent)."""
        self._stop_event.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=timeout_s)
            if thread.is_alive():
                logger.warning("runtime thread did not stop within %.1f s", timeout_s)
            else:
                logger.info("runtime stopped")

    @property
    def running(self) -> bool:
        """Whether the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> Runtime:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ queries

    @property
    def plant_names(self) -> tuple[str, ...]:
        """The plants :meth:`switch_plant` accepts."""
        return tuple(PLANT_NAMES)

    @property
    def plant(self) -> str:
        """Name of the plant running now."""
        return self._info.name

    @property
    def info(self) -> PlantInfo:
        """Description of the plant running now."""
        return self._info

    @property
    def dt_s(self) -> float:
        """Physics step of the plant running now, seconds."""
        return self._sim.dt_s

    @property
    def command(self) -> np.ndarray:
        """The input the plant holds now (a copy), shape (n_inputs,)."""
        with self._pub_lock:
            return self._u.copy()

    def rest_input(self) -> np.ndarray:
        """The input that holds the current plant at rest at q = 0."""
        with self._sim_lock:
            return np.asarray(self._sim.rest_input(), dtype=float).copy()

    def snapshot(self) -> Snapshot:
        """The latest measurement, command, payload and loop statistics."""
        with self._pub_lock:
            info = self._info
            return Snapshot(
                plant=info.name,
                info=info,
                plant_serial=self._plant_serial,
                measurement=self._latest,
                u=self._u.copy(),
                payload_kg=self._payload_kg,
                faults=self._latest.faults | self._write_faults,
                stats=LoopStats(
                    loop_rate_hz=self._loop_rate_hz,
                    real_time_factor=self._loop_rate_hz * self._dt_s,
                    overruns=self._overruns,
                    steps=self._total_steps,
                    running=self.running,
                ),
            )

    def history(self) -> History:
        """Joint angles over the last ``history_s`` of sim time, oldest first."""
        with self._pub_lock:
            return self._history.ordered()

    # ------------------------------------------------------------------ commands

    def set_command(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Hold the open-loop input ``u`` from now on; returns the input the plant holds.

        Raises:
            ValueError: wrong length, NaN/inf, or outside ``info.u_min .. info.u_max``;
                the message names the element and the limit. The plant keeps its
                previous input.
        """
        with self._sim_lock:
            arr = validate_command(u, self._sim.info)
            status = self._sim.write(Command(arr))
            if not status.ok:
                raise ValueError(status.message or "the plant rejected the command")
            applied = np.asarray(status.applied, dtype=float).copy()
            with self._pub_lock:
                self._u = applied
                self._write_faults = status.faults
        return applied.copy()

    def set_payload(self, kg: float) -> float:
        """Attach a payload of ``kg`` (0 detaches it); returns the payload now held.

        Raises:
            ValueError: negative, NaN/inf or above ``info.max_payload_kg``.
        """
        with self._sim_lock:
            value = validate_payload_kg(kg, self._sim.info)
            self._sim.set_payload(value)
            payload = float(self._sim.payload_kg)
            with self._pub_lock:
                self._payload_kg = payload
        logger.info("payload on %s: %.3f kg", self.plant, payload)
        return payload

    def switch_plant(self, name: str) -> PlantInfo:
        """Replace the running plant by a freshly built one; returns its info.

        The new plant is built while the old one keeps running, then swapped in
        between two ticks. The simulation restarts at the new plant's t = 0 with
        its initial input and no payload.

        Raises:
            ValueError: an unknown name (the message lists the valid ones); the
                old plant keeps running untouched.
        """
        with self._switch_lock:
            new_sim = self._factory(name)  # raises UnknownPlantError (a ValueError)
            with self._sim_lock:
                self._sim = new_sim
                self._reanchor()
                with self._pub_lock:
                    self._plant_serial += 1
                    self._write_faults = Fault.NONE
                    self._reset_published_locked()
        logger.info("plant switched to %s", name)
        return new_sim.info

    def reset(self) -> None:
        """Put the plant back in its initial state (t = 0, rest pose, initial input)."""
        with self._sim_lock:
            self._sim.reset()
            self._reanchor()
            with self._pub_lock:
                self._write_faults = Fault.NONE
                self._reset_published_locked()
        logger.info("plant %s reset", self.plant)

    # ------------------------------------------------------------------ the loop

    def _reset_published_locked(self) -> None:
        """Republish everything after a swap or reset (both locks held)."""
        self._info = self._sim.info
        self._dt_s = float(self._sim.dt_s)
        self._latest = self._sim.read()
        self._u = self._sim.u
        self._payload_kg = float(self._sim.payload_kg)
        self._history = _Ring(self._history_capacity, self._sim.info.n_joints)
        self._next_history_t_s = self._latest.t_s
        self._record_history(self._latest)

    def _reanchor(self) -> None:
        """Tie sim time to wall time from now on (sim lock held)."""
        self._anchor_wall_s = time.perf_counter()
        self._steps_since_anchor = 0

    def _record_history(self, m: Measurement) -> None:
        """Append ``m`` to the history when its sample is due (pub lock held)."""
        if m.t_s + 1e-12 >= self._next_history_t_s:
            self._history.append(m.t_s, m.q_rad)
            self._next_history_t_s = m.t_s + self._history_period_s

    def _update_rate(self, now_s: float) -> None:
        """Steps per wall second over the last second, sampled every 50 ms."""
        samples = self._rate_samples
        if samples and now_s - samples[-1][0] < 0.05:
            return
        samples.append((now_s, self._total_steps))
        while len(samples) > 2 and now_s - samples[0][0] > 1.0:
            samples.popleft()
        if len(samples) >= 2:
            (w0, s0), (w1, s1) = samples[0], samples[-1]
            rate = (s1 - s0) / (w1 - w0) if w1 > w0 else 0.0
            with self._pub_lock:
                self._loop_rate_hz = rate

    def _run(self) -> None:
        next_tick_s = time.perf_counter()
        self._rate_samples.clear()
        while not self._stop_event.is_set():
            now_s = time.perf_counter()
            with self._sim_lock:
                sim = self._sim
                dt_s = sim.dt_s
                due = int((now_s - self._anchor_wall_s) / dt_s) - self._steps_since_anchor
                if due > self._max_catch_up_steps:
                    # Too far behind: drop the backlog instead of spiralling.
                    self._overruns += 1
                    self._anchor_wall_s += (due - self._max_catch_up_steps) * dt_s
                    due = self._max_catch_up_steps
                for _ in range(max(due, 0)):
                    sim.step()
                if due > 0:
                    self._steps_since_anchor += due
                    self._total_steps += due
                    m = sim.read()
                    with self._pub_lock:
                        self._latest = m
                        self._record_history(m)
            self._update_rate(now_s)

            next_tick_s += self._tick_s
            slack_s = next_tick_s - time.perf_counter()
            if slack_s < 0.0:
                next_tick_s = time.perf_counter()  # late: no burst of back-to-back ticks
            # Always idle a little, even when late: Python's locks are not fair, and
            # a loop that re-took the simulator lock at once would starve callers.
            self._stop_event.wait(max(slack_s, _MIN_IDLE_S))
