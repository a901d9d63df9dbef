"""The real-time loop: a simulated plant stepped against the wall clock, in closed loop, in its own thread.

:class:`Runtime` owns one :class:`~plant.simulator.SimulatedPlant` and advances it
to wall-clock time, one physics step (``sim.dt_s``, 1 ms) at a time, holding the
last command between writes. When the thread falls behind (GIL contention, a
slow machine, a slow controller step) it steps several times in one iteration to
catch up, but never more than ``max_catch_up_steps``: beyond that it drops the
backlog (counted as an overrun) so the loop can never spiral.

Closed loop (:mod:`console.control`): unless the mode is ``open-loop``, the loop
also runs the controller at its control rate (300 Hz for the pneumatic arms,
200 Hz for Baxter). Tick k is due at the last physics step at or before sim time
``k / rate``; the loop stops stepping there, reads the measurement, evaluates the
goal at the tick's time and steps the controller. The step takes wall time, and
the plant does not wait for it: before the new command is written, physics
catches up to the wall clock with the command still held, as the real valves
would. A tick whose command is written more than one control period after the
tick was due (the wall time of its physics step) is a deadline miss; start and
completion latencies, period jitter and the worst ticks are kept too
(:mod:`console.deadline`, in ``ControlStats.deadline``). A tick whose
time has passed runs at once on the current measurement; when the loop is more
than a period late the overdue ticks but the latest are skipped (and counted).
Either way the physics stays in real time.

Adaptation: the adaptive controller's law, gains and theta (save, load, reset)
are changed through the same hand-over (:meth:`ClosedLoop.call_in_loop`); theta
files are read and written in the caller's thread, in ``theta_dir``
(``recordings/theta`` by default), under plain names only. The history for the
plots adds q_ref (at the history rate) and theta (10 Hz, the last minute).

Emergency stop: :meth:`Runtime.engage_estop` parks a request that the loop thread
takes at the start of its next iteration (within one control period): from then on,
every iteration, it writes the safe state (every chamber vented to 0 kPa on the
pneumatic plants; on Baxter q_des held at the q measured when it engaged), the
controller is not stepped and the goal is held. It latches: requests (controller,
gains) are still taken but reach the plant only after :meth:`Runtime.clear_estop`,
when the controller is reset to the input the plant holds and its mode resumes (the
goal stays stopped). Open-loop commands and new goals are refused meanwhile
(:class:`~console.control.EStopEngagedError`); a plant reset or switch keeps it engaged.
:meth:`Runtime.request_estop` parks the same request without waiting for it (viser's
event loop and the REST route use it, so neither waits behind other work).

Faults of the loop itself: an unexpected exception in an iteration of the loop thread does
not end it: the plant is put in its safe state, the e-stop latches with the fault as its
reason (``Snapshot.loop_fault`` keeps the last one, ``loop_faults`` counts them), and the
e-stop requests keep being taken at every iteration.

Pause: :meth:`Runtime.pause` freezes the simulation (physics, controller ticks and the
goal script all stand still in sim time; the plant holds its input) until
:meth:`Runtime.resume`, which ties sim time to the wall clock again. Requests (gains,
goals, e-stop) are still taken while paused; engaging the e-stop resumes, so the vent
happens in the physics and not only in the command.

Pick-and-place: the goal script's payload events (``grasp``/``release`` lines of
:mod:`controllers.goals`) are carried out by the loop thread at their sim times (it
attaches or detaches the payload on the simulated arm), in every cycle of a repeating
script; the last ones are in :attr:`Snapshot.last_goal_event`.

Threads: the loop thread is the only one that steps the simulator and the
controller. Every other thread (FastAPI handlers, viser callbacks, the viewer)
talks to the plant through the thread-safe methods below, which hold the
simulator lock only for a write or a copy, never across a plant build or a
controller step.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controllers.adaptive import AdaptiveGains, default_adaptive_gains
from controllers.gains import MPCWeights
from controllers.goals import GoalEvent, GoalScript
from controllers.theta import ThetaFileError, read_theta_file, save_theta
from plant import LB_KG, PLANT_NAMES, load_model
from plant.interface import Command, Fault, InputKind, Measurement, PlantInfo
from plant.model import PAYLOAD_TOLERANCE_KG, ArmModel, payload_limit_text, validate_payload
from plant.simulator import SimulatedPlant

from console.control import (
    ADAPTIVE_MODES,
    DEFAULT_MODE,
    OPEN_LOOP,
    AdaptiveStatus,
    ClosedLoop,
    ControllerActiveError,
    ControllerFactory,
    EStopEngagedError,
    ControlStats,
    GainField,
    build_controller,
    gain_fields,
    mode_for_plant,
    patch_adaptive_gains,
    patch_weights,
    validate_mode,
)
from console.goal import GoalKind, LiveGoal
from console.loop.clock import Clock, SimClock
from console.loop.events import EventLog, LoopEvent
from console.recorder import DEFAULT_RECORDINGS_DIR, RECORD_RATES, LoopFeed, RunRecorder
from console.retention import RetentionPolicy
from console.safe_names import safe_path, safe_stem

__all__ = [
    "EStopStatus",
    "LoopStats",
    "Snapshot",
    "History",
    "ThetaHistory",
    "ThetaFile",
    "ThetaNotFoundError",
    "LoopNotRespondingError",
    "Runtime",
    "PlantFactory",
    "ModelFactory",
    "validate_command",
    "validate_payload_kg",
]

logger = logging.getLogger(__name__)

PlantFactory = Callable[[str], SimulatedPlant]
"""Builds a simulated plant by name; raises ValueError (UnknownPlantError) for a bad one."""
ModelFactory = Callable[[str], ArmModel]
"""Builds the controllers' nominal model of a plant by name (default :func:`plant.load_model`)."""

# Absolute slack on input limits, so a value that went through deg <-> rad or a
# slider's float step is not refused for one ulp past its limit.
_LIMIT_TOLERANCE = 1e-9
# Shortest pause between two ticks, seconds (see Runtime._run).
_MIN_IDLE_S = 2e-4
# The loop wakes this long after a physics step is due, so that the step surely counts as due.
_WAKE_MARGIN_S = 2e-5
# theta history for plots: sample period (sim time) and length.
_THETA_PERIOD_S = 0.1
_THETA_HISTORY_S = 60.0
# How long a caller waits for the loop thread to run its request (the loop takes one at every
# iteration, about a millisecond plus a controller step).
_LOOP_CALL_TIMEOUT_S = 5.0
# The newest events a snapshot carries (a viewer reads them every refresh, at 10 Hz).
_SNAPSHOT_EVENTS = 32
# A fault of the loop thread is logged at most this often (a fault may recur every iteration), s.
_FAULT_LOG_PERIOD_S = 5.0
# Names of theta files: letters, digits, '.', '_', '-'; no path separators, no leading dot.
_THETA_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


class LoopNotRespondingError(RuntimeError):
    """The loop thread did not take a request in time (it stalls or is gone); the robot's own
    heartbeat timeout is then what makes it safe."""


class ThetaNotFoundError(LookupError):
    """A theta file name that is not among the saved ones."""


@dataclass(frozen=True)
class ThetaFile:
    """A saved theta file: its name (without ``.json``) and what it says about itself."""

    name: str
    plant: str | None
    saved_at: str | None
    law: str | None


