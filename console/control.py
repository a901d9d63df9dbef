"""Closed-loop control in the live console: controller modes, gains hand-over, control ticks.

A :class:`ClosedLoop` is the controller side of :class:`~console.runtime.Runtime`
for one plant. It holds the selected mode (``open-loop`` or a controller of
:mod:`controllers.registry`), the controller built for the plant's nominal
model (its own ``plant.load_model`` copy, never the simulator's true model),
the MPC weights, the running goal and the tick statistics.

Threads. Any thread may *request* a change (:meth:`ClosedLoop.request_mode`,
:meth:`~ClosedLoop.request_weights`, :meth:`~ClosedLoop.request_goal`): the
request is validated in the caller's thread (a new controller is built there
too) and parked under a lock. Only the loop thread swaps requests in, at the
start of a loop iteration (:meth:`~ClosedLoop.apply_requests`), and only the
loop thread steps the controller (:meth:`~ClosedLoop.run_tick`), so weights
never change inside a step (the pattern of judo's GUI: validate, hand over
under a lock, swap in at the start of a cycle).

A controller step never kills the loop: an exception, a non-finite command or
one of the wrong size is a *fault*; the loop then writes a safe command (the
rest input of a pneumatic plant, otherwise the command the plant holds),
resets the controller to it, records the message and goes on at the next tick.
A command outside the input limits is clipped and counted.

Control rates and horizons (thesis): the pneumatic arms at 300 Hz with
T_c = 35 (0.117 s), Baxter at 200 Hz with T_c = 20 (0.095 s).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from pydantic import ValidationError

from controllers.gains import ImpedanceMPCWeights, MPCWeights, PressureMPCWeights, default_weights
from controllers.registry import make_controller
from plant.impedance import ImpedanceArm
from plant.interface import InputKind, Measurement, PlantInfo
from plant.model import ArmModel

from console.goal import LiveGoal

__all__ = [
    "OPEN_LOOP",
    "DEFAULT_MODE",
    "CONTROL_MODES",
    "UnknownControllerError",
    "ControllerActiveError",
    "ControlSpec",
    "control_spec",
    "Controller",
    "ControllerFactory",
    "build_controller",
    "GainField",
    "weights_class",
    "gain_fields",
    "all_gain_fields",
    "weights_dict",
    "patch_weights",
    "ControlStats",
    "ClosedLoop",
]

logger = logging.getLogger(__name__)

OPEN_LOOP = "open-loop"
"""The mode without a controller: the operator's slider pressures or q_des are held."""
DEFAULT_MODE = "ct-mpc"
"""The mode the console starts in."""
CONTROL_MODES: tuple[str, ...] = (OPEN_LOOP, "ct-mpc", "fs-mpc", "ts-mpc", "integrator")
"""The modes the live console offers (controller names of DESIGN.md, plus open-loop)."""

# Repeated faults are logged at most this often (a broken controller at 300 Hz would flood the log).
_FAULT_LOG_PERIOD_S = 5.0
# Window of the achieved control rate and of the median step time, wall seconds.
_RATE_WINDOW_S = 1.0


class UnknownControllerError(ValueError):
    """A controller mode the console does not know; the message lists the known ones."""


class ControllerActiveError(RuntimeError):
    """An open-loop command while a controller drives the plant."""


def validate_mode(name: str) -> str:
    """``name`` if it is one of :data:`CONTROL_MODES`, else :class:`UnknownControllerError`."""
    if name not in CONTROL_MODES:
        raise UnknownControllerError(f"unknown controller {name!r}; known controllers: {', '.join(CONTROL_MODES)}")
    return name


@dataclass(frozen=True)
class ControlSpec:
    """Control rate and MPC horizon of one plant."""

    rate_hz: float
    horizon: int

    @property
    def period_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.rate_hz


def control_spec(info: PlantInfo) -> ControlSpec:
    """The thesis's rate and horizon: pneumatic arms 300 Hz / T_c = 35, Baxter 200 Hz / T_c = 20."""
    if info.input_kind == InputKind.PRESSURE:
        return ControlSpec(rate_hz=300.0, horizon=35)  # thesis: King Louie at 300 Hz, T_c = 35
    return ControlSpec(rate_hz=200.0, horizon=20)  # thesis: physical Baxter, 200 Hz, T_c = 20


