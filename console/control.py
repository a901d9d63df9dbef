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

Adaptation (thesis Sec 4.2, :mod:`controllers.adaptive`). The modes
``mrac-mpc``, ``mrac-direct`` and ``composite-mpc`` run one
:class:`~controllers.adaptive.AdaptiveMPC` (on CT-MPC) per plant, built the
first time it is needed and kept while the plant is the same: selecting
another adaptive mode, or another law (``none`` too) with
:meth:`ClosedLoop.request_law`, only switches its law at the start of the
next loop iteration (``set_law``), so theta is kept; leaving for another mode
and coming back finds theta as it was, and a plant reset keeps it too (as
``AdaptiveMPC.reset`` does). Its gains, its theta (save, load, reset) and its
state are handed to the loop thread like everything else
(:meth:`ClosedLoop.call_in_loop`): only the loop thread touches it. Under a
sine goal its reference model is passed through (``q_ref = q_goal``, as the
thesis does for sines); under steps it is Eq 4.9's. The Grub's inertia
estimators (``ls-mpc``, ``rls-mpc``, ``mhe-mpc``, Eq 4.1-4.7) are offered on
the Grub only (:func:`control_modes`).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from pydantic import ValidationError

from controllers.adaptive import ADAPTIVE_LAWS, AdaptiveGains, AdaptiveMPC
from controllers.catalog import ADAPTIVE_NAMES, CONTROLLERS, LIVE_MODES, OPEN_LOOP, modes_for
from controllers.gains import ImpedanceMPCWeights, MPCWeights, PressureMPCWeights, weight_set
from controllers.goals import GoalEvent, SineTrajectory
from controllers.inertia import EstimatingMPC
from controllers.registry import make_controller
from plant.impedance import ImpedanceArm
from plant.interface import InputKind, Measurement, PlantInfo
from plant.model import ArmModel

from console.api_common import error_text, json_text
from console.deadline import DeadlineStats, DeadlineTracker, summarize
from console.goal import LiveGoal
from console.loop.events import EventLog, deg_list