@dataclass(frozen=True)
class EStopStatus:
    """The emergency stop: whether it is engaged, since when (sim time, s) and why; and
    ``latency_s``: how long the request that engaged it waited for the loop to take it (and
    write the safe state), wall seconds (None when released, or engaged by the loop itself)."""

    engaged: bool
    since_t_s: float | None
    reason: str | None
    latency_s: float | None = None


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
        q_goal_rad: the goal at ``measurement.t_s``, shape (n_joints,).
        control: the controller's statistics (mode, rate, step times, misses).
        adaptive: the adaptive controller's last tick (q_ref, Omega, theta); None
            unless an adaptive controller runs.
        inertia_kg_m2: an inertia estimator's estimate (the Grub's ls-mpc, rls-mpc,
            mhe-mpc); None otherwise.
        estop: whether the emergency stop is engaged.
        paused: whether the simulation is paused (:meth:`Runtime.pause`).
        last_goal_event: the goal script's last payload event carried out (sim time), or None.
        loop_fault: the loop thread's last unexpected exception ("Type: message"), or None; it
            latched the e-stop (:meth:`Runtime._on_loop_fault`).
        loop_faults: how many iterations of the loop thread raised since it started.
        scheduler: what the loop thread got from the scheduler ("fifo 50, cpu 1", "nice -10",
            "normal: no permission"); None when it did not ask (a library runtime).
        events: the loop's newest events (:mod:`console.loop.events`), oldest first.
    """

    plant: str
    info: PlantInfo
    plant_serial: int
    measurement: Measurement
    u: np.ndarray
    payload_kg: float
    faults: Fault
    stats: LoopStats
    q_goal_rad: np.ndarray
    control: ControlStats
    adaptive: AdaptiveStatus | None = None
    inertia_kg_m2: float | None = None
    estop: bool = False
    paused: bool = False
    last_goal_event: GoalEvent | None = None
    loop_fault: str | None = None
    loop_faults: int = 0
    scheduler: str | None = None
    events: tuple[LoopEvent, ...] = ()


@dataclass(frozen=True)
class History:
    """Recent joint angles, goals and controller step times for plots, oldest first.

    Attributes:
        t_s: sample times (sim time), shape (m,).
        q_rad: joint angles, shape (m, n_joints).
        q_goal_rad: goals, shape (m, n_joints).
        step_time_us: the longest controller step since the previous sample,
            us (0 in open loop), shape (m,).
        q_ref_rad: the adaptive reference model's q_ref (Eq 4.9), shape (m, n_joints);
            q_goal where no reference model runs (the MPC then tracks q_goal itself).
        pressure_kpa: measured chamber pressures ``[p+, p-]`` in the order of the
            inputs, kPa, shape (m, n_inputs); shape (m, 0) on Baxter.
        u: the input the plant held, in its unit (kPa, or rad of q_des), shape (m, n_inputs).
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    q_goal_rad: np.ndarray
    step_time_us: np.ndarray
    q_ref_rad: np.ndarray
    pressure_kpa: np.ndarray
    u: np.ndarray


@dataclass(frozen=True)
class ThetaHistory:
    """The adaptive controller's theta over the last minute (sim time), oldest first.

    Attributes:
        t_s: sample times, shape (m,).
        theta: theta (with the composite law's part), flat in the regressor's
            layout, shape (m, k); k = 0 before the adaptive controller is built.
    """

    t_s: np.ndarray
    theta: np.ndarray