class Controller(Protocol):
    """What the loop needs of a controller (the interface of :mod:`controllers.registry`)."""

    @property
    def failures(self) -> int:
        """Solves that failed and fell back to the previous plan."""
        ...

    def reset(self, u_applied: np.ndarray | None = None) -> None:
        """Forget the plan; ``u_applied`` is the input the plant holds now."""
        ...

    def step(self, x: np.ndarray, q_goal_rad: np.ndarray) -> Any:
        """One tick; the result has ``u`` (n_inputs,) and usually ``plan``."""
        ...

    def set_weights(self, weights: MPCWeights) -> None:
        """Swap in new weights (effective at the next step)."""
        ...


ControllerFactory = Callable[[str, ArmModel, ControlSpec, MPCWeights], Controller]
"""Builds controller ``name`` for a nominal model, a rate/horizon and weights."""


def build_controller(name: str, model: ArmModel, spec: ControlSpec, weights: MPCWeights) -> Controller:
    """:func:`controllers.registry.make_controller` over every joint at ``spec``'s rate and horizon."""
    return make_controller(name, model, spec.period_s, spec.horizon, weights=weights, joints=None)


# -- gains -----------------------------------------------------------------------


@dataclass(frozen=True)
class GainField:
    """One per-joint gain of a weights schema, with the slider range from its ``json_schema_extra``."""

    name: str
    description: str
    slider_min: float
    slider_max: float
    slider_step: float


def weights_class(model: ArmModel) -> type[ImpedanceMPCWeights] | type[PressureMPCWeights]:
    """The weights schema of ``model``'s MPC cost: Eq 3.39 (Baxter) or Eq 3.40 (pneumatic)."""
    return ImpedanceMPCWeights if isinstance(model, ImpedanceArm) else PressureMPCWeights


def gain_fields(cls: type[MPCWeights]) -> tuple[GainField, ...]:
    """The gains of schema ``cls`` in declaration order, read from its pydantic fields."""
    out = []
    for name, field in cls.model_fields.items():
        extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
        out.append(
            GainField(
                name=name,
                description=field.description or name,
                slider_min=float(extra.get("slider_min", 0.0)),
                slider_max=float(extra.get("slider_max", 1.0)),
                slider_step=float(extra.get("slider_step", 0.01)),
            )
        )
    return tuple(out)


def all_gain_fields() -> dict[str, str]:
    """Every gain of every plant's schema, name -> description (for the API's documentation)."""
    out: dict[str, str] = {}
    for cls in (PressureMPCWeights, ImpedanceMPCWeights):
        for f in gain_fields(cls):
            out.setdefault(f.name, f.description)
    return out


def weights_dict(weights: MPCWeights) -> dict[str, list[float]]:
    """``{"alpha": [...], ...}``, one float per joint: what GET /api/gains answers."""
    return {name: [float(v) for v in values] for name, values in weights.model_dump().items()}


def _joint_label(joint_names: tuple[str, ...], index: object) -> str:
    if isinstance(index, int) and 0 <= index < len(joint_names):
        return f"J{index + 1} {joint_names[index]}"
    return f"joint {index}"


def _gain_error(err: dict, joint_names: tuple[str, ...]) -> str:
    loc = tuple(err.get("loc", ()))
    field = str(loc[0]) if loc else "gains"
    where = field
    if len(loc) > 1:
        where = f"{field}[{loc[1]}] ({_joint_label(joint_names, loc[1])})"
    kind = err.get("type")
    ctx = err.get("ctx") or {}
    if kind == "finite_number":
        what = "must be a finite number (NaN and infinity are refused)"
    elif kind == "greater_than_equal":
        what = f"must be >= {float(ctx.get('ge', 0.0)):g}"
    else:
        what = str(err.get("msg", "invalid"))
    value = err.get("input")
    shown = f" = {value!r}" if isinstance(value, (int, float)) and not isinstance(value, bool) else ""
    return f"{where}{shown}: {what}"