__all__ = [
    "OPEN_LOOP",
    "DEFAULT_MODE",
    "CONTROL_MODES",
    "ADAPTIVE_MODES",
    "GRUB_ONLY_MODES",
    "control_modes",
    "mode_for_plant",
    "UnknownControllerError",
    "ControllerActiveError",
    "EStopEngagedError",
    "AdaptiveInactiveError",
    "AdaptiveStatus",
    "AdaptiveGainField",
    "adaptive_gain_fields",
    "adaptive_gains_dict",
    "patch_adaptive_gains",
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

DEFAULT_MODE = "ct-mpc"
"""The mode the console starts in."""
ADAPTIVE_MODES: tuple[str, ...] = ADAPTIVE_NAMES
"""The adaptive modes (thesis Sec 4.2; on CT-MPC, on every plant); each is also the name of its law."""
GRUB_ONLY_MODES: tuple[str, ...] = tuple(c.name for c in CONTROLLERS if c.live and c.plants == ("grub",))
"""CT-MPC with the Grub's inertia estimated online (Eq 4.1-4.7): a 1-DoF regression, the Grub only."""
CONTROL_MODES: tuple[str, ...] = LIVE_MODES
"""Every mode the live console knows (:data:`controllers.catalog.LIVE_MODES`: open-loop and the
catalog's live controllers); a plant offers :func:`control_modes` of them."""

# Repeated faults are logged at most this often (a broken controller at 300 Hz would flood the log).
_FAULT_LOG_PERIOD_S = 5.0
# Window of the achieved control rate and of the median step time, wall seconds.
_RATE_WINDOW_S = 1.0
# The deadline accounting's rolling percentiles are recomputed at most this often (wall s): every
# snapshot (the viewer, the telemetry producer, each API request) asks for them, and each
# computation sorts a few thousand values while holding the interpreter lock.
_DEADLINE_REFRESH_S = 0.1


class UnknownControllerError(ValueError):
    """A controller mode the console does not know; the message lists the known ones."""


class ControllerActiveError(RuntimeError):
    """An open-loop command while a controller drives the plant."""


class EStopEngagedError(RuntimeError):
    """An open-loop command or a goal while the emergency stop is engaged (clear it first)."""


class AdaptiveInactiveError(RuntimeError):
    """A request for the running adaptive controller while none runs."""


def control_modes(plant: str | None = None) -> tuple[str, ...]:
    """The modes offered on ``plant`` (:func:`controllers.catalog.modes_for`: all of
    :data:`CONTROL_MODES` for the Grub or None; the others lack the Grub's inertia estimators)."""
    return modes_for(plant)


def validate_mode(name: str, plant: str | None = None) -> str:
    """``name`` if ``plant`` offers it (:func:`control_modes`), else :class:`UnknownControllerError`."""
    modes = control_modes(plant)
    if name in modes:
        return name
    if name in GRUB_ONLY_MODES:
        raise UnknownControllerError(
            f"{name} estimates the Grub's inertia (a 1-DoF regression, Eq 4.1-4.7) and runs on grub only; "
            f"{plant}'s controllers: {', '.join(modes)}"
        )
    raise UnknownControllerError(f"unknown controller {name!r}; known controllers: {', '.join(modes)}")


def mode_for_plant(name: str, plant: str) -> str:
    """``name`` if ``plant`` offers it, else the MPC underneath it (``ct-mpc``): what a plant
    switch keeps."""
    return name if name in control_modes(plant) else DEFAULT_MODE


@dataclass(frozen=True)
class ControlSpec:
    """Control rate and MPC horizon of one plant."""

    rate_hz: float
    horizon: int

    @property
    def period_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.rate_hz


def control_spec(info: PlantInfo | ArmModel) -> ControlSpec:
    """The thesis's rate and horizon: pneumatic arms 300 Hz / T_c = 35, Baxter 200 Hz / T_c = 20
    (of a plant's info or of its model: only the input kind counts)."""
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
    shown, what = error_text(err)
    return f"{where}{'' if shown is None else ' = ' + shown}: {what}"


def patch_weights(current: MPCWeights, patch: Mapping[str, object], joint_names: tuple[str, ...]) -> MPCWeights:
    """``current`` with the gains in ``patch`` replaced, validated by the same schema.

    Args:
        current: the weights now.
        patch: gain name -> one value per joint (a single number sets every joint).
        joint_names: the plant's joints, for the lengths and the messages.

    Raises:
        ValueError: an unknown gain, the wrong number of values, or a value that is not
            a number (``true``/``false`` and strings are refused, as the schema is strict),
            NaN, infinite or negative; the message names the gain and the joint, e.g.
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
            raise ValueError(f"{name} must be a list of {n} numbers (one per joint), got {json_text(value)}")
        if len(value) != n:
            raise ValueError(
                f"{name} has {len(value)} values; this plant has {n} joints ({', '.join(joint_names)})"
            )
        merged[name] = tuple(value)
    try:
        return cls(**merged)
    except ValidationError as err:
        raise ValueError("; ".join(_gain_error(e, joint_names) for e in err.errors())) from None


# -- adaptive gains ----------------------------------------------------------------

# Shapes of the AdaptiveGains fields: one value per adapted link, one per link and
# regressor element, or one number.
_PER_LINK = ("alpha_ref",)
_PER_ELEMENT = ("gamma", "sigma")


@dataclass(frozen=True)
class AdaptiveGainField:
    """One field of :class:`~controllers.adaptive.AdaptiveGains` with its slider range.

    ``shape`` is "link" (one value per adapted link), "element" (one per link and
    regressor element) or "scalar"."""

    name: str
    description: str
    shape: str
    slider_min: float
    slider_max: float
    slider_step: float


def adaptive_gain_fields() -> tuple[AdaptiveGainField, ...]:
    """The adaptive gains in declaration order, read from the pydantic schema."""
    out = []
    for name, field in AdaptiveGains.model_fields.items():
        extra = field.json_schema_extra  # every field has its slider range there (controllers.adaptive)
        shape = "link" if name in _PER_LINK else "element" if name in _PER_ELEMENT else "scalar"
        out.append(
            AdaptiveGainField(
                name=name,
                description=field.description or name,
                shape=shape,
                slider_min=float(extra["slider_min"]),
                slider_max=float(extra["slider_max"]),
                slider_step=float(extra["slider_step"]),
            )
        )
    return tuple(out)


def adaptive_gains_dict(gains: AdaptiveGains) -> dict[str, Any]:
    """What GET /api/adaptive/gains answers: lists (per link, per element) and numbers."""
    return gains.model_dump(mode="json")


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _adaptive_where(loc: tuple, links: tuple[str, ...], layout: tuple[tuple[str, ...], ...]) -> str:
    if not loc:
        return "adaptive gains"
    field = str(loc[0])
    where = field
    if len(loc) > 1 and isinstance(loc[1], int):
        i = loc[1]
        link = f"link {i + 1} {links[i]}" if 0 <= i < len(links) else f"link {i + 1}"
        where += f"[{i}]"
        if len(loc) > 2 and isinstance(loc[2], int):
            j = loc[2]
            where += f"[{j}]"
            element = layout[i][j] if 0 <= i < len(layout) and 0 <= j < len(layout[i]) else None
            link += f", element {element}" if element else ""
        where += f" ({link})"
    return where


def _adaptive_error(err: dict, links: tuple[str, ...], layout: tuple[tuple[str, ...], ...]) -> str:
    where = _adaptive_where(tuple(err.get("loc", ())), links, layout)
    shown, what = error_text(err)
    return f"{where}{'' if shown is None else ' = ' + shown}: {what}"


def patch_adaptive_gains(
    current: AdaptiveGains,
    patch: Mapping[str, object],
    links: tuple[str, ...],
    layout: tuple[tuple[str, ...], ...],
) -> AdaptiveGains:
    """``current`` with the gains in ``patch`` replaced, validated by :class:`AdaptiveGains`.

    Args:
        current: the gains now.
        patch: field -> value. ``alpha_ref``: one number per adapted link (or one for
            all); ``gamma``, ``sigma``: one list per link with one number per
            regressor element (a number for a link sets its every element; one
            number sets them all); the others: a number.
        links: the adapted joints' names, for the messages.
        layout: the regressor elements per link (the shapes).

    Raises:
        ValueError: an unknown field, a wrong shape, or a value that is not a number
            (``true``/``false``, a string), NaN, infinite, negative or out of range; the
            message names the field, the link and the
            element, e.g. ``gamma[2][0] (link 3 kl_elbow, element a[1,5]) = -1.0: must be >= 0``.
    """
    known = list(AdaptiveGains.model_fields)
    n = len(layout)
    merged: dict[str, object] = current.model_dump()
    for name, value in patch.items():
        if name not in AdaptiveGains.model_fields:
            raise ValueError(f"unknown adaptive gain {name!r}; the adaptive gains are {', '.join(known)}")
        if value is None:
            continue
        if name in _PER_LINK:
            if _is_number(value):
                value = [value] * n
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{name} must be a list of {n} numbers (one per adapted link), got {json_text(value)}")
            if len(value) != n:
                raise ValueError(f"{name} has {len(value)} values; the adaptive controller adapts {n} links "
                                 f"({', '.join(links)})")
        elif name in _PER_ELEMENT:
            if _is_number(value):
                value = [value] * n
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{name} must be one list per adapted link ({n}), got {json_text(value)}")
            if len(value) != n:
                raise ValueError(f"{name} has {len(value)} lists; the adaptive controller adapts {n} links "
                                 f"({', '.join(links)}), one list per link")
            rows = []
            for i, row in enumerate(value):
                size = len(layout[i])
                if _is_number(row):
                    row = [row] * size
                if not isinstance(row, (list, tuple)):
                    raise ValueError(f"{name}[{i}] (link {i + 1} {links[i]}) must be a list of {size} numbers, "
                                     f"got {json_text(row)}")
                if len(row) != size:
                    raise ValueError(
                        f"{name}[{i}] (link {i + 1} {links[i]}) has {len(row)} values; the regressor of "
                        f"link {i + 1} has {size} elements ({', '.join(layout[i])})"
                    )
                rows.append(tuple(row))
            value = tuple(rows)
        elif not _is_number(value):
            raise ValueError(f"{name} must be a number, got {json_text(value)}")
        merged[name] = value
    try:
        return AdaptiveGains(**merged)
    except ValidationError as err:
        raise ValueError("; ".join(_adaptive_error(e, links, layout) for e in err.errors())) from None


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
        deadline_misses: ticks whose command was written more than one control period after
            the tick was due (:mod:`console.deadline`; a step longer than the period is one).
        skipped_ticks: ticks that did not run because the loop was more than a period late
            (a step that ran long, or a starved loop thread).
        solver_failures: the controller's ``failures`` (QP solves that fell back).
        faults: steps that raised or returned an unusable command.
        clamped_commands: commands that had to be clipped to the input limits.
        last_fault: what went wrong last, or None.
        deadlines_met: the fraction of the ticks due since the statistics were reset whose
            command was written within one period: (written - misses) / (written + skipped);
            None before the first.
        deadline: start and completion latencies, period jitter, the worst ticks
            (:class:`console.deadline.DeadlineStats`; its rolling window's figures are
            recomputed at most every 0.1 s, its counts, worst ticks and histograms are
            current); None where no loop fills it in.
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
    deadlines_met: float | None = None
    deadline: DeadlineStats | None = None


@dataclass(frozen=True)
class AdaptiveStatus:
    """What the running adaptive controller did in its last tick (thesis Eq 4.8-4.12).

    Attributes:
        law: the law it runs ("none", "mrac-mpc", "mrac-direct", "composite-mpc").
        joints: the adapted joints (0-based).
        layout: the regressor's elements per adapted link.
        q_ref_rad: the reference model's q_ref per joint (NaN for a joint not adapted).
        q_err_rad: q_ref - q per adapted link (Eq 4.10).
        omega_rad_s2: Omega per adapted link (Eq 4.12).
        theta: the weights Omega is made of, flat in the regressor's layout.
        adapting: per adapted link, whether |q_err| is outside the deadband.
        reference_passthrough: q_ref = q_goal (a sine goal) instead of Eq 4.9.
    """

    law: str
    joints: tuple[int, ...]
    layout: tuple[tuple[str, ...], ...]
    q_ref_rad: np.ndarray
    q_err_rad: np.ndarray
    omega_rad_s2: np.ndarray
    theta: np.ndarray
    adapting: np.ndarray
    reference_passthrough: bool

    def theta_per_link(self) -> list[np.ndarray]:
        """theta split by link (the elements of :attr:`layout`)."""
        out, start = [], 0
        for link in self.layout:
            out.append(self.theta[start : start + len(link)])
            start += len(link)
        return out


@dataclass(frozen=True)
class _PendingController:
    name: str
    controller: Controller | None
    built_with: MPCWeights | None
    law: str | None = None  # the adaptive law to set (adaptive controllers only)


class ClosedLoop:
    """The controller side of the live loop for one plant (see the module docstring).

    Args:
        info: the plant's description (input limits, joint names).
        model: the controller's nominal model (a separate instance from the
            simulator's true model).
        mode: one of :data:`CONTROL_MODES`.
        rest_input: the plant's rest input, the safe command of a pneumatic plant.
        factory: builds controllers (tests inject fakes here).
        weights: initial weights (default: the ``start_weights`` set).
        start_weights: the weight set a new loop starts with and a reset gives back
            (:data:`controllers.gains.WEIGHT_SETS`): ``tuned`` (the default) or ``thesis``.
        spec: rate and horizon (default: :func:`control_spec`).
        clock: wall clock in seconds (monotonic).
        adaptive: the plant's adaptive controller to keep (with its theta), e.g. across
            a plant reset; default: built the first time it is needed.
        adaptive_gains: the adaptive gains asked for last (default: the controller's).
        events: where the loop publishes what it carries out (:mod:`console.loop.events`;
            default: a log of its own). A runtime gives all its loops one.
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
        adaptive: AdaptiveMPC | None = None,
        adaptive_gains: AdaptiveGains | None = None,
        events: EventLog | None = None,
        start_weights: str = "tuned",
    ) -> None:
        validate_mode(mode, info.name)
        self.info = info
        self.spec = spec or control_spec(info)
        self._model = model
        self._factory = factory
        self._clock = clock
        self._weights_cls = weights_class(model)
        self._start_weights = start_weights
        initial = weights if weights is not None else weight_set(model, start_weights)
        self._check_weights(initial)
        self._rest_input = np.asarray(rest_input, dtype=float).copy()
        self._pressure = info.input_kind == InputKind.PRESSURE
        self.events = events if events is not None else EventLog()
        self._t_s = 0.0  # loop thread: the sim time of the iteration or tick under way (the events')

        self._lock = threading.Lock()  # requests, and the statistics the loop publishes
        # Requested (any thread, under the lock).
        self._mode = mode
        self._weights = initial
        self._pending_controller: _PendingController | None = None
        self._pending_weights: MPCWeights | None = None
        self._pending_goal: LiveGoal | None = None
        self._actions: list[tuple[Callable[[], Any], concurrent.futures.Future]] = []
        # The plant's adaptive controller, kept across modes (built at most once, see the module docstring).
        self._build_lock = threading.Lock()
        self._adaptive: AdaptiveMPC | None = adaptive
        self._adaptive_gains: AdaptiveGains | None = adaptive_gains or (adaptive.gains if adaptive else None)
        self._law: str | None = None  # the adaptive law asked for last (None: no adaptive mode)
        # Loop-thread state.
        self._active_mode = mode
        if mode in ADAPTIVE_MODES and adaptive is not None:
            self._controller: Controller | None = adaptive  # kept as it was: the loop gives it the weights
            self._pending_weights = initial
            if self._adaptive_gains is not adaptive.gains:
                gains = self._adaptive_gains
                self._actions.append((lambda: adaptive.set_gains(gains), concurrent.futures.Future()))
            self._law = adaptive.law
        else:
            self._controller = self._build(mode, initial)
            if mode in ADAPTIVE_MODES and isinstance(self._controller, AdaptiveMPC):
                self._adaptive = self._controller
                self._adaptive_gains = self._controller.gains
                self._law = mode
        self._active_weights = initial
        self._telemetry: Any = None  # the adaptive controller's AdaptiveTelemetry after its last tick
        self._estimate_kg_m2: float | None = None  # an inertia estimator's estimate after its last tick
        self._sync_reference = True  # tell the adaptive controller whether the goal is a sine
        self._goal = LiveGoal.hold(np.zeros(info.n_joints))
        self.last_q_goal: np.ndarray | None = None  # the goal of the last tick (the run recorder records it)
        self._events_done_t_s = -math.inf  # the goal's payload events up to this sim time have been taken
        self._needs_reset = True
        self._estopped = False  # loop thread: the e-stop holds the plant; no tick runs (console.runtime)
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

    def default_weights(self, name: str | None = None) -> MPCWeights:
        """The weight set ``name`` (:data:`controllers.gains.WEIGHT_SETS`) for this plant's nominal
        model; by default the one a new loop starts with. Raises ValueError for an unknown set."""
        return weight_set(self._model, name or self._start_weights)

    @property
    def goal(self) -> LiveGoal:
        """The goal asked for last (the running one unless a new one waits for the loop)."""
        with self._lock:
            return self._pending_goal if self._pending_goal is not None else self._goal

    def q_goal(self, t_s: float) -> np.ndarray:
        """The goal the loop follows at sim time ``t_s``, rad (loop thread)."""
        return self._goal.q_goal(t_s)

    @property
    def modes(self) -> tuple[str, ...]:
        """The modes this plant offers (:func:`control_modes`)."""
        return control_modes(self.info.name)

    @property
    def adaptive(self) -> bool:
        """Whether the mode asked for last is adaptive (an :class:`AdaptiveMPC` drives the plant)."""
        return self._mode in ADAPTIVE_MODES

    @property
    def law(self) -> str | None:
        """The adaptive law asked for last (None unless an adaptive mode is selected)."""
        return self._law if self.adaptive else None

    def adaptive_status(self) -> AdaptiveStatus | None:
        """The running adaptive controller's last tick (None unless one runs and has ticked)."""
        controller, telemetry = self._controller, self._telemetry
        if telemetry is None or not isinstance(controller, AdaptiveMPC):
            return None
        q_ref = np.full(self.info.n_joints, np.nan)
        joints = tuple(controller.joints)
        q_ref[list(joints)] = telemetry.q_ref_rad
        return AdaptiveStatus(
            law=controller.law,
            joints=joints,
            layout=controller.parameter_layout(),
            q_ref_rad=q_ref,
            q_err_rad=np.array(telemetry.q_err_rad, dtype=float),
            omega_rad_s2=np.array(telemetry.omega_rad_s2, dtype=float),
            theta=np.array(telemetry.theta, dtype=float),
            adapting=np.array(telemetry.adapting, dtype=bool),
            reference_passthrough=bool(controller.reference_passthrough),
        )

    def inertia_estimate_kg_m2(self) -> float | None:
        """An inertia estimator's estimate after its last tick (None under other controllers)."""
        return self._estimate_kg_m2

    # The run recorder's view (console.recorder.LoopFeed), read by the loop thread every row:
    # plain attribute reads, no copies.

    @property
    def controller_now(self) -> Controller | None:
        """The controller the loop steps now (None in open loop); loop thread only."""
        return self._controller

    def telemetry_now(self) -> tuple[Any, float | None]:
        """The adaptive controller's telemetry of its last tick (or None) and an inertia
        estimator's estimate (or None), as they are (no copies); loop thread only."""
        return self._telemetry, self._estimate_kg_m2

    def fault_counts(self) -> tuple[int, int, str | None]:
        """(faults, solver failures, last fault) since the mode was selected."""
        with self._lock:
            return self._faults, self._solver_failures, self._last_fault

    def theta_now(self) -> np.ndarray | None:
        """The kept adaptive controller's parameters (theta, then the composite law's
        theta_pe, per link: ``AdaptiveMPC.parameter_layout``), flat; loop thread only
        (for the history). None before it is built."""
        adaptive = self._adaptive
        return None if adaptive is None else adaptive.parameters()

    def stats(self) -> ControlStats:
        """A consistent copy of the tick statistics."""
        now = self._clock()
        with self._lock:  # copy under the lock, compute outside: the loop takes it every tick
            stamps = list(self._tick_wall_s)
            times = list(self._step_times_s)
            since_s = self._mode_since_s
            counts = (self._ticks, self._deadlines.misses, self._skipped_ticks, self._solver_failures,
                      self._faults, self._clamped)
            last_step_s, last_fault, mode = self._last_step_s, self._last_fault, self._active_mode
            tracker = self._deadlines
            written, missed = tracker.ticks, tracker.misses
            cached = self._deadline_cache
            fresh = cached is not None and cached[0] is tracker and now - cached[1] < _DEADLINE_REFRESH_S
            if fresh:  # the counts, the worst ticks and the histograms are current all the same
                worst, histograms = tracker.worst, tracker.histograms_copy()
            else:
                deadline_raw = tracker.copy()
        if not fresh:
            deadline = summarize(deadline_raw, now)
            self._deadline_cache = (tracker, now, deadline)
        else:
            deadline = dataclasses.replace(  # type: ignore[index]
                cached[2], ticks=written, misses=missed, worst=worst, histograms=histograms
            )
        window = min(_RATE_WINDOW_S, now - since_s)
        recent = sum(1 for t in stamps if t > now - _RATE_WINDOW_S)
        ticks, misses, skipped, failures, faults, clamped = counts
        due = written + skipped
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
            deadlines_met=(written - missed) / due if due else None,
            deadline=deadline,
        )

    # ------------------------------------------------------------------ requests (any thread)

    def request_mode(self, name: str) -> None:
        """Select mode ``name``: its controller is built now (in the caller's thread) and swapped in
        by the loop, which resets it to the input the plant holds.

        Raises:
            UnknownControllerError: not one of :data:`CONTROL_MODES`.
        """
        validate_mode(name, self.info.name)
        with self._lock:
            weights = self._weights
        if name in ADAPTIVE_MODES:
            with self._build_lock:
                controller = self._adaptive if self._adaptive is not None else self._build(name, weights)
                if isinstance(controller, AdaptiveMPC) and self._adaptive is None:
                    self._adaptive = controller
                    self._adaptive_gains = controller.gains
            built_with = getattr(controller, "weights", None)
            with self._lock:
                self._mode = name
                self._law = name
                self._pending_controller = _PendingController(name, controller, built_with, law=name)
            return
        controller = self._build(name, weights)
        with self._lock:
            self._mode = name
            self._law = None
            self._pending_controller = _PendingController(name, controller, weights)

    def request_law(self, law: str) -> None:
        """Switch the running adaptive controller's law (theta kept), from the next loop iteration.

        A law that is also a mode (``mrac-mpc``, ``mrac-direct``, ``composite-mpc``) selects
        that mode; ``none`` keeps the mode and runs plain CT-MPC on the same controller.

        Raises:
            ValueError: an unknown law. AdaptiveInactiveError: no adaptive mode is selected.
        """
        if law not in ADAPTIVE_LAWS:
            raise ValueError(f"unknown adaptive law {law!r}; choose one of {', '.join(ADAPTIVE_LAWS)}")
        with self._lock:
            mode = self._mode
        if mode not in ADAPTIVE_MODES:
            raise AdaptiveInactiveError(
                f"no adaptive controller runs ({mode}); select {', '.join(ADAPTIVE_MODES)} first "
                "(its law is then switched live)"
            )
        if law in ADAPTIVE_MODES:
            self.request_mode(law)
            return
        with self._lock:
            adaptive = self._adaptive
            if adaptive is None:
                raise AdaptiveInactiveError(f"{mode} on {self.info.name} has no adaptive law to switch")
            self._law = law
            self._pending_controller = _PendingController(mode, adaptive, adaptive.weights, law=law)

    def adaptive_controller(self) -> AdaptiveMPC:
        """The plant's adaptive controller (built now, in the caller's thread, if it is not yet).

        Only its fixed parts (regressor layout, joints, model) may be read outside the
        loop thread; change it through :meth:`call_in_loop` or the requests.

        Raises:
            AdaptiveInactiveError: the controller factory builds no :class:`AdaptiveMPC`.
        """
        with self._build_lock:
            if self._adaptive is None:
                with self._lock:
                    weights = self._weights
                controller = self._factory(ADAPTIVE_MODES[0], self._model, self.spec, weights)
                if not isinstance(controller, AdaptiveMPC):
                    raise AdaptiveInactiveError(f"{self.info.name} has no adaptive controller")
                self._adaptive = controller
                self._adaptive_gains = controller.gains
            return self._adaptive

    @property
    def adaptive_gains(self) -> AdaptiveGains:
        """The adaptive gains asked for last (builds the adaptive controller if need be)."""
        self.adaptive_controller()
        assert self._adaptive_gains is not None
        return self._adaptive_gains

    def request_adaptive_gains(self, gains: AdaptiveGains) -> None:
        """Hand ``gains`` to the adaptive controller; it uses them from its next tick.

        Raises:
            ValueError: gains for another regressor layout.
        """
        adaptive = self.adaptive_controller()
        sizes = [len(link) for link in adaptive.regressor.layout]
        if list(gains.shape()) != sizes:
            raise ValueError(f"adaptive gains for regressor sizes {list(gains.shape())}; "
                             f"{self.info.name}'s regressor has {sizes}")
        def apply() -> None:
            old = adaptive.gains
            adaptive.set_gains(gains)
            self.events.emit(self._t_s, "adaptive_gains", "adaptive gains changed", old=old, new=gains)

        with self._lock:
            self._adaptive_gains = gains
            self._actions.append((apply, concurrent.futures.Future()))

    def call_in_loop(self, fn: Callable[[], Any]) -> concurrent.futures.Future:
        """Run ``fn`` in the loop thread at the start of its next iteration (between two
        ticks); its result or exception lands in the returned future."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            self._actions.append((fn, future))
        return future

    def run_actions(self) -> None:
        """Run what :meth:`call_in_loop` queued (loop thread, or any thread while no loop runs)."""
        with self._lock:
            actions, self._actions = self._actions, []
        for fn, future in actions:
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn())
            except Exception as err:  # noqa: BLE001 - handed to the caller
                future.set_exception(err)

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
        for name in self.modes:
            if name == OPEN_LOOP:
                continue
            try:
                controller = self._factory(name, self._model, self.spec, self._weights)
                controller.reset(u.copy())
                controller.step(x.copy(), q_goal)
            except Exception:  # noqa: BLE001
                logger.debug("warm-up of %s on %s failed", name, self.info.name, exc_info=True)

    def restarted(self, rest_input: np.ndarray) -> ClosedLoop:
        """A fresh loop for the same plant after a reset: same mode and weights, goal held at zero;
        the adaptive controller (and its theta) is kept."""
        return ClosedLoop(
            self.info, self._model, self._mode, rest_input=rest_input, factory=self._factory,
            weights=self._weights, spec=self.spec, clock=self._clock,
            adaptive=self._adaptive, adaptive_gains=self._adaptive_gains, events=self.events,
        )

    # ------------------------------------------------------------------ the loop thread

    def apply_requests(self, t_s: float, u_held: np.ndarray) -> None:
        """Swap in what was requested since the last call (loop thread, between ticks).

        Args:
            t_s: sim time now (a new controller's first tick is the first at or after it).
            u_held: the input the plant holds now (a new controller is reset to it).
        """
        self._t_s = float(t_s)
        with self._lock:
            pending_ctl, self._pending_controller = self._pending_controller, None
            pending_weights, self._pending_weights = self._pending_weights, None
            pending_goal, self._pending_goal = self._pending_goal, None
            latest_weights = self._weights
        if pending_ctl is not None:
            same = pending_ctl.controller is not None and pending_ctl.controller is self._controller
            if not same:
                self._telemetry = None
                self._estimate_kg_m2 = None
                self._controller = pending_ctl.controller
                self._needs_reset = True
                self._sync_reference = True
            if pending_ctl.law is not None and isinstance(self._controller, AdaptiveMPC):
                before = self._controller.law
                try:
                    self._controller.set_law(pending_ctl.law)  # theta kept
                except Exception as err:  # noqa: BLE001
                    self._record_fault(f"set_law failed: {type(err).__name__}: {err}", err)
                else:
                    if same and self._controller.law != before:  # a new controller starts a new run instead
                        self.events.emit(t_s, "law", f"adaptive law {before} -> {self._controller.law}")
            if not same or pending_ctl.name != self._active_mode:
                with self._lock:
                    self._active_mode = pending_ctl.name
                    self._reset_stats()
            if pending_ctl.built_with is not latest_weights:
                pending_weights = latest_weights
            elif pending_weights is None:
                self._active_weights = latest_weights
            logger.info("controller: %s on %s (law %s)", pending_ctl.name, self.info.name, pending_ctl.law)
        if pending_weights is not None:
            self._swap_weights(pending_weights)
        if pending_goal is not None:
            # under the e-stop goals stay stopped: a goal that slipped in is held where it is
            self._goal = pending_goal.stopped(t_s) if self._estopped else pending_goal
            self._events_done_t_s = self._goal.t_start_s - 1e-9  # an event at script time 0 is due
            self._sync_reference = True
            self._goal_event(t_s)
        if self._sync_reference:
            self._sync_reference = False
            if isinstance(self._controller, AdaptiveMPC):
                # thesis: q_ref = q_goal for sine goals; Eq 4.9's reference model for steps
                self._controller.reference_passthrough = isinstance(self._goal.script, SineTrajectory)
        if self._actions:
            self.run_actions()
        if self._needs_reset and self._controller is not None and not self._estopped:
            self._needs_reset = False
            try:
                self._controller.reset(np.asarray(u_held, dtype=float).copy())
            except Exception as err:  # noqa: BLE001 - a controller must never kill the loop
                self._record_fault(f"reset failed: {type(err).__name__}: {err}", err)
            self._tick = math.ceil(t_s / self.spec.period_s - 1e-9)

    def take_goal_events(self, t_s: float) -> list[GoalEvent]:
        """The goal script's payload events (grasp, release) due since the last call, up to sim
        time ``t_s``, with their sim times (loop thread; the runtime carries them out)."""
        events = self._goal.events_between(self._events_done_t_s, t_s)
        self._events_done_t_s = max(self._events_done_t_s, t_s)
        return events

    def steps_to_tick(self, step_index: int, dt_s: float) -> int | None:
        """Physics steps from ``step_index`` to the next control tick (None in open loop).

        Tick k runs on the last physics step at or before ``k * period`` (as
        :meth:`plant.simulator.SimulatedPlant.advance_to` does), so a rate that does
        not divide the physics rate keeps its average rate.
        """
        if self._controller is None or self._needs_reset or self._estopped:
            return None
        return self._tick_step(self._tick, dt_s) - step_index

    @property
    def estopped(self) -> bool:
        """Whether the e-stop holds this loop (no controller tick runs)."""
        return self._estopped

    def engage_estop(self, t_s: float) -> None:
        """The e-stop engaged (loop thread, between ticks): stop ticking and hold the goal
        reached at ``t_s``. Requests are still taken (a new controller waits, unstepped)."""
        self._estopped = True
        with self._lock:
            if self._pending_goal is not None:
                self._pending_goal = self._pending_goal.stopped(t_s)
        was_running = self._goal.script is not None
        self._goal = self._goal.stopped(t_s)
        self._sync_reference = True
        if was_running:
            self._goal_event(t_s)

    def _goal_event(self, t_s: float) -> None:
        goal = self._goal
        if goal.script is None:
            self.events.emit(t_s, "goal", f"goal stopped; holding {deg_list(goal.hold_rad)} deg")
        else:
            self.events.emit(t_s, "goal", f"goal script started ({goal.kind}{', repeating' if goal.repeat else ''}):\n"
                                          f"{goal.text() or ''}")

    def release_estop(self) -> None:
        """The e-stop cleared (loop thread): the next :meth:`apply_requests` resets the controller
        to the input the plant holds then, and ticks resume; the goal stays held."""
        self._estopped = False
        self._needs_reset = True

    @property
    def tick_time_s(self) -> float:
        """Sim time of the next control tick."""
        return self._tick * self.spec.period_s

    def run_tick(
        self, m: Measurement, t_tick_s: float, u_held: np.ndarray, *, due_wall_s: float | None = None
    ) -> np.ndarray:
        """Step the controller on measurement ``m`` towards the goal at ``t_tick_s``.

        Returns the command to write, always finite and within ``info.u_min ..
        info.u_max``. On a fault (see the module docstring) that is the safe command.
        ``due_wall_s``: the wall time (this loop's clock) at which the tick was due; the
        start latency counts from it (default: the step's start). Call :meth:`tick_done`
        once the command is written, for the deadline accounting.
        """
        controller = self._controller
        assert controller is not None, "run_tick in open loop"
        self._t_s = float(t_tick_s)
        q_goal = self._goal.q_goal(t_tick_s)
        self.last_q_goal = q_goal  # what this tick tracks (the run recorder records it; loop thread)
        fault: str | None = None
        error: BaseException | None = None
        t0 = self._clock()
        compute0 = time.perf_counter()
        due_s = t0 if due_wall_s is None else float(due_wall_s)
        try:
            out = controller.step(m.x, q_goal)
            u = np.array(out.u, dtype=float).reshape(-1)
            if u.shape != (self.info.n_inputs,):
                raise ValueError(f"the command has {u.size} values; {self.info.name} takes {self.info.n_inputs}")
            if not np.all(np.isfinite(u)):
                bad = [self.info.input_names[i] for i in np.flatnonzero(~np.isfinite(u))]
                raise ValueError(f"non-finite command for {', '.join(bad)}")
            if isinstance(controller, AdaptiveMPC):
                self._telemetry = controller.telemetry  # a new object every step: safe to hand out
            elif isinstance(controller, EstimatingMPC):
                self._estimate_kg_m2 = float(controller.estimate_kg_m2)
        except Exception as err:  # noqa: BLE001 - a controller must never kill the loop
            fault, error = f"{type(err).__name__}: {err}", err
            u = self._safe_command(u_held)
            try:
                controller.reset(u.copy())
            except Exception:  # noqa: BLE001
                logger.debug("controller reset after a fault failed too", exc_info=True)
        # the step on the loop's clock (the deadlines), and what it cost in compute time (shown as
        # the step time); the same on the wall clock, apart on a simulated one
        step_s = self._clock() - t0
        compute_s = time.perf_counter() - compute0
        clipped = np.clip(u, self.info.u_min, self.info.u_max)
        was_clipped = not np.array_equal(clipped, u)
        try:
            failures = int(controller.failures)
        except Exception:  # noqa: BLE001
            failures = 0
        now = self._clock()
        self._peak_step_s = max(self._peak_step_s, compute_s)
        with self._lock:
            self._ticks += 1
            self._last_step_s = compute_s
            self._step_times_s.append(compute_s)
            self._tick_wall_s.append(now)
            self._clamped += int(was_clipped)
            new_failures = failures - self._solver_failures
            self._solver_failures = failures
            self._tick_pending = (due_s, t0, step_s, float(t_tick_s), self._active_mode)
        if new_failures > 0:
            self.events.emit(t_tick_s, "solver", f"solver failures: {failures} in this run (+{new_failures})",
                             level="WARN")
        if fault is not None:
            self._record_fault(fault, error)
        return clipped

    def tick_done(self, written_wall_s: float | None = None) -> bool:
        """The command of the last :meth:`run_tick` reached the plant at ``written_wall_s``
        (default: now, this loop's clock): account its deadline (:mod:`console.deadline`).
        Returns whether it was a deadline miss (False without a pending tick)."""
        done_s = self._clock() if written_wall_s is None else float(written_wall_s)
        with self._lock:
            pending, self._tick_pending = self._tick_pending, None
            if pending is None:
                return False
            due_s, start_s, step_s, t_s, mode = pending
            return self._deadlines.record(due_s, start_s, step_s, done_s, t_s, mode)

    def reset_stats(self) -> None:
        """Start the tick statistics over now (counts, rates, deadline accounting), e.g. at the
        start of a measurement; any thread."""
        with self._lock:
            self._reset_stats()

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
        old, self._active_weights = self._active_weights, weights
        if weights is not old:
            self.events.emit(self._t_s, "gains", "MPC weights changed", old=old, new=weights)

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
        self._deadlines = DeadlineTracker(self.spec.period_s)
        self._deadline_cache: tuple[DeadlineTracker, float, DeadlineStats] | None = None
        self._tick_pending: tuple[float, float, float, float, str] | None = None
        self._skipped_ticks = 0
        self._solver_failures = 0
        self._faults = 0
        self._clamped = 0
        self._last_fault: str | None = None

    def _record_fault(self, message: str, error: BaseException | None) -> None:
        with self._lock:
            self._faults += 1
            self._last_fault = message
            faults = self._faults
        self.events.emit(self._t_s, "fault", f"controller fault ({faults} in this run): {message}", level="ERROR")
        now = self._clock()
        if message != self._last_logged_fault or now - self._last_fault_log_s > _FAULT_LOG_PERIOD_S:
            self._last_logged_fault, self._last_fault_log_s = message, now
            logger.error(
                "controller %s on %s: %s; safe command written, loop goes on",
                self._active_mode, self.info.name, message, exc_info=error,
            )