class _Ring:
    """A fixed-size ring buffer of rows of named columns; not thread-safe on its own."""

    def __init__(self, capacity: int, widths: Mapping[str, int]) -> None:
        self._t_s = np.zeros(capacity)
        self._columns = {name: np.zeros((capacity, width)) for name, width in widths.items()}
        self._next = 0
        self._count = 0

    def append(self, t_s: float, **rows: np.ndarray | float) -> None:
        i = self._next
        self._t_s[i] = t_s
        for name, row in rows.items():
            self._columns[name][i] = row
        self._next = (i + 1) % len(self._t_s)
        self._count = min(self._count + 1, len(self._t_s))

    def ordered(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        capacity = len(self._t_s)
        if self._count < capacity:
            order = np.arange(self._count)
        else:
            order = np.r_[self._next : capacity, 0 : self._next]
        return self._t_s[order], {name: column[order] for name, column in self._columns.items()}

    def width(self, name: str) -> int:
        return self._columns[name].shape[1]


class _ThetaCopy:
    """What :func:`controllers.theta.save_theta` reads of a controller: the copy of its
    ``theta_state()`` taken in the loop thread between two ticks (the file is written outside it)."""

    def __init__(self, state: dict[str, Any]) -> None:
        self._state = state

    def theta_state(self) -> dict[str, Any]:
        return self._state


def _is_robot(info: PlantInfo) -> bool:
    """Whether ``info`` describes a real robot (:class:`plant.hardware.plant.HardwarePlant` says so)."""
    return bool(info.extra.get("hardware"))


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
    """``kg`` as a float in ``0 .. info.max_payload_kg``, or a ValueError saying
    why not (:func:`plant.model.validate_payload`, the plant's own check: a number, not a
    bool or a string; up to half a gram above the maximum is taken as the maximum)."""
    return validate_payload(kg, info.max_payload_kg, info.name)



def _keepalive_of(plant: object) -> Callable[[], object] | None:
    """The plant's ``keepalive`` (a hardware plant re-sends its held command when the loop
    does not write), looked up once per plant rather than in every loop iteration."""
    return getattr(plant, "keepalive", None)

class Runtime:
    """A simulated plant running in real time in its own thread, in open or closed loop.

    Args:
        plant: name of the initial plant ("grub", "king-louie", "baxter").
        controller: the initial mode, one of :func:`console.control.control_modes` of the
            plant ("open-loop", "ct-mpc" (default), "fs-mpc", "ts-mpc", "integrator", the
            adaptive "mrac-mpc", "mrac-direct", "composite-mpc", and on the Grub the
            inertia estimators "ls-mpc", "rls-mpc", "mhe-mpc").
        seed: seed for every plant this runtime builds.
        tick_s: period of the loop thread; each iteration steps the simulator up
            to wall-clock time (usually one ``sim.dt_s`` step).
        max_catch_up_steps: most physics steps in one iteration; a larger backlog
            is dropped and counted in ``LoopStats.overruns``.
        history_s: length of the history kept for plots.
        history_rate_hz: sample rate of that history (sim time).
        plant_factory: builds a plant by name (tests may pass their own); the
            default is ``SimulatedPlant.create(name, seed=seed)``.
        model_factory: builds the controllers' nominal model by name, a separate
            instance from the simulator's true model (default :func:`plant.load_model`).
        controller_factory: builds a controller (default
            :func:`console.control.build_controller`; tests inject fakes here).
        warm_up: step a throwaway controller of every mode once now, so that
            compiled kernels load before real time starts (see
            :meth:`console.control.ClosedLoop.warm_up`).
        theta_dir: where theta files are saved and loaded (default ``<recordings_dir>/theta``,
            ``recordings/theta`` of the working directory when neither is given).
        recordings_dir: where live rerun recordings go (default ``recordings/`` of the
            working directory; :mod:`console.recorder`).
        record: write every run (plant and controller mode; a plant switch, a controller
            switch or a reset starts a new one) to ``recordings_dir`` while the loop runs.
            Off by default for library use; ``softarm serve`` turns it on.
        record_rate: what a recorded row is (:data:`console.recorder.RECORD_RATES`):
            ``"control"``, one per control tick (and one per control period without ticks), or
            ``"physics"``, one per physics step the loop reads (about three times the size).
        retention: what to keep of the live recordings in ``recordings_dir``
            (:class:`console.retention.RetentionPolicy`; None: every one); the recording being
            written is never removed.
        clock: the loop's clock (default the wall clock, :func:`time.perf_counter`); with a
            :class:`console.loop.clock.SimClock` drive the loop with :meth:`advance` instead
            of a thread (tests, experiments, benchmarks: deterministic, no sleeps).
        realtime: the loop thread asks for real-time scheduling as it starts
            (:func:`console.loop.realtime.make_realtime`: SCHED_FIFO, else a nice level,
            pinned to a CPU of its own); ``softarm serve``'s loop process turns it on.

    Use as a context manager, or call :meth:`start` and :meth:`stop`.
    """

    def __init__(
        self,
        plant: str = "king-louie",
        *,
        controller: str = DEFAULT_MODE,
        seed: int = 0,
        tick_s: float = 0.001,
        max_catch_up_steps: int = 100,
        history_s: float = 12.0,
        history_rate_hz: float = 100.0,
        plant_factory: PlantFactory | None = None,
        model_factory: ModelFactory | None = None,
        controller_factory: ControllerFactory | None = None,
        warm_up: bool = True,
        theta_dir: Path | str | None = None,
        recordings_dir: Path | str | None = None,
        record: bool = False,
        record_rate: str = "control",
        retention: RetentionPolicy | None = None,
        realtime: bool = False,
        clock: Clock = time.perf_counter,
    ) -> None:
        if tick_s <= 0.0 or not math.isfinite(tick_s):
            raise ValueError(f"tick_s must be a positive number of seconds, got {tick_s}")
        if max_catch_up_steps < 1:
            raise ValueError(f"max_catch_up_steps must be >= 1, got {max_catch_up_steps}")
        if not (history_s > 0.0 and history_rate_hz > 0.0):
            raise ValueError(f"history_s and history_rate_hz must be positive, got {history_s}, {history_rate_hz}")
        validate_mode(controller, plant)
        if record_rate not in RECORD_RATES:
            raise ValueError(f"record_rate must be one of {', '.join(RECORD_RATES)}, got {record_rate!r}")
        self._factory = plant_factory or _default_factory(seed)
        self._recordings_dir = Path(recordings_dir) if recordings_dir is not None else DEFAULT_RECORDINGS_DIR
        self._theta_dir = Path(theta_dir) if theta_dir is not None else self._recordings_dir / "theta"
        # the run recorder: the loop thread hands it a row per tick (console.recorder); None: not recording
        self._feed = (LoopFeed(RunRecorder(self._recordings_dir, retention=retention), extra_meta={"seed": seed},
                               rate=record_rate) if record else None)
        self._model_factory = model_factory or load_model
        self._controller_factory = controller_factory or build_controller
        self._clock = clock
        self._realtime = bool(realtime)
        self._scheduler: str | None = None  # what the loop thread got from the scheduler (realtime)
        self._tick_s = float(tick_s)
        self._max_catch_up_steps = int(max_catch_up_steps)
        self._history_capacity = max(2, int(round(history_s * history_rate_hz)))
        self._history_period_s = 1.0 / history_rate_hz
        self._theta_capacity = max(2, int(round(_THETA_HISTORY_S / _THETA_PERIOD_S)))

        # Guards the simulator, the closed loop's identity and everything the loop
        # changes while stepping.
        self._sim_lock = threading.Lock()
        # Guards what the loop publishes (latest measurement, history, stats).
        self._pub_lock = threading.Lock()
        # Serializes plant switches, resets and control requests (a build can take
        # a second; the loop keeps going meanwhile).
        self._switch_lock = threading.Lock()

        self._events = EventLog()  # what the loop carries out, as it does (all this runtime's loops)
        self._sim = self._factory(plant)
        self._keepalive = _keepalive_of(self._sim)
        self._loop = self._new_loop(self._sim, controller)
        if warm_up:
            self._loop.warm_up()
        self._plant_serial = 0
        self._write_faults = Fault.NONE
        self._anchor_wall_s = 0.0
        self._steps_since_anchor = 0
        self._total_steps = 0
        self._overruns = 0
        self._rate_samples: collections.deque[tuple[float, int]] = collections.deque()
        self._loop_rate_hz = 0.0
        # The emergency stop: requests (any thread, under the e-stop lock), taken by the loop
        # thread at the start of an iteration; its state is published under the pub lock.
        self._estop_lock = threading.Lock()
        # (engage, reason, future, wall time parked)
        self._estop_requests: list[tuple[bool, str, concurrent.futures.Future, float]] = []
        self._estop_latency_s: float | None = None
        self._estop_engaged = False
        self._estop_since_t_s: float | None = None
        self._estop_reason: str | None = None
        self._estop_u: np.ndarray | None = None  # the safe command written every iteration (loop thread)
        self._estop_written_s = -math.inf  # wall time of its last write (throttled on hardware)
        self._paused = False  # written under the sim lock, read by the loop under it
        self._last_goal_event: GoalEvent | None = None  # published under the pub lock
        self._loop_fault: str | None = None  # the loop thread's last unexpected exception (pub lock)
        self._loop_faults = 0
        self._fault_logged_s = -math.inf

        with self._pub_lock:
            self._reset_published_locked()

        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._driven = False  # started on a SimClock: advance() runs the loop

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start the loop thread (idempotent). On a :class:`~console.loop.clock.SimClock` no
        thread starts: the loop runs when :meth:`advance` drives it."""
        if self.running:
            return
        self._stop_event.clear()
        with self._sim_lock:
            self._reanchor()
        if self._feed is not None:
            self._feed.start()  # the writer thread; the loop's first row starts a run
        if isinstance(self._clock, SimClock):
            self._driven = True
            return
        self._thread = threading.Thread(target=self._run, name="softarm-runtime", daemon=True)
        self._thread.start()
        logger.info(
            "runtime started: %s at %.0f Hz physics, controller %s", self.plant, 1.0 / self._sim.dt_s, self.controller
        )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop thread and wait for it (idempotent)."""
        self._stop_event.set()
        self._driven = False
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=timeout_s)
            if thread.is_alive():
                logger.warning("runtime thread did not stop within %.1f s", timeout_s)
            else:
                logger.info("runtime stopped")
        if self._feed is not None:
            self._feed.close()  # the run ends: its file is finished

    @property
    def running(self) -> bool:
        """Whether the loop runs: its thread is alive, or (on a SimClock) it was started for
        :meth:`advance` to drive."""
        return self._driven or self._thread_alive()

    def _thread_alive(self) -> bool:
        """Whether a loop thread will take parked requests (else the caller takes them itself)."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> Runtime:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ queries

    @property
    def loop_gone(self) -> str | None:
        """Why the plant cannot be driven any more, or None: this runtime's loop lives in this
        process (:class:`console.loop.client.RuntimeClient` says so when its loop process is gone)."""
        return None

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
        """The latest measurement, command, goal, payload and loop and controller statistics."""
        with self._pub_lock:
            loop = self._published_loop
        control = loop.stats()  # percentiles: computed outside the pub lock, which the loop takes every step
        with self._pub_lock:
            if self._published_loop is not loop:  # swapped meanwhile (a plant switch or reset)
                control = self._published_loop.stats()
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
                q_goal_rad=self._q_goal_rad.copy(),
                control=control,
                adaptive=self._published_loop.adaptive_status(),
                inertia_kg_m2=self._published_loop.inertia_estimate_kg_m2(),
                estop=self._estop_engaged,
                paused=self._paused,
                last_goal_event=self._last_goal_event,
                loop_fault=self._loop_fault,
                loop_faults=self._loop_faults,
                scheduler=self._scheduler,
                events=self._events.recent(_SNAPSHOT_EVENTS),
            )

    def reset_control_stats(self) -> None:
        """Start the controller's tick statistics over now (ticks, misses, skipped ticks, the
        deadline accounting and its worst ticks), e.g. at the start of a measurement."""
        self._loop.reset_stats()

    def history(self) -> History:
        """Joint angles, goals, q_ref, step times, pressures and inputs over the last ``history_s``
        of sim time, oldest first."""
        with self._pub_lock:
            t_s, cols = self._history.ordered()
        return History(t_s, cols["q"], cols["q_goal"], cols["step_us"][:, 0], cols["q_ref"], cols["p"], cols["u"])

    def theta_history(self) -> ThetaHistory:
        """The adaptive controller's theta over the last minute of sim time, oldest first."""
        with self._pub_lock:
            ring = self._theta_history
            if ring is None:
                return ThetaHistory(np.zeros(0), np.zeros((0, 0)))
            t_s, cols = ring.ordered()
        return ThetaHistory(t_s, cols["theta"])

    # ------------------------------------------------------------------ control queries

    @property
    def controller_names(self) -> tuple[str, ...]:
        """The modes :meth:`set_controller` accepts on the plant running now."""
        return self._loop.modes

    @property
    def controller(self) -> str:
        """The mode asked for last ("open-loop" or a controller name)."""
        return self._loop.mode

    @property
    def weights(self) -> MPCWeights:
        """The MPC weights asked for last (one value per joint and gain)."""
        return self._loop.weights

    @property
    def active_weights(self) -> MPCWeights:
        """The weights the running controller uses now (they follow :attr:`weights` within a tick)."""
        return self._loop.active_weights

    def gain_fields(self) -> tuple[GainField, ...]:
        """The gains of the current plant's weights schema, with their slider ranges."""
        return gain_fields(self._loop.weights_class)

    def default_weights(self, name: str | None = None) -> MPCWeights:
        """The weight set ``name`` on the current plant (:data:`controllers.gains.WEIGHT_SETS`); by
        default the one the console starts with and a plant switch starts with: ``tuned`` on a
        simulated plant, ``thesis`` on a real robot (the weights the thesis ran on the physical
        arms; the tuned ones were found on the simulated plants' assumed parameters).

        Raises:
            ValueError: an unknown weight set.
        """
        return self._loop.default_weights(name)

    def default_adaptive_gains(self) -> AdaptiveGains:
        """The adaptive controller's default gains on the current plant, for its regressor and the
        adaptive law asked for last (mrac-mpc's when no adaptive law runs).

        Raises:
            AdaptiveInactiveError: the plant has no adaptive controller (a test's controller factory).
        """
        controller = self._loop.adaptive_controller()
        law = next((m for m in (self.law, self.controller) if m in ADAPTIVE_MODES), ADAPTIVE_MODES[0])
        return default_adaptive_gains(controller.regressor.layout, self.info.name, law)

    @property
    def goal(self) -> LiveGoal:
        """The goal asked for last (a running script or a held goal)."""
        return self._loop.goal

    def sim_time_s(self) -> float:
        """Sim time of the latest measurement, s."""
        with self._pub_lock:
            return float(self._latest.t_s)

    # ------------------------------------------------------------------ hardware

    @property
    def hardware(self) -> bool:
        """Whether the plant is a real robot (:class:`plant.hardware.plant.HardwarePlant`)."""
        return _is_robot(self._sim.info)

    def hardware_status(self) -> dict | None:
        """The robot's connection, watchdog state and per-topic rates and latencies
        (:meth:`plant.hardware.plant.HardwarePlant.hardware_status`); None when simulated.
        The hardware plant has a lock of its own: no simulator lock is taken."""
        status = getattr(self._sim, "hardware_status", None)
        return status() if status is not None else None

    def clear_hardware_fault(self) -> tuple[bool, str]:
        """Release the hardware watchdog's latched safe state: ``(True, "")``, or ``(False,
        why)`` while its cause persists.

        Raises:
            ValueError: the plant is simulated (no watchdog).
        """
        clear = getattr(self._sim, "clear_fault", None)
        if clear is None:
            raise ValueError("no hardware watchdog: the plant is simulated")
        ok, why = clear()
        logger.warning("hardware fault %s on %s%s", "cleared" if ok else "not cleared", self.plant,
                       "" if ok else f": {why}")
        return ok, why

    # ------------------------------------------------------------------ run control

    @property
    def paused(self) -> bool:
        """Whether the simulation is paused."""
        return self._paused

    def pause(self) -> bool:
        """Freeze the simulation from the loop's next iteration on: sim time, physics, controller
        ticks and the goal script stand still; the plant holds its input. Returns ``True``.

        Raises:
            EStopEngagedError: the emergency stop is engaged (its vent must run in the physics).
            ValueError: the plant is a real robot (its physics does not wait).
        """
        if self.hardware:
            raise ValueError(f"the real {self.plant} cannot be paused: stop the goal, or engage the e-stop")
        with self._switch_lock:
            blocked = self._estop_blocks()
            if blocked is not None:
                raise EStopEngagedError(f"pause refused: {blocked}")
            with self._sim_lock:
                self._paused = True
        logger.info("simulation of %s paused at t = %.3f s", self.plant, self.sim_time_s())
        return True

    def resume(self) -> bool:
        """Run the simulation again from where it stood (sim time is tied to the wall clock from
        now on). Returns ``False`` (not paused); resuming a running simulation changes nothing."""
        with self._sim_lock:
            if self._paused:
                self._paused = False
                self._reanchor()
                logger.info("simulation of %s resumed", self._sim.info.name)
        return False

    # ------------------------------------------------------------------ emergency stop

    def estop_status(self) -> EStopStatus:
        """Whether the emergency stop is engaged, since when (sim time) and why."""
        with self._pub_lock:
            return EStopStatus(self._estop_engaged, self._estop_since_t_s, self._estop_reason, self._estop_latency_s)

    def engage_estop(self, reason: str = "operator") -> EStopStatus:
        """Engage the emergency stop; returns once the loop has taken it (its next iteration).

        Engaging it again while engaged changes nothing (it keeps its time and reason).
        """
        status = self._await_estop(self.request_estop(reason))
        logger.warning("EMERGENCY STOP engaged on %s (%s)", self.plant, status.reason)
        return status

    def request_estop(self, reason: str = "operator") -> concurrent.futures.Future:
        """Engage the emergency stop without waiting: the request is parked for the loop's next
        iteration (within one physics step) and the returned future completes once the loop has
        taken it. For callers that must not block (viser's event loop, an async route)."""
        return self._park_estop(True, str(reason or "operator"))

    def clear_estop(self) -> EStopStatus:
        """Release the emergency stop: the controller is reset to the input the plant holds and
        its mode resumes; the goal stays stopped. Clearing a released one changes nothing."""
        status = self._await_estop(self._park_estop(False, ""))
        logger.warning("emergency stop cleared on %s", self.plant)
        return status

    def _estop_blocks(self) -> str | None:
        """Why commands are refused now (engaged, or an engage waiting for the loop), else None."""
        with self._estop_lock:
            pending = any(engage for engage, _r, _f, _t in self._estop_requests)
        with self._pub_lock:
            engaged, since, reason = self._estop_engaged, self._estop_since_t_s, self._estop_reason
        if not (engaged or pending):
            return None
        when = f" since t = {since:.3f} s" if engaged and since is not None else ""
        why = f" ({reason})" if engaged and reason else ""
        return f"the emergency stop is engaged{when}{why}; POST /api/estop/clear first"

    def _park_estop(self, engage: bool, reason: str) -> concurrent.futures.Future:
        """Park an e-stop request for the loop thread; without a running loop, take it here."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._estop_lock:
            self._estop_requests.append((engage, reason, future, self._clock()))
        if not self._thread_alive():
            with self._sim_lock:
                self._apply_estop_requests(self._sim, self._loop)
        return future

    def _await_estop(self, future: concurrent.futures.Future) -> EStopStatus:
        try:
            future.result(timeout=_LOOP_CALL_TIMEOUT_S)
        except concurrent.futures.TimeoutError:
            raise LoopNotRespondingError(
                f"the control loop did not take the e-stop request within {_LOOP_CALL_TIMEOUT_S:g} s"
            ) from None
        return self.estop_status()

    def _apply_estop_requests(self, sim: SimulatedPlant, loop: ClosedLoop) -> None:
        """Take the e-stop requests in order (loop thread at an iteration's start, sim lock held);
        never raises."""
        with self._estop_lock:
            requests, self._estop_requests = self._estop_requests, []
        for engage, reason, future, parked_s in requests:
            try:
                if engage and not self._estop_engaged:
                    if self._paused:  # the vent must happen in the physics, not only in the command
                        self._paused = False
                        self._reanchor()
                    with self._pub_lock:
                        self._estop_engaged = True
                        self._estop_since_t_s = float(self._latest.t_s)
                        self._estop_reason = reason
                    self._events.emit(self._estop_since_t_s, "estop", f"EMERGENCY STOP engaged ({reason or 'operator'})",
                                      level="CRITICAL")
                    self._enter_safe_state(sim, loop)
                    with self._pub_lock:
                        self._estop_latency_s = self._clock() - parked_s
                elif not engage and self._estop_engaged:
                    with self._pub_lock:
                        self._estop_engaged = False
                        self._estop_since_t_s = self._estop_reason = self._estop_latency_s = None
                        t_s = float(self._latest.t_s)
                    self._estop_u = None
                    loop.release_estop()
                    self._events.emit(t_s, "estop", "emergency stop cleared", level="WARN")
            except Exception as err:  # noqa: BLE001 - the loop must never die
                logger.exception("e-stop request failed")
                future.set_exception(err)
            else:
                future.set_result(None)

    def _enter_safe_state(self, sim: SimulatedPlant, loop: ClosedLoop) -> None:
        """Hold ``loop`` (no ticks, goal stopped) and put the plant in its safe state at once (sim
        lock held), whatever engaged it: the plant's :meth:`~plant.interface.Plant.write_safe_state`,
        past every rate limiter (every chamber at 0 kPa on a pneumatic plant, else q_des held at
        the latest measured q), so that the first command after engagement is the safe state."""
        with self._pub_lock:
            t_s = float(self._latest.t_s)
        loop.engage_estop(t_s)
        self._estop_u = np.asarray(sim.u, dtype=float)  # engaged; the safe state replaces it at once
        self._write_safe_command(sim, now=True)

    def _write_safe_command(self, sim: SimulatedPlant, *, now: bool = False) -> None:
        """Write the plant's safe state (``write_safe_state``, sim lock held) while the e-stop is
        engaged: every iteration on the simulator, at most once per command period on a real robot
        (each write is a message over the bridge), at once when ``now``."""
        if self._estop_u is None:
            return
        period_s = float(getattr(sim, "write_period_s", 0.0))
        wall_s = self._clock()
        if not now and wall_s - self._estop_written_s < period_s:
            return
        self._estop_written_s = wall_s
        status = sim.write_safe_state()
        self._estop_u = np.asarray(status.applied, dtype=float).copy()
        with self._pub_lock:
            self._u = np.asarray(status.applied, dtype=float).copy()
            self._write_faults = status.faults

    # ------------------------------------------------------------------ commands

    def set_command(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Hold the open-loop input ``u`` from now on; returns the input the plant holds.

        Raises:
            ControllerActiveError: a controller drives the plant (select "open-loop" first).
            ValueError: wrong length, NaN/inf, or outside ``info.u_min .. info.u_max``;
                the message names the element and the limit. The plant keeps its
                previous input.
        """
        with self._sim_lock:
            blocked = self._estop_blocks()
            if blocked is not None:
                raise EStopEngagedError(f"open-loop command refused: {blocked}")
            if self._loop.closed:
                raise ControllerActiveError(
                    f"the controller {self._loop.mode} drives {self._sim.info.name}; "
                    f"select {OPEN_LOOP!r} to command the inputs directly"
                )
            arr = validate_command(u, self._sim.info)
            status = self._sim.write(Command(arr))
            if not status.ok:
                raise ValueError(status.message or "the plant rejected the command")
            applied = np.asarray(status.applied, dtype=float).copy()
            with self._pub_lock:
                self._u = applied
                self._write_faults = status.faults
        return applied.copy()

    def set_payload_lb(self, lb: float) -> float:
        """:meth:`set_payload` in pounds (the thesis's payloads: 0 to 3 lb); returns kg.

        Raises:
            ValueError: not a number (a bool or a string), negative, NaN/inf or above the
                plant's maximum (beyond :data:`plant.model.PAYLOAD_TOLERANCE_KG`), in lb and kg.
        """
        if isinstance(lb, bool) or not isinstance(lb, (int, float, np.integer, np.floating)):
            raise ValueError(f"payload lb must be a number, got {lb!r}")
        value = float(lb)
        if not math.isfinite(value) or value < 0.0:
            raise ValueError(f"payload lb must be a finite number >= 0, got {value}")
        max_kg = self.info.max_payload_kg
        if value * LB_KG > max_kg + PAYLOAD_TOLERANCE_KG:
            raise ValueError(
                f"payload {value:.6g} lb ({value * LB_KG:.6g} kg) exceeds {self.plant}'s maximum of "
                f"{payload_limit_text(max_kg, first='lb')}"
            )
        return self.set_payload(value * LB_KG)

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
                old, self._payload_kg = self._payload_kg, payload
                t_s = float(self._latest.t_s)
            if payload != old:
                self._events.emit(t_s, "payload", f"payload {old:g} kg -> {payload:g} kg")
        logger.info("payload on %s: %.3f kg", self.plant, payload)
        return payload

    def set_controller(self, name: str) -> str:
        """Select mode ``name`` ("open-loop" or a controller); returns it.

        The controller is built here (for the plant's nominal model, with the
        current weights) and swapped in by the loop within a tick, reset to the
        input the plant holds. Leaving closed loop holds the last command.

        Raises:
            UnknownControllerError (a ValueError): the message lists the known modes.
        """
        with self._switch_lock:
            self._loop.request_mode(name)
        logger.info("controller %s requested on %s", name, self.plant)
        return name

    def set_weights(self, weights: MPCWeights) -> MPCWeights:
        """Use ``weights`` (the plant's schema, one value per joint) from the next control tick on.

        Raises:
            TypeError: another plant's schema. ValueError: the wrong number of joints.
        """
        with self._switch_lock:
            self._loop.request_weights(weights)
        return weights

    def patch_weights(self, patch: Mapping[str, object]) -> MPCWeights:
        """Replace the gains in ``patch`` (name -> one value per joint), keep the others; returns all.

        Raises:
            ValueError: an unknown gain, the wrong number of values, NaN/inf or a
                negative value; the message names the gain and the joint. Nothing
                changes then.
        """
        with self._switch_lock:
            loop = self._loop
            weights = patch_weights(loop.weights, patch, loop.info.joint_names)
            loop.request_weights(weights)
        return weights

    def start_goal(self, kind: GoalKind, script: GoalScript, *, repeat: bool) -> LiveGoal:
        """Follow ``script`` from now (sim time) on; returns the goal as it will run.

        ``repeat``: start over after ``script.duration_s`` (else hold its last goal).

        Raises:
            ValueError: a script for another number of joints.
            EStopEngagedError: the emergency stop is engaged.
        """
        with self._switch_lock:
            blocked = self._estop_blocks()
            if blocked is not None:
                raise EStopEngagedError(f"goal refused: {blocked}")
            goal = LiveGoal.start(kind, script, self.sim_time_s(), repeat)
            self._loop.request_goal(goal)
        logger.info("goal %s started on %s at t = %.3f s", kind, self.plant, goal.t_start_s)
        return goal

    def stop_goal(self) -> LiveGoal:
        """Stop the goal script: hold the goal it has reached now. Returns the held goal."""
        with self._switch_lock:
            goal = self._loop.goal.stopped(self.sim_time_s())
            self._loop.request_goal(goal)
        return goal

    # ------------------------------------------------------------------ adaptation

    @property
    def adaptive(self) -> bool:
        """Whether an adaptive mode (mrac-mpc, mrac-direct, composite-mpc) is selected."""
        return self._loop.adaptive

    @property
    def law(self) -> str | None:
        """The adaptive law asked for last (None unless an adaptive mode is selected)."""
        return self._loop.law

    def adaptive_layout(self) -> tuple[tuple[str, ...], ...]:
        """The regressor elements per adapted link (builds the adaptive controller if need be)."""
        return self._loop.adaptive_controller().regressor.layout

    def adaptive_parameter_layout(self) -> tuple[tuple[str, ...], ...]:
        """The names of every adapted parameter per link, as in the theta history:
        the regressor elements, then the composite law's (``pe:...``)."""
        return self._loop.adaptive_controller().parameter_layout()

    def adaptive_links(self) -> tuple[str, ...]:
        """The adapted joints' names, one per link of :meth:`adaptive_layout`."""
        controller = self._loop.adaptive_controller()
        return tuple(self.info.joint_names[j] for j in controller.joints)

    @property
    def adaptive_gains(self) -> AdaptiveGains:
        """The adaptive gains asked for last (the running adaptive controller follows within a tick)."""
        return self._loop.adaptive_gains

    def set_law(self, law: str) -> str:
        """Switch the running adaptive controller's law live, theta kept ("none", "mrac-mpc",
        "mrac-direct", "composite-mpc"); returns it.

        Raises:
            ValueError: an unknown law. AdaptiveInactiveError: no adaptive mode is selected.
        """
        with self._switch_lock:
            self._loop.request_law(law)
        logger.info("adaptive law %s requested on %s", law, self.plant)
        return law

    def patch_adaptive_gains(self, patch: Mapping[str, object]) -> AdaptiveGains:
        """Replace the adaptive gains in ``patch``, keep the others; returns them all.

        Raises:
            ValueError: an unknown field, a wrong shape, NaN/inf or a negative value; the
                message names the field, the link and the element. Nothing changes then.
        """
        with self._switch_lock:
            loop = self._loop
            controller = loop.adaptive_controller()
            links = tuple(loop.info.joint_names[j] for j in controller.joints)
            gains = patch_adaptive_gains(loop.adaptive_gains, patch, links, controller.regressor.layout)
            loop.request_adaptive_gains(gains)
        return gains

    def theta(self) -> dict[str, Any]:
        """What the adaptive controller has learnt (:meth:`AdaptiveMPC.theta_state`), read in
        the loop thread between two ticks."""
        with self._switch_lock:
            controller = self._loop.adaptive_controller()
            return self._in_loop(controller.theta_state)

    def reset_theta(self) -> None:
        """theta (and the composite law's estimate) back to zero, between two ticks."""
        with self._switch_lock:
            controller = self._loop.adaptive_controller()
            self._in_loop(controller.reset_theta)
        logger.info("theta reset on %s", self.plant)

    @property
    def recordings_dir(self) -> Path:
        """Where live recordings go (and where the recordings API looks)."""
        return self._recordings_dir

    @property
    def recorder(self) -> RunRecorder | None:
        """The live run recorder (None when this runtime does not record)."""
        return self._feed.recorder if self._feed is not None else None

    @property
    def theta_dir(self) -> Path:
        """Where theta files are saved."""
        return self._theta_dir

    def theta_files(self) -> list[ThetaFile]:
        """The saved theta files, newest first (files that do not read as theta files are left out)."""
        if not self._theta_dir.is_dir():
            return []
        out = []
        for path in self._theta_dir.glob("*.json"):
            if not _THETA_NAME.match(path.stem):
                continue
            try:
                doc = read_theta_file(path)
            except ThetaFileError:
                continue
            info = ThetaFile(path.stem, doc.get("plant"), doc.get("saved_at"), doc.get("law"))
            out.append((path.stat().st_mtime, info))
        return [f for _mtime, f in sorted(out, key=lambda item: (-item[0], item[1].name))]

    def save_theta(self, name: str | None = None) -> ThetaFile:
        """Save theta to ``<theta_dir>/<name>.json`` (default name: the time now); an existing
        file of that name is replaced.

        Raises:
            ValueError: a name that is not a plain file name.
        """
        if name:
            stem = self._theta_stem(name)
        else:  # the time now; a second save within the same second gets -2, -3, ...
            stem = base = time.strftime("%Y%m%d-%H%M%S")
            k = 1
            while (self._theta_dir / f"{stem}.json").exists():
                k += 1
                stem = f"{base}-{k}"
        path = safe_path(self._theta_dir, stem, suffix=".json", what="theta file")  # no link out of the folder
        with self._switch_lock:
            loop = self._loop
            controller = loop.adaptive_controller()
            state = self._in_loop(controller.theta_state)
            save_theta(path, _ThetaCopy(state), loop.info.name)  # type: ignore[arg-type]
        doc = read_theta_file(path)
        logger.info("theta of %s saved to %s", self.plant, path)
        return ThetaFile(stem, doc.get("plant"), doc.get("saved_at"), doc.get("law"))

    def load_theta(self, name: str) -> ThetaFile:
        """Load the saved theta file ``name`` into the adaptive controller, between two ticks.

        Raises:
            ValueError: a name that is not a plain file name (e.g. ``../x``).
            ThetaNotFoundError: no saved file of that name.
            ThetaFileError (a ValueError): the file is malformed, or belongs to another
                plant, other joints or another regressor; the controller is then untouched.
        """
        stem = self._theta_stem(name)
        path = safe_path(self._theta_dir, stem, suffix=".json", what="theta file")  # no link out of the folder
        if not path.is_file():
            known = ", ".join(f.name for f in self.theta_files()) or "none"
            raise ThetaNotFoundError(f"no saved theta file {stem!r}; saved: {known}")
        doc = read_theta_file(path)  # the file is read here, not in the loop thread
        with self._switch_lock:
            loop = self._loop
            if doc.get("plant") != loop.info.name:
                raise ThetaFileError(f"{path.name}: theta of plant {doc.get('plant')!r}, not {loop.info.name!r}")
            controller = loop.adaptive_controller()

            def load() -> None:
                try:
                    controller.load_theta_state(doc)  # validates everything before it assigns
                except (KeyError, TypeError, ValueError) as err:
                    raise ThetaFileError(f"{path.name}: {err}") from None

            self._in_loop(load)
        logger.info("theta of %s loaded from %s", self.plant, path)
        return ThetaFile(stem, doc.get("plant"), doc.get("saved_at"), doc.get("law"))

    @staticmethod
    def _theta_stem(name: str) -> str:
        """``name`` without ``.json``, if it is a plain file name (:func:`console.safe_names.safe_stem`);
        else UnsafeNameError (a ValueError)."""
        return safe_stem(name, suffix=".json", what="theta file")

    def _in_loop(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` in the loop thread between two ticks and return its result (switch lock held,
        so the loop is not replaced meanwhile). Without a running loop thread, runs it here."""
        loop = self._loop
        future = loop.call_in_loop(fn)
        if not self._thread_alive():
            with self._sim_lock:
                loop.run_actions()
        try:
            return future.result(timeout=_LOOP_CALL_TIMEOUT_S)
        except concurrent.futures.TimeoutError:
            future.cancel()
            raise LoopNotRespondingError(
                f"the control loop did not take the request within {_LOOP_CALL_TIMEOUT_S:g} s") from None

    def switch_plant(self, name: str) -> PlantInfo:
        """Replace the running plant by a freshly built one; returns its info.

        The new plant, its nominal model and its controller (same mode, default
        weights) are built while the old one keeps running, then swapped in
        between two ticks. The simulation restarts at the new plant's t = 0 with
        its initial input, no payload and the goal held at zero.

        Raises:
            ValueError: an unknown name (the message lists the valid ones), or the
                console drives a real robot; the old plant keeps running untouched.
        """
        if self.hardware:
            raise ValueError(f"the console drives the real {self.plant} (its hardware file): no plant switch")
        with self._switch_lock:
            new_sim = self._factory(name)  # raises UnknownPlantError (a ValueError)
            mode = mode_for_plant(self._loop.mode, new_sim.info.name)
            if mode != self._loop.mode:
                logger.warning("%s does not run on %s; switching to %s", self._loop.mode, name, mode)
            new_loop = self._new_loop(new_sim, mode)
            with self._sim_lock:
                self._sim = new_sim
                self._keepalive = _keepalive_of(new_sim)
                self._loop = new_loop
                self._reanchor()
                with self._pub_lock:
                    self._plant_serial += 1
                    self._write_faults = Fault.NONE
                    self._reset_published_locked()
                if self._estop_engaged:  # latched: the new plant starts in the safe state
                    self._enter_safe_state(new_sim, new_loop)
        logger.info("plant switched to %s", name)
        return new_sim.info

    def reset(self) -> None:
        """Put the plant back in its initial state (t = 0, rest pose, initial input).

        The controller starts over (same mode and weights) and the goal is held at zero.
        """
        with self._switch_lock, self._sim_lock:
            self._sim.reset()
            self._loop = self._loop.restarted(self._sim.rest_input())
            self._reanchor()
            with self._pub_lock:
                self._write_faults = Fault.NONE
                self._reset_published_locked()
            if self._estop_engaged:  # latched: the reset plant stays in the safe state
                self._enter_safe_state(self._sim, self._loop)
        logger.info("plant %s reset", self.plant)

    # ------------------------------------------------------------------ the loop

    def _new_loop(self, sim: SimulatedPlant, mode: str) -> ClosedLoop:
        """The closed loop of ``sim``, on a nominal model of its own, with the default weights
        (:meth:`default_weights`: tuned in simulation, the thesis's on a real robot)."""
        return ClosedLoop(
            sim.info,
            self._model_factory(sim.info.name),
            mode,
            rest_input=np.asarray(sim.rest_input(), dtype=float),
            factory=self._controller_factory,
            clock=self._clock,
            events=self._events,
            start_weights="thesis" if _is_robot(sim.info) else "tuned",
        )

    def _reset_published_locked(self) -> None:
        """Republish everything after a build, swap or reset (pub lock held; sim lock or no thread)."""
        self._info = self._sim.info
        self._dt_s = float(self._sim.dt_s)
        self._latest = self._sim.read()
        self._u = self._sim.u
        self._payload_kg = float(self._sim.payload_kg)
        self._published_loop = self._loop
        self._last_goal_event = None
        self._q_goal_rad = self._loop.q_goal(self._latest.t_s).copy()
        n, n_p = self._sim.info.n_joints, self._latest.p_plus_kpa.size * 2
        self._history = _Ring(
            self._history_capacity,
            {"q": n, "q_goal": n, "q_ref": n, "step_us": 1, "p": n_p, "u": self._sim.info.n_inputs},
        )
        self._theta_history: _Ring | None = None  # sized at the first theta
        self._next_history_t_s = self._latest.t_s
        self._next_theta_t_s = self._latest.t_s
        self._record_history(self._latest, self._q_goal_rad, self._q_goal_rad, 0.0)

    def _reanchor(self) -> None:
        """Tie sim time to wall time from now on (sim lock held)."""
        self._anchor_wall_s = self._clock()
        self._steps_since_anchor = 0

    def _record_history(
        self, m: Measurement, q_goal_rad: np.ndarray, q_ref_rad: np.ndarray, step_time_us: float
    ) -> None:
        """Append a sample when one is due (pub lock held)."""
        if m.t_s + 1e-12 >= self._next_history_t_s:
            self._history.append(
                m.t_s, q=m.q_rad, q_goal=q_goal_rad, q_ref=q_ref_rad, step_us=step_time_us,
                p=np.concatenate([m.p_plus_kpa, m.p_minus_kpa]), u=self._u,
            )
            self._next_history_t_s = m.t_s + self._history_period_s

    def _record_theta(self, t_s: float, theta: np.ndarray) -> None:
        """Append a theta sample (pub lock held); the ring is sized by the first one."""
        ring = self._theta_history
        if ring is None or ring.width("theta") != theta.size:
            ring = self._theta_history = _Ring(self._theta_capacity, {"theta": theta.size})
        ring.append(t_s, theta=theta)

    def _publish(self, m: Measurement, loop: ClosedLoop) -> None:
        """Publish ``m`` and the goal at its time (loop thread, sim lock held)."""
        q_goal = loop.q_goal(m.t_s)
        due = m.t_s + 1e-12 >= self._next_history_t_s
        peak_us = loop.take_peak_step_time_us() if due else 0.0
        q_ref = q_goal
        theta = None
        if due:
            status = loop.adaptive_status()
            if status is not None:
                q_ref = np.where(np.isfinite(status.q_ref_rad), status.q_ref_rad, q_goal)
            if m.t_s + 1e-12 >= self._next_theta_t_s:
                theta = loop.theta_now()
        with self._pub_lock:
            self._latest = m
            self._q_goal_rad = q_goal
            self._record_history(m, q_goal, q_ref, peak_us)
            if theta is not None:
                self._record_theta(m.t_s, theta)
                self._next_theta_t_s = m.t_s + _THETA_PERIOD_S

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

    def _due_steps(self, now_s: float, dt_s: float) -> int:
        """Physics steps owed to the wall clock at ``now_s``, at most ``max_catch_up_steps`` (sim lock held)."""
        due = int((now_s - self._anchor_wall_s) / dt_s) - self._steps_since_anchor
        if due > self._max_catch_up_steps:
            # Too far behind: drop the backlog instead of spiralling.
            self._overruns += 1
            self._anchor_wall_s += (due - self._max_catch_up_steps) * dt_s
            due = self._max_catch_up_steps
        return max(due, 0)

    def _step_physics(self, sim: SimulatedPlant, n: int) -> None:
        """``n`` physics steps with the held command (sim lock held)."""
        for _ in range(n):
            sim.step()
        self._steps_since_anchor += n
        self._total_steps += n

    @staticmethod
    def _step_index(sim: SimulatedPlant) -> int:
        return int(round(sim.t_s / sim.dt_s))

    def _run(self) -> None:
        if self._realtime:
            from console.loop.realtime import make_realtime

            self._scheduler = make_realtime()
        self._rate_samples.clear()
        while not self._stop_event.is_set():
            try:
                idle_s = self._iterate()
            except Exception as err:  # noqa: BLE001 - the loop never dies of its own exceptions
                self._on_loop_fault(err)
                idle_s = self._tick_s
            self._stop_event.wait(idle_s)

    def advance(self, duration_s: float) -> None:
        """Run the loop for ``duration_s`` of its :class:`~console.loop.clock.SimClock`, in the
        calling thread: iteration by iteration, each followed by moving the clock on by the
        idle time it asked for, exactly as the loop thread sleeps between them against the
        wall clock. Requests made meanwhile (from this thread) are taken as the loop thread
        takes them. Deterministic: no thread, no sleep.

        Raises:
            RuntimeError: the loop thread runs, or the runtime's clock is not a SimClock.
        """
        clock = self._clock
        if not isinstance(clock, SimClock):
            raise RuntimeError("advance() drives a runtime on a SimClock; this one runs on the wall clock")
        if self._thread_alive():
            raise RuntimeError("advance() drives the loop itself: stop the loop thread first")
        if not self._driven:
            self.start()  # the recorder's writer, and running = True
        end_s = clock() + float(duration_s)
        while clock() < end_s:
            try:
                idle_s = self._iterate()
            except Exception as err:  # noqa: BLE001 - as the loop thread: never dies of its own exceptions
                self._on_loop_fault(err)
                idle_s = self._tick_s
            clock.advance(idle_s)

    def _iterate(self) -> float:
        """One iteration of the loop thread: e-stop requests, physics up to the wall clock, a
        control tick when one is due; returns how long to idle before the next."""
        now_s = self._clock()
        job: tuple[SimulatedPlant, ClosedLoop, Measurement, float, np.ndarray, float] | None = None
        with self._sim_lock:
            sim, loop = self._sim, self._loop
            dt_s = sim.dt_s
            if self._estop_requests:
                self._apply_estop_requests(sim, loop)
            loop.apply_requests(sim.t_s, sim.u)
            if self._estop_engaged:
                self._write_safe_command(sim)  # every iteration: nothing else writes meanwhile
            if self._paused:
                self._reanchor()  # sim time stands still: the wall time passing is not owed
                due, to_tick = 0, None
            else:
                due = self._due_steps(now_s, dt_s)
                to_tick = loop.steps_to_tick(self._step_index(sim), dt_s)
            tick_now = to_tick is not None and to_tick <= due
            if self._keepalive is not None and not tick_now and not self._estop_engaged:
                self._keepalive()  # hardware in open loop or paused: re-send the held command each period
            n = min(due, max(to_tick, 0)) if to_tick is not None else due
            self._step_physics(sim, n)
            if n > 0:
                events = loop.take_goal_events(sim.t_s)
                if events:
                    self._carry_out_goal_events(sim, events)
            if n > 0 or tick_now:
                m = sim.read()
                self._publish(m, loop)
                if not tick_now and self._feed is not None and self._feed.due(m.t_s, ticking=to_tick is not None):
                    # a row between ticks: each physics step at the physics rate; without control ticks
                    # (open loop, e-stop, paused mode switch) one per control period at the control rate
                    self._feed.row(loop, m, m.t_s, sim.u, None, None, self._payload_kg, self._estop_engaged,
                                   self._estop_reason)
                if tick_now:  # due when its physics step was (to_tick - n < 0: already overdue)
                    due_wall_s = self._anchor_wall_s + (self._steps_since_anchor + to_tick - n) * dt_s
                    job = (sim, loop, m, loop.tick_time_s, sim.u, due_wall_s)
        if job is not None:
            self._control_tick(*job)
        self._update_rate(now_s)

        # Wake on the physics grid, when the step tick_s after the one just taken comes due: a
        # control tick then starts as its step comes due, not up to tick_s later (unaligned
        # wake-ups added 0..tick_s, 0.5 ms on average, to every tick's latency). The anchor is
        # read without the lock (only a reset moves it; a stale read costs one early wake-up).
        wake_s = self._anchor_wall_s + (self._steps_since_anchor + self._wake_steps(dt_s)) * dt_s
        slack_s = min(wake_s + _WAKE_MARGIN_S - self._clock(), 2.0 * self._tick_s)
        # Late (slack < 0): no burst of back-to-back iterations. Always idle a little, even
        # when late: Python's locks are not fair, and a loop that re-took the simulator lock
        # at once would starve callers.
        return max(slack_s, _MIN_IDLE_S)

    def _on_loop_fault(self, err: Exception) -> None:
        """An unexpected exception in the loop thread: put the plant in its safe state and latch
        it as an emergency stop whose reason names the fault (the API and the pages show it;
        clearing it is the operator's call, as for any e-stop). Never raises. The log gets the
        first fault's traceback and then one line per ``_FAULT_LOG_PERIOD_S``: a fault that
        recurs every iteration must not flood it."""
        text = f"{type(err).__name__}: {err}"
        now_s = time.monotonic()
        with self._pub_lock:
            self._loop_faults += 1
            self._loop_fault = text
            count = self._loop_faults
        if now_s - self._fault_logged_s >= _FAULT_LOG_PERIOD_S:
            self._fault_logged_s = now_s
            logger.error("control loop fault #%d on %s: %s; safe state written, latched as an e-stop",
                         count, self._info.name, text, exc_info=count == 1)
        try:
            with self._sim_lock:
                sim, loop = self._sim, self._loop
                if not self._estop_engaged:
                    with self._pub_lock:
                        self._estop_engaged = True
                        self._estop_since_t_s = float(self._latest.t_s)
                        self._estop_reason = f"control loop fault: {text}"[:200]
                    self._events.emit(self._estop_since_t_s, "estop",
                                      f"EMERGENCY STOP engaged ({self._estop_reason})", level="CRITICAL")
                    self._enter_safe_state(sim, loop)
                else:
                    self._write_safe_command(sim, now=True)
        except Exception:  # noqa: BLE001 - tried again at the next fault; the robot's heartbeat is the last resort
            if now_s == self._fault_logged_s:
                logger.exception("control loop fault: the safe state could not be written")

    def _wake_steps(self, dt_s: float) -> int:
        """Physics steps between two wake-ups of the loop thread (tick_s in steps, at least one)."""
        return max(1, int(round(self._tick_s / dt_s)))

    def _carry_out_goal_events(self, sim: SimulatedPlant, events: list[GoalEvent]) -> None:
        """Attach or detach the payload as the goal script's events say (loop thread, sim lock
        held); an event the plant refuses is logged and skipped, never raised."""
        for event in events:
            kg = event.payload_kg if event.kind == "grasp" else 0.0
            try:
                sim.set_payload(kg)  # the plant validates it (limit, NaN)
            except ValueError as err:
                logger.error("goal script %s at t = %.3f s refused: %s", event.kind, event.t_s, err)
                continue
            with self._pub_lock:
                old, self._payload_kg = self._payload_kg, float(sim.payload_kg)
                self._last_goal_event = event
            self._events.emit(event.t_s, "payload", f"payload {old:g} kg -> {self._payload_kg:g} kg "
                                                    f"(goal script: {event.kind})")
            logger.info("goal script: %s at t = %.3f s (payload %.3f kg)", event.kind, event.t_s, kg)

    def _control_tick(
        self, sim: SimulatedPlant, loop: ClosedLoop, m: Measurement, t_tick_s: float, u_held: np.ndarray,
        due_wall_s: float | None = None,
    ) -> None:
        """One control tick: step the controller (no lock held), then write its command
        (``due_wall_s``: when the tick was due, for the deadline accounting)."""
        t0_s = self._clock()
        wall0_s = time.perf_counter()
        u = loop.run_tick(m, t_tick_s, u_held, due_wall_s=due_wall_s)  # never raises; finite, within limits
        step_s = time.perf_counter() - wall0_s  # compute time, whatever the loop's clock
        with self._sim_lock:
            if self._sim is not sim or self._loop is not loop:
                return  # switched or reset during the step: the command is for a plant that is gone
            if self._estop_requests:  # an e-stop that came during the step goes out before its command
                self._apply_estop_requests(sim, loop)
            if self._estop_engaged:
                return  # the safe state is written; the step's command never reaches the plant
            # The plant went on during the step, with the command it held.
            due = self._due_steps(self._clock(), sim.dt_s)
            self._step_physics(sim, due)
            status = sim.write(Command(u))
            loop.tick_done(self._clock())
            loop.schedule_next(self._step_index(sim), sim.dt_s)
            with self._pub_lock:
                self._u = np.asarray(status.applied, dtype=float).copy()
                self._write_faults = status.faults
            if self._feed is not None:  # one row: the tick's measurement, goal, command and timing
                since_s = due_wall_s if due_wall_s is not None else t0_s
                self._feed.row(loop, m, t_tick_s, status.applied, step_s, self._clock() - since_s,
                               self._payload_kg, self._estop_engaged, self._estop_reason)
            if due > 0:
                self._publish(sim.read(), loop)