def patch_weights(current: MPCWeights, patch: Mapping[str, object], joint_names: tuple[str, ...]) -> MPCWeights:
    """``current`` with the gains in ``patch`` replaced, validated by the same schema.

    Args:
        current: the weights now.
        patch: gain name -> one value per joint (a single number sets every joint).
        joint_names: the plant's joints, for the lengths and the messages.

    Raises:
        ValueError: an unknown gain, the wrong number of values, or a NaN, infinite or
            negative value; the message names the gain and the joint, e.g.
            ``alpha[2] (J3 kl_elbow) = -1.0: must be >= 0``.
    """
    cls = type(current)
    known = list(cls.model_fields)
    n = len(joint_names)
    merged: dict[str, object] = current.model_dump()
    for name, value in patch.items():
        if name not in cls.model_fields:
            raise ValueError(f"unknown gain {name!r}; the gains of this plant are {', '.join(known)}")
        if value is None:
            continue
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * n
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{name} must be a list of {n} numbers (one per joint), got {value!r}")
        if len(value) != n:
            raise ValueError(
                f"{name} has {len(value)} values; this plant has {n} joints ({', '.join(joint_names)})"
            )
        merged[name] = tuple(value)
    try:
        return cls(**merged)
    except ValidationError as err:
        raise ValueError("; ".join(_gain_error(e, joint_names) for e in err.errors())) from None


# -- statistics ----------------------------------------------------------------------


@dataclass(frozen=True)
class ControlStats:
    """How the controller keeps up.

    Attributes:
        mode: the mode the loop runs now.
        rate_hz: the control rate asked for; horizon: T_c.
        control_rate_hz: control ticks per wall second over the last second.
        ticks: control ticks since the mode was selected.
        step_time_us: wall time of the last controller step (None before the first).
        median_step_time_us: median over the last second of ticks.
        deadline_misses: steps that took longer than the control period.
        skipped_ticks: ticks that did not run because the loop was more than a period late
            (a step that ran long, or a starved loop thread).
        solver_failures: the controller's ``failures`` (QP solves that fell back).
        faults: steps that raised or returned an unusable command.
        clamped_commands: commands that had to be clipped to the input limits.
        last_fault: what went wrong last, or None.
    """

    mode: str
    rate_hz: float
    horizon: int
    control_rate_hz: float
    ticks: int
    step_time_us: float | None
    median_step_time_us: float | None
    deadline_misses: int
    skipped_ticks: int
    solver_failures: int
    faults: int
    clamped_commands: int
    last_fault: str | None


@dataclass(frozen=True)
class _PendingController:
    name: str
    controller: Controller | None
    built_with: MPCWeights


class ClosedLoop:
    """The controller side of the live loop for one plant (see the module docstring).

    Args:
        info: the plant's description (input limits, joint names).
        model: the controller's nominal model (a separate instance from the
            simulator's true model).
        mode: one of :data:`CONTROL_MODES`.
        rest_input: the plant's rest input, the safe command of a pneumatic plant.
        factory: builds controllers (tests inject fakes here).
        weights: initial weights (default: the thesis's, :func:`default_weights`).
        spec: rate and horizon (default: :func:`control_spec`).
        clock: wall clock in seconds (monotonic).
    """

    def __init__(
        self,
        info: PlantInfo,
        model: ArmModel,
        mode: str,
        *,
        rest_input: np.ndarray,
        factory: ControllerFactory = build_controller,
        weights: MPCWeights | None = None,
        spec: ControlSpec | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        validate_mode(mode)
        self.info = info
        self.spec = spec or control_spec(info)
        self._model = model
        self._factory = factory
        self._clock = clock
        self._weights_cls = weights_class(model)
        initial = weights if weights is not None else default_weights(model)
        self._check_weights(initial)
        self._rest_input = np.asarray(rest_input, dtype=float).copy()
        self._pressure = info.input_kind == InputKind.PRESSURE

        self._lock = threading.Lock()  # requests, and the statistics the loop publishes
        # Requested (any thread, under the lock).
        self._mode = mode
        self._weights = initial
        self._pending_controller: _PendingController | None = None
        self._pending_weights: MPCWeights | None = None
        self._pending_goal: LiveGoal | None = None
        # Loop-thread state.
        self._active_mode = mode
        self._controller = self._build(mode, initial)
        self._active_weights = initial
        self._goal = LiveGoal.hold(np.zeros(info.n_joints))
        self._needs_reset = True
        self._tick = 0
        self._peak_step_s = 0.0
        self._last_fault_log_s = -math.inf
        self._last_logged_fault: str | None = None
        self._reset_stats()

    # ------------------------------------------------------------------ queries (any thread)

    @property
    def mode(self) -> str:
        """The mode asked for last (the loop runs it from its next iteration on)."""
        return self._mode

    @property
    def active_mode(self) -> str:
        """The mode the loop runs now."""
        return self._active_mode

    @property
    def closed(self) -> bool:
        """Whether a controller drives the plant (or is about to)."""
        return self._mode != OPEN_LOOP

    @property
    def weights(self) -> MPCWeights:
        """The weights asked for last."""
        return self._weights

    @property
    def active_weights(self) -> MPCWeights:
        """The weights the controller uses now (the next controller's, in open loop)."""
        return self._active_weights

    @property
    def weights_class(self) -> type[MPCWeights]:
        """The weights schema of this plant."""
        return self._weights_cls

    @property
    def goal(self) -> LiveGoal:
        """The goal asked for last (the running one unless a new one waits for the loop)."""
        with self._lock:
            return self._pending_goal if self._pending_goal is not None else self._goal

    def q_goal(self, t_s: float) -> np.ndarray:
        """The goal the loop follows at sim time ``t_s``, rad (loop thread)."""
        return self._goal.q_goal(t_s)

    def stats(self) -> ControlStats:
        """A consistent copy of the tick statistics."""
        now = self._clock()
        with self._lock:  # copy under the lock, compute outside: the loop takes it every tick
            stamps = list(self._tick_wall_s)
            times = list(self._step_times_s)
            since_s = self._mode_since_s
            counts = (self._ticks, self._deadline_misses, self._skipped_ticks, self._solver_failures,
                      self._faults, self._clamped)
            last_step_s, last_fault, mode = self._last_step_s, self._last_fault, self._active_mode
        window = min(_RATE_WINDOW_S, now - since_s)
        recent = sum(1 for t in stamps if t > now - _RATE_WINDOW_S)
        ticks, misses, skipped, failures, faults, clamped = counts
        return ControlStats(
            mode=mode,
            rate_hz=self.spec.rate_hz,
            horizon=self.spec.horizon,
            control_rate_hz=recent / window if window > 0.1 else 0.0,
            ticks=ticks,
            step_time_us=None if last_step_s is None else last_step_s * 1e6,
            median_step_time_us=float(np.median(times)) * 1e6 if times else None,
            deadline_misses=misses,
            skipped_ticks=skipped,
            solver_failures=failures,
            faults=faults,
            clamped_commands=clamped,
            last_fault=last_fault,
        )

    # ------------------------------------------------------------------ requests (any thread)

    def request_mode(self, name: str) -> None:
        """Select mode ``name``: its controller is built now (in the caller's thread) and swapped in
        by the loop, which resets it to the input the plant holds.

        Raises:
            UnknownControllerError: not one of :data:`CONTROL_MODES`.
        """
        validate_mode(name)
        with self._lock:
            weights = self._weights
        controller = self._build(name, weights)
        with self._lock:
            self._mode = name
            self._pending_controller = _PendingController(name, controller, weights)

    def request_weights(self, weights: MPCWeights) -> None:
        """Hand ``weights`` to the loop; the controller gets them at the start of its next tick.

        Raises:
            TypeError: another plant's schema. ValueError: the wrong number of joints.
        """
        self._check_weights(weights)
        with self._lock:
            self._weights = weights
            self._pending_weights = weights

    def request_goal(self, goal: LiveGoal) -> None:
        """Follow ``goal`` from the loop's next iteration on.

        Raises:
            ValueError: a goal for another number of joints.
        """
        n = goal.script.n_joints if goal.script is not None else len(goal.hold_rad)
        if n != self.info.n_joints:
            raise ValueError(f"the goal has {n} joints; {self.info.name} has {self.info.n_joints}")
        with self._lock:
            self._pending_goal = goal

    def warm_up(self) -> None:
        """Build and step a throwaway controller of every mode once, so that lazy imports and
        compiled kernels load now rather than inside the first real-time tick (which
        would then take up to seconds). Call before the loop starts; failures are
        left for the loop to report."""
        x = self._model.rest_state()
        u = self._model.rest_input()
        q_goal = np.zeros(self.info.n_joints)
        for name in CONTROL_MODES:
            if name == OPEN_LOOP:
                continue
            try:
                controller = self._factory(name, self._model, self.spec, self._weights)
                controller.reset(u.copy())
                controller.step(x.copy(), q_goal)
            except Exception:  # noqa: BLE001
                logger.debug("warm-up of %s on %s failed", name, self.info.name, exc_info=True)

    def restarted(self, rest_input: np.ndarray) -> ClosedLoop:
        """A fresh loop for the same plant after a reset: same mode and weights, goal held at zero."""
        return ClosedLoop(
            self.info, self._model, self._mode, rest_input=rest_input, factory=self._factory,
            weights=self._weights, spec=self.spec, clock=self._clock,
        )

    # ------------------------------------------------------------------ the loop thread

    def apply_requests(self, t_s: float, u_held: np.ndarray) -> None:
        """Swap in what was requested since the last call (loop thread, between ticks).

        Args:
            t_s: sim time now (a new controller's first tick is the first at or after it).
            u_held: the input the plant holds now (a new controller is reset to it).
        """
        with self._lock:
            pending_ctl, self._pending_controller = self._pending_controller, None
            pending_weights, self._pending_weights = self._pending_weights, None
            pending_goal, self._pending_goal = self._pending_goal, None
            latest_weights = self._weights
        if pending_ctl is not None:
            self._controller = pending_ctl.controller
            self._needs_reset = True
            with self._lock:
                self._active_mode = pending_ctl.name
                self._reset_stats()
            if pending_ctl.built_with is not latest_weights:
                pending_weights = latest_weights
            elif pending_weights is None:
                self._active_weights = latest_weights
            logger.info("controller: %s on %s", pending_ctl.name, self.info.name)
        if pending_weights is not None:
            self._swap_weights(pending_weights)
        if pending_goal is not None:
            self._goal = pending_goal
        if self._needs_reset and self._controller is not None:
            self._needs_reset = False
            try:
                self._controller.reset(np.asarray(u_held, dtype=float).copy())
            except Exception as err:  # noqa: BLE001 - a controller must never kill the loop
                self._record_fault(f"reset failed: {type(err).__name__}: {err}", err)
            self._tick = math.ceil(t_s / self.spec.period_s - 1e-9)

    def steps_to_tick(self, step_index: int, dt_s: float) -> int | None:
        """Physics steps from ``step_index`` to the next control tick (None in open loop).

        Tick k runs on the last physics step at or before ``k * period`` (as
        :meth:`plant.simulator.SimulatedPlant.advance_to` does), so a rate that does
        not divide the physics rate keeps its average rate.
        """
        if self._controller is None or self._needs_reset:
            return None
        return self._tick_step(self._tick, dt_s) - step_index

    @property
    def tick_time_s(self) -> float:
        """Sim time of the next control tick."""
        return self._tick * self.spec.period_s

    def run_tick(self, m: Measurement, t_tick_s: float, u_held: np.ndarray) -> np.ndarray:
        """Step the controller on measurement ``m`` towards the goal at ``t_tick_s``.

        Returns the command to write, always finite and within ``info.u_min ..
        info.u_max``. On a fault (see the module docstring) that is the safe command.
        """
        controller = self._controller
        assert controller is not None, "run_tick in open loop"
        q_goal = self._goal.q_goal(t_tick_s)
        fault: str | None = None
        error: BaseException | None = None
        t0 = self._clock()
        try:
            out = controller.step(m.x, q_goal)
            u = np.array(out.u, dtype=float).reshape(-1)
            if u.shape != (self.info.n_inputs,):
                raise ValueError(f"the command has {u.size} values; {self.info.name} takes {self.info.n_inputs}")
            if not np.all(np.isfinite(u)):
                bad = [self.info.input_names[i] for i in np.flatnonzero(~np.isfinite(u))]
                raise ValueError(f"non-finite command for {', '.join(bad)}")
        except Exception as err:  # noqa: BLE001 - a controller must never kill the loop
            fault, error = f"{type(err).__name__}: {err}", err
            u = self._safe_command(u_held)
            try:
                controller.reset(u.copy())
            except Exception:  # noqa: BLE001
                logger.debug("controller reset after a fault failed too", exc_info=True)
        step_s = self._clock() - t0
        clipped = np.clip(u, self.info.u_min, self.info.u_max)
        was_clipped = not np.array_equal(clipped, u)
        try:
            failures = int(controller.failures)
        except Exception:  # noqa: BLE001
            failures = 0
        now = self._clock()
        self._peak_step_s = max(self._peak_step_s, step_s)
        with self._lock:
            self._ticks += 1
            self._last_step_s = step_s
            self._step_times_s.append(step_s)
            self._tick_wall_s.append(now)
            self._deadline_misses += int(step_s > self.spec.period_s)
            self._clamped += int(was_clipped)
            self._solver_failures = failures
        if fault is not None:
            self._record_fault(fault, error)
        return clipped

    def schedule_next(self, step_index: int, dt_s: float) -> None:
        """After a tick at physics step ``step_index``: schedule the next one.

        A tick whose time has passed (the loop woke up late, or the step ran
        long) runs at once on the current measurement; when several have passed,
        only the latest runs and the others are skipped and counted.
        """
        self._tick += 1
        skipped = 0
        while self._tick_step(self._tick + 1, dt_s) <= step_index:
            self._tick += 1
            skipped += 1
        if skipped:
            with self._lock:
                self._skipped_ticks += skipped

    def take_peak_step_time_us(self) -> float:
        """The longest step since the previous call, us (0 without one); for plots."""
        peak, self._peak_step_s = self._peak_step_s, 0.0
        return peak * 1e6

    # ------------------------------------------------------------------ helpers

    def _build(self, name: str, weights: MPCWeights) -> Controller | None:
        if name == OPEN_LOOP:
            return None
        return self._factory(name, self._model, self.spec, weights)

    def _check_weights(self, weights: MPCWeights) -> None:
        if not isinstance(weights, self._weights_cls):
            raise TypeError(f"{self.info.name} takes {self._weights_cls.__name__}, got {type(weights).__name__}")
        if weights.n_joints != self.info.n_joints:
            raise ValueError(f"weights for {weights.n_joints} joints; {self.info.name} has {self.info.n_joints}")

    def _swap_weights(self, weights: MPCWeights) -> None:
        if self._controller is not None:
            try:
                self._controller.set_weights(weights)
            except Exception as err:  # noqa: BLE001
                self._record_fault(f"set_weights failed: {type(err).__name__}: {err}", err)
                return
        self._active_weights = weights

    def _safe_command(self, u_held: np.ndarray) -> np.ndarray:
        """The rest input of a pneumatic plant (both chambers at rest pressure), else the held command."""
        return self._rest_input.copy() if self._pressure else np.asarray(u_held, dtype=float).copy()

    def _tick_step(self, k: int, dt_s: float) -> int:
        return int(math.floor(k * self.spec.period_s / dt_s + 1e-9))

    def _reset_stats(self) -> None:
        """Start the statistics over (lock held, or during construction)."""
        window = max(1, int(round(self.spec.rate_hz * _RATE_WINDOW_S)))
        self._mode_since_s = self._clock()
        self._ticks = 0
        self._last_step_s: float | None = None
        self._step_times_s: collections.deque[float] = collections.deque(maxlen=window)
        self._tick_wall_s: collections.deque[float] = collections.deque(maxlen=2 * window)
        self._deadline_misses = 0
        self._skipped_ticks = 0
        self._solver_failures = 0
        self._faults = 0
        self._clamped = 0
        self._last_fault: str | None = None

    def _record_fault(self, message: str, error: BaseException | None) -> None:
        with self._lock:
            self._faults += 1
            self._last_fault = message
        now = self._clock()
        if message != self._last_logged_fault or now - self._last_fault_log_s > _FAULT_LOG_PERIOD_S:
            self._last_logged_fault, self._last_fault_log_s = message, now
            logger.error(
                "controller %s on %s: %s; safe command written, loop goes on",
                self._active_mode, self.info.name, message, exc_info=error,
            )
