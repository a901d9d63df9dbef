"""Goal scripts: the joint-angle goal q_goal(t) an experiment or operator asks for.

A goal script maps time ``t_s`` (s, from the start of the run) to ``q_goal``
(rad, one value per joint). Two kinds cover the thesis's experiments: step
sequences (Tables 3.2, 4.2, 4.3; Fig 3.8 steps King Louie by 40 deg) and sine
trajectories (Fig 4.12, Table 4.3 "Sine"). A step sequence may also carry
payload events, which makes it a pick-and-place script (Fig 4.11): a sequence
of poses with "grasp" (attach a payload) and "release" (detach it) at given
times. Pure numpy: no I/O, no clocks; whoever runs the script carries out its
events.

In the Python API joints are 0-based indices. In the text format they are
named by joint name or by link number counted from 1, as in the thesis.

Text format
-----------
One command per line; ``#`` starts a comment; blank lines are ignored;
keywords, keys and units are case-insensitive; spaces around ``=`` and ``,``
are allowed. A script is either step lines or one sine line::

    # King Louie: step the elbow, then the wrist
    initial q=0,0,0,0 deg        # optional: the goal before the first step (default 0)
    step t=0s q=0,20,0,0 deg     # q= gives every joint, in joint order
    step t=5s kl_elbow=40deg     # one joint by name; the others keep their goal
    step t=10 q3=-40deg 4=0.2rad # or by link number (N or qN, from 1)
    end t=15s                    # optional: run length

    # pick and place: poses as steps, with payload events
    step t=0s q=0,30,20,0 deg    # reach over the object
    grasp t=6s payload=3lb       # attach 3 lb (or payload=1.36kg)
    step t=6s q=0,60,20,0 deg    # lift and carry
    release t=14s                # detach it
    end t=20s

    sine joints=2,3 amplitude=20deg period=8s offset=0 phase=0deg
    end t=40s

Units are explicit. Times are seconds (``5`` or ``5s``). An angle carries
``deg`` or ``rad``: on the value (``40deg``), at the end of a list (``0,20,0,0deg``
applies to the elements without their own unit), or as a bare word on the line
(``deg``), which applies to every angle on the line without one; a zero needs
no unit. Step times must increase; without ``end`` the run lasts one more hold
of the last interval (a single step needs ``end``); a sine without ``end``
lasts one period. ``grasp`` (fields ``t`` and ``payload``, in ``lb`` or ``kg``,
> 0) and ``release`` (field ``t``) go with step lines only, at times within the
run; they may come in any order among the steps. Sine fields: ``joints`` (required), ``amplitude`` (one value,
or one per listed joint), ``period`` (at least 0.5 s), ``offset`` (the goal of every
joint about which the listed ones swing: one value or one per joint, default
0), ``phase`` (one value or one per listed joint, default 0). Errors raise
:class:`GoalScriptError` with the line number.

Limits, so that no script can flood the control loop that runs it (a repeating script
fires its events again every cycle, and a cycle of a millisecond would fire them every
tick): a script has at most :data:`MAX_SCRIPT_CHARS` characters and
:data:`MAX_SCRIPT_LINES` lines; it lasts at least :data:`MIN_CYCLE_S` (0.5 s: its
``duration_s``, one cycle when it repeats), a sine's period is at least that too, and
one cycle holds at most :data:`MAX_EVENTS_PER_CYCLE` grasp and release lines.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from plant.units import LB_KG

__all__ = [
    "GoalEvent",
    "GoalScript",
    "GoalScriptError",
    "MAX_EVENTS_PER_CYCLE",
    "MAX_SCRIPT_CHARS",
    "MAX_SCRIPT_LINES",
    "MIN_CYCLE_S",
    "Segment",
    "SineTrajectory",
    "StepSequence",
    "parse_goal_script",
]

MAX_SCRIPT_CHARS = 32 * 1024
"""The longest goal script read, characters (a pick-and-place cycle takes well under 1 KiB)."""
MAX_SCRIPT_LINES = 1000
"""The most lines a goal script may have (comments and blank lines count)."""
MIN_CYCLE_S = 0.5
"""The shortest goal script, s: its duration (one cycle when it repeats), and a sine's shortest period."""
MAX_EVENTS_PER_CYCLE = 20
"""The most grasp and release lines in one script (one cycle of a repeating one)."""

AngleUnit = Literal["deg", "rad"]
EventKind = Literal["grasp", "release"]


class Segment(NamedTuple):
    """One hold of a step sequence: ``q_goal_rad`` (n,) from ``t_start_s`` until ``t_end_s``."""

    t_start_s: float
    t_end_s: float
    q_goal_rad: np.ndarray


class GoalEvent(NamedTuple):
    """A payload event of a pick-and-place script, at script time ``t_s``.

    ``grasp`` attaches ``payload_kg`` (> 0) at the end effector; ``release``
    detaches whatever is held (``payload_kg`` 0). The thesis's pick-and-place
    (Fig 4.11) attaches 3 lb at about 90 s and removes it at about 210 s.
    """

    t_s: float
    kind: EventKind
    payload_kg: float = 0.0


class GoalScript(ABC):
    """A goal ``q_goal(t)`` in rad for ``n_joints`` joints; ``duration_s`` is the run length it suggests.

    ``events`` are the script's payload events in time order (empty unless a
    pick-and-place script says otherwise).
    """

    n_joints: int
    duration_s: float
    events: tuple[GoalEvent, ...] = ()

    def __call__(self, t_s: float) -> np.ndarray:
        """The goal at one time, shape (n_joints,), rad."""
        return self.sample(np.array([t_s], dtype=float))[0]

    @abstractmethod
    def sample(self, t_s: ArrayLike) -> np.ndarray:
        """The goal at the times ``t_s`` (N,), shape (N, n_joints), rad."""

    @abstractmethod
    def to_text(self, angle_unit: AngleUnit = "deg") -> str:
        """The script in the text format; :func:`parse_goal_script` reads it back."""


class StepSequence(GoalScript):
    """Piecewise-constant goal: ``targets_rad[k]`` from ``times_s[k]`` on.

    Parameters
    ----------
    times_s : sequence of float, shape (K,)
        Step times, s, non-negative and strictly increasing.
    targets_rad : array, shape (K, n_joints)
        The goal from each step time on, rad.
    initial_rad : array, shape (n_joints,), optional
        The goal before the first step (default zeros).
    duration_s : float, optional
        Run length, at least the last step time. Default: the last step time
        plus the last interval between steps (required for a single step).
    events : sequence of GoalEvent, optional
        Payload events (grasp, release) at times within ``[0, duration_s]``;
        kept sorted by time (stable: events at one time keep their order).
    """

    def __init__(
        self,
        times_s: Sequence[float] | np.ndarray,
        targets_rad: ArrayLike,
        initial_rad: ArrayLike | None = None,
        duration_s: float | None = None,
        events: Sequence[GoalEvent] = (),
    ) -> None:
        times = _finite_array("times_s", times_s)
        if times.ndim != 1 or times.size == 0:
            raise ValueError(f"times_s must be a non-empty 1-D sequence, got shape {times.shape}")
        if times[0] < 0.0:
            raise ValueError(f"times_s must be >= 0, got {times[0]}")
        if np.any(np.diff(times) <= 0.0):
            raise ValueError("times_s must be strictly increasing")
        targets = _finite_array("targets_rad", targets_rad)
        if targets.ndim != 2 or targets.shape[0] != times.size or targets.shape[1] == 0:
            raise ValueError(
                f"targets_rad must have shape (len(times_s), n_joints) = ({times.size}, n), got {targets.shape}"
            )
        n = targets.shape[1]
        initial = np.zeros(n) if initial_rad is None else _finite_array("initial_rad", initial_rad)
        if initial.shape != (n,):
            raise ValueError(f"initial_rad must have shape ({n},), got {initial.shape}")
        if duration_s is None:
            if times.size == 1:
                raise ValueError("duration_s is needed for a single step (there is no interval to repeat)")
            duration_s = float(times[-1]) + float(times[-1] - times[-2])  # Python floats: inf, no warning
        duration_s = float(duration_s)
        if not np.isfinite(duration_s) or duration_s < times[-1]:
            raise ValueError(f"duration_s must be finite and >= the last step time {times[-1]}, got {duration_s}")
        self.times_s = _frozen(times)
        self.targets_rad = _frozen(targets)
        self.initial_rad = _frozen(initial)
        self.n_joints = n
        self.duration_s = duration_s
        self.events = _checked_events(events, duration_s)
        self._table_rad = np.vstack([initial, targets])

    @classmethod
    def alternating(
        cls,
        n_joints: int,
        joints: Sequence[int],
        amplitude_rad: float | ArrayLike,
        hold_s: float,
        n_steps: int,
        start_s: float = 0.0,
        offset_rad: float | ArrayLike = 0.0,
    ) -> StepSequence:
        """Steps that toggle the listed joints between ``offset + amplitude`` and ``offset``.

        The goal starts at ``offset_rad`` (every joint; scalar or (n_joints,)),
        the first step at ``start_s`` goes to ``offset + amplitude_rad`` on
        ``joints`` (0-based; amplitude scalar or one per listed joint), the next
        back to the offset, and so on every ``hold_s``; the other joints stay at
        the offset. Every step thus has size ``|amplitude|``, so averaged metrics
        compare like with like (the thesis steps King Louie by 40 deg, Fig 3.8).
        Negative amplitudes step the other way. ``duration_s`` is
        ``start_s + n_steps * hold_s``.
        """
        idx = _joint_indices(joints, n_joints)
        offset = _broadcast("offset_rad", offset_rad, n_joints)
        amplitude = _broadcast("amplitude_rad", amplitude_rad, len(idx))
        if not (np.isfinite(hold_s) and hold_s > 0.0):
            raise ValueError(f"hold_s must be finite and > 0, got {hold_s}")
        if not (np.isfinite(start_s) and start_s >= 0.0):
            raise ValueError(f"start_s must be finite and >= 0, got {start_s}")
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps}")
        n_steps = int(n_steps)
        targets = np.tile(offset, (n_steps, 1))
        targets[0::2, idx] += amplitude
        times = start_s + hold_s * np.arange(n_steps)
        return cls(times, targets, initial_rad=offset, duration_s=start_s + n_steps * hold_s)

    def sample(self, t_s: ArrayLike) -> np.ndarray:
        """The goal at the times ``t_s`` (N,), shape (N, n_joints); a step applies from its time on."""
        t = _sample_times(t_s)
        return self._table_rad[np.searchsorted(self.times_s, t, side="right")]

    def segments(self) -> list[Segment]:
        """The holds ``(t_start_s, t_end_s, q_goal_rad)``, one per step; the last ends at ``duration_s``.

        These are the step segments of the metrics (docs/architecture.md, "Metrics,
        defined once"); the hold before the first step is not one.
        """
        ends = np.append(self.times_s[1:], self.duration_s)
        return [Segment(float(t0), float(t1), q.copy()) for t0, t1, q in zip(self.times_s, ends, self.targets_rad)]

    def to_text(self, angle_unit: AngleUnit = "deg") -> str:
        """``initial``, ``step``, ``grasp``/``release`` and ``end`` lines in time order
        (a step before an event at the same time), every joint given with ``q=``."""
        timed = [(float(t), 0, k, f"step t={_fmt(t)}s q={_fmt_angles(q, angle_unit)}")
                 for k, (t, q) in enumerate(zip(self.times_s, self.targets_rad))]
        timed += [(e.t_s, 1, k, _event_text(e)) for k, e in enumerate(self.events)]
        lines = [f"initial q={_fmt_angles(self.initial_rad, angle_unit)}"]
        lines += [text for *_, text in sorted(timed)]
        lines.append(f"end t={_fmt(self.duration_s)}s")
        return "\n".join(lines) + "\n"


class SineTrajectory(GoalScript):
    """``q_goal_j(t) = offset_j + amplitude_j sin(2 pi t / period_s + phase_j)`` on the listed joints.

    The thesis's sine test (Fig 4.12, Table 4.3) swings links 2-4 of King
    Louie; only the RMS error is reported for it.

    Parameters
    ----------
    amplitude_rad : float or array, shape (len(joints),)
        Amplitude per listed joint, rad.
    period_s : float
        Period, s, > 0.
    offset_rad : float or array, shape (n_joints,)
        The goal of every joint, about which the listed joints swing, rad.
    joints : sequence of int
        The swinging joints, 0-based, distinct.
    n_joints : int
        Number of joints of the arm.
    phase_rad : float or array, shape (len(joints),)
        Phase at t = 0, rad (0: start at the offset, moving up).
    duration_s : float, optional
        Run length, > 0 (default one period).
    """

    def __init__(
        self,
        amplitude_rad: float | ArrayLike,
        period_s: float,
        offset_rad: float | ArrayLike,
        joints: Sequence[int],
        n_joints: int,
        phase_rad: float | ArrayLike = 0.0,
        duration_s: float | None = None,
    ) -> None:
        self.joints = _joint_indices(joints, n_joints)
        self.amplitude_rad = _frozen(_broadcast("amplitude_rad", amplitude_rad, len(self.joints)))
        self.offset_rad = _frozen(_broadcast("offset_rad", offset_rad, n_joints))
        self.phase_rad = _frozen(_broadcast("phase_rad", phase_rad, len(self.joints)))
        period_s = float(period_s)
        if not (np.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be finite and > 0, got {period_s}")
        duration_s = period_s if duration_s is None else float(duration_s)
        if not (np.isfinite(duration_s) and duration_s > 0.0):
            raise ValueError(f"duration_s must be finite and > 0, got {duration_s}")
        self.period_s = period_s
        self.n_joints = n_joints
        self.duration_s = duration_s

    def sample(self, t_s: ArrayLike) -> np.ndarray:
        """The goal at the times ``t_s`` (N,), shape (N, n_joints), rad."""
        t = _sample_times(t_s)
        q = np.tile(self.offset_rad, (t.size, 1))
        q[:, self.joints] += self.amplitude_rad * np.sin(2.0 * np.pi * t[:, None] / self.period_s + self.phase_rad)
        return q

    def to_text(self, angle_unit: AngleUnit = "deg") -> str:
        """One ``sine`` line (joints as link numbers) and an ``end`` line."""
        joints = ",".join(str(j + 1) for j in self.joints)
        return (
            f"sine joints={joints} amplitude={_fmt_angles(self.amplitude_rad, angle_unit)} "
            f"period={_fmt(self.period_s)}s offset={_fmt_angles(self.offset_rad, angle_unit)} "
            f"phase={_fmt_angles(self.phase_rad, angle_unit)}\nend t={_fmt(self.duration_s)}s\n"
        )


class GoalScriptError(ValueError):
    """A malformed goal script; ``line`` is the 1-based line number (None: the script as a whole)."""

    def __init__(self, line: int | None, message: str) -> None:
        self.line = line
        self.message = message
        super().__init__(message if line is None else f"line {line}: {message}")


def parse_goal_script(text: str, joint_names: Sequence[str]) -> GoalScript:
    """Read a goal script in the text format of this module's docstring.

    Parameters
    ----------
    text : str
        The script.
    joint_names : sequence of str
        The arm's joints in order; they fix ``n_joints`` and the names usable
        as keys (case-insensitive, so they must differ in more than case).

    Returns
    -------
    StepSequence or SineTrajectory

    Raises
    ------
    GoalScriptError
        On any malformed line, with its number and what is wrong.
    """
    names = tuple(str(n).lower() for n in joint_names)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"joint_names must be non-empty and distinct (ignoring case), got {tuple(joint_names)}")
    return _Parser(names).parse(text)


# --- parsing ---------------------------------------------------------------

_NUMBER_RE = re.compile(r"([+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:e[+-]?[0-9]+)?)(deg|rad|s)?")
_LINK_RE = re.compile(r"q?([0-9]{1,9})")
_RAD_PER = {"deg": np.pi / 180.0, "rad": 1.0}
_STEP_KEYS = ("t", "q")
_PAYLOAD_RE = re.compile(r"((?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:e[+-]?[0-9]+)?)(lb|kg)")
_COMMANDS = ("initial", "step", "grasp", "release", "sine", "end")


class _Parser:
    """One pass over the lines; holds what the lines so far have set."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.n = len(names)
        self.initial = np.zeros(self.n)
        self.times: list[float] = []
        self.targets: list[np.ndarray] = []
        self.sine: dict | None = None
        self.events: list[tuple[int, GoalEvent]] = []  # (line, event)
        self.end_s: float | None = None
        self.line = 0

    def error(self, message: str) -> GoalScriptError:
        return GoalScriptError(self.line, message)

    def parse(self, text: str) -> GoalScript:
        if len(text) > MAX_SCRIPT_CHARS:
            raise GoalScriptError(None, f"the script has {len(text)} characters; a goal script has at most "
                                  f"{MAX_SCRIPT_CHARS} characters")
        lines = text.split("\n")
        if len(lines) > MAX_SCRIPT_LINES:
            raise GoalScriptError(None, f"the script has {len(lines)} lines; a goal script has at most "
                                  f"{MAX_SCRIPT_LINES} lines")
        for self.line, raw in enumerate(lines, start=1):
            code = re.sub(r"\s*([=,])\s*", r"\1", raw.split("#", 1)[0].lower())
            tokens = code.split()
            if not tokens:
                continue
            command, *rest = tokens
            if self.end_s is not None:
                raise self.error(f"nothing may follow the end line, got {command!r}")
            handler = getattr(self, f"_{command}", None) if command in _COMMANDS else None
            if handler is None:
                raise self.error(f"unknown command {command!r}; expected {', '.join(_COMMANDS[:-1])} or end")
            handler(*self.fields(rest))
        return self.build()

    def build(self) -> GoalScript:
        if self.sine is None and not self.times:
            raise GoalScriptError(None, "the script has no step or sine line")
        if len(self.times) == 1 and self.end_s is None:
            raise GoalScriptError(None, "a script with a single step needs an 'end t=...' line")
        if self.events and self.sine is not None:
            raise GoalScriptError(self.events[0][0], "grasp and release go with step lines, not with a sine")
        if len(self.events) > MAX_EVENTS_PER_CYCLE:
            raise GoalScriptError(self.events[MAX_EVENTS_PER_CYCLE][0], f"a script has at most "
                                  f"{MAX_EVENTS_PER_CYCLE} grasp and release lines (one cycle of a repeating one)")
        try:  # what no single line decides, e.g. a default run length that overflows
            if self.sine is not None:
                script: GoalScript = SineTrajectory(n_joints=self.n, duration_s=self.end_s, **self.sine)
            else:
                script = StepSequence(self.times, np.array(self.targets), self.initial, self.end_s)
        except ValueError as error:
            raise GoalScriptError(None, str(error)) from None
        if script.duration_s < MIN_CYCLE_S:
            raise GoalScriptError(None, f"the script lasts {_fmt(script.duration_s)} s; a goal script lasts at least "
                                  f"{_fmt(MIN_CYCLE_S)} s (the shortest cycle a repeating one may have)")
        if not self.events:
            return script
        for line, event in self.events:
            if event.t_s > script.duration_s:
                raise GoalScriptError(
                    line, f"{event.kind} at t={_fmt(event.t_s)}s comes after the run's end at "
                    f"t={_fmt(script.duration_s)}s")
        try:
            return StepSequence(self.times, np.array(self.targets), self.initial, self.end_s,
                                events=[event for _, event in self.events])
        except ValueError as error:
            raise GoalScriptError(None, str(error)) from None

    def fields(self, tokens: list[str]) -> tuple[dict[str, str], str | None]:
        """``key=value`` tokens as a dict, and the line's bare angle unit."""
        fields: dict[str, str] = {}
        unit = None
        for token in tokens:
            if token in _RAD_PER:
                if unit is not None and unit != token:
                    raise self.error(f"the line names two units, {unit!r} and {token!r}")
                unit = token
                continue
            key, eq, value = token.partition("=")
            if not (key and eq and value):
                raise self.error(f"expected key=value or a unit (deg, rad), got {token!r}")
            if key in fields:
                raise self.error(f"{key!r} is given twice")
            fields[key] = value
        return fields, unit

    def _initial(self, fields: dict[str, str], unit: str | None) -> None:
        if self.times or self.sine is not None:
            raise self.error("'initial' must come before the steps and cannot go with a sine")
        if "t" in fields:
            raise self.error("'initial' takes no time t")
        self.initial = self.assignments(fields, unit, self.initial)

    def _step(self, fields: dict[str, str], unit: str | None) -> None:
        if self.sine is not None:
            raise self.error("a script is either steps or one sine; this one already has a sine")
        if "t" not in fields:
            raise self.error("a step needs a time, e.g. 't=5s'")
        t = self.time("t", fields.pop("t"))
        if self.times and t <= self.times[-1]:
            raise self.error(f"step times must increase: t={_fmt(t)}s comes after t={_fmt(self.times[-1])}s")
        previous = self.targets[-1] if self.targets else self.initial
        self.times.append(t)
        self.targets.append(self.assignments(fields, unit, previous))

    def _grasp(self, fields: dict[str, str], unit: str | None) -> None:
        if set(fields) != {"t", "payload"}:
            raise self.error("'grasp' takes t and payload (e.g. 'grasp t=6s payload=3lb')")
        match = _PAYLOAD_RE.fullmatch(fields["payload"])
        if not match:
            raise self.error(f"payload: {fields['payload']!r} is not a mass in lb or kg (e.g. payload=3lb)")
        kg = float(match[1]) * (LB_KG if match[2] == "lb" else 1.0)
        if not (np.isfinite(kg) and kg > 0.0):
            raise self.error(f"payload must be a finite mass > 0, got {fields['payload']!r}")
        self.events.append((self.line, GoalEvent(self.time("t", fields["t"]), "grasp", kg)))

    def _release(self, fields: dict[str, str], unit: str | None) -> None:
        if set(fields) != {"t"}:
            raise self.error("'release' takes exactly one field, t (e.g. 'release t=14s')")
        self.events.append((self.line, GoalEvent(self.time("t", fields["t"]), "release")))

    def _end(self, fields: dict[str, str], unit: str | None) -> None:
        if set(fields) != {"t"}:
            raise self.error("'end' takes exactly one field, t (e.g. 'end t=20s')")
        t = self.time("t", fields["t"])
        if self.times and t < self.times[-1]:
            raise self.error(f"end t={_fmt(t)}s comes before the last step at t={_fmt(self.times[-1])}s")
        if not self.times and t <= 0.0:
            raise self.error("end t must be > 0")
        self.end_s = t

    def _sine(self, fields: dict[str, str], unit: str | None) -> None:
        if self.times or self.sine is not None:
            raise self.error("a script is either steps or one sine line")
        unknown = set(fields) - {"joints", "amplitude", "period", "offset", "phase"}
        if unknown:
            raise self.error(f"unknown sine field(s) {', '.join(sorted(unknown))}")
        missing = [k for k in ("joints", "amplitude", "period") if k not in fields]
        if missing:
            raise self.error(f"a sine needs {', '.join(missing)}")
        joints = [self.joint(ref) for ref in fields["joints"].split(",")]
        if len(set(joints)) != len(joints):
            raise self.error("sine joints must be distinct")
        period = self.time("period", fields["period"])
        if period <= 0.0:
            raise self.error("period must be > 0")
        if period < MIN_CYCLE_S:
            raise self.error(f"period={_fmt(period)}s: a sine's period is at least {_fmt(MIN_CYCLE_S)} s")
        self.sine = {
            "joints": joints,
            "period_s": period,
            "amplitude_rad": self.angles("amplitude", fields["amplitude"], unit, (1, len(joints))),
            "offset_rad": self.angles("offset", fields.get("offset", "0"), unit, (1, self.n)),
            "phase_rad": self.angles("phase", fields.get("phase", "0"), unit, (1, len(joints))),
        }

    def assignments(self, fields: dict[str, str], unit: str | None, previous: np.ndarray) -> np.ndarray:
        """The goal after ``q=...`` or ``joint=value`` fields, starting from ``previous``."""
        if not fields:
            raise self.error("give the goal with q=... (every joint) or joint=value")
        if "q" in fields:
            if len(fields) > 1:
                raise self.error("use either q=... or joint=value fields, not both")
            return self.angles("q", fields["q"], unit, (self.n,))
        goal = previous.copy()
        seen: set[int] = set()
        for key, value in fields.items():
            j = self.joint(key)
            if j in seen:
                raise self.error(f"joint {self.names[j]} is given twice")
            seen.add(j)
            goal[j] = self.angles(key, value, unit, (1,))[0]
        return goal

    def joint(self, ref: str) -> int:
        """0-based index of a joint named by name, link number N or qN (from 1)."""
        if ref in self.names:
            return self.names.index(ref)
        match = _LINK_RE.fullmatch(ref)
        if match and 1 <= int(match[1]) <= self.n:
            return int(match[1]) - 1
        raise self.error(f"unknown joint {ref!r}; joints are {', '.join(self.names)} or link numbers 1..{self.n}")

    def number(self, key: str, text: str) -> tuple[float, str | None]:
        match = _NUMBER_RE.fullmatch(text)
        if not match:
            raise self.error(f"{key}: {text!r} is not a number with an optional unit (deg, rad, s)")
        value = float(match[1])
        if not np.isfinite(value):
            raise self.error(f"{key}: {text!r} is not a finite number")
        return value, match[2]

    def time(self, key: str, text: str) -> float:
        if "," in text:
            raise self.error(f"{key} takes one time, got {text!r}")
        value, unit = self.number(key, text)
        if unit not in (None, "s"):
            raise self.error(f"{key} is a time in seconds, got unit {unit!r}")
        if value < 0.0:
            raise self.error(f"{key} must be >= 0 s, got {text!r}")
        return value

    def angles(self, key: str, text: str, line_unit: str | None, counts: tuple[int, ...]) -> np.ndarray:
        """Angles in rad from ``a,b,...[unit]``; their count must be one of ``counts``."""
        parsed = [self.number(key, element) for element in text.split(",")]
        if any(unit == "s" for _, unit in parsed):
            raise self.error(f"{key} is an angle: use deg or rad, not s")
        list_unit = parsed[-1][1]
        values = []
        for value, unit in parsed:
            unit = unit or list_unit or line_unit
            if unit is None and value != 0.0:
                raise self.error(f"{key}={text}: an angle needs a unit, deg or rad (e.g. {key}={text}deg)")
            values.append(value * _RAD_PER[unit or "rad"])
        if len(values) not in counts:
            expected = " or ".join(str(c) for c in counts)
            raise self.error(f"{key} needs {expected} value(s), got {len(values)}")
        return np.array(values)


# --- helpers -----------------------------------------------------------------


def _finite_array(name: str, value: ArrayLike) -> np.ndarray:
    array = np.array(value, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


def _checked_events(events: Sequence[GoalEvent], duration_s: float) -> tuple[GoalEvent, ...]:
    """``events`` validated (kind, time within ``[0, duration_s]``, payload) and sorted by time."""
    checked = []
    for event in events:
        t, kind, kg = float(event.t_s), event.kind, float(event.payload_kg)
        if kind not in ("grasp", "release"):
            raise ValueError(f"event kind must be 'grasp' or 'release', got {kind!r}")
        if not (np.isfinite(t) and 0.0 <= t <= duration_s):
            raise ValueError(f"{kind} at t={t} s lies outside the run [0, {duration_s}] s")
        if kind == "grasp" and not (np.isfinite(kg) and kg > 0.0):
            raise ValueError(f"grasp at t={t} s needs a payload > 0 kg, got {kg}")
        if kind == "release" and kg != 0.0:
            raise ValueError(f"release at t={t} s takes no payload, got {kg} kg")
        checked.append(GoalEvent(t, kind, kg))
    return tuple(sorted(checked, key=lambda e: e.t_s))


def _event_text(event: GoalEvent) -> str:
    if event.kind == "grasp":
        return f"grasp t={_fmt(event.t_s)}s payload={_fmt(event.payload_kg)}kg"
    return f"release t={_fmt(event.t_s)}s"


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


def _broadcast(name: str, value: float | ArrayLike, n: int) -> np.ndarray:
    array = _finite_array(name, value)
    if array.shape not in ((), (1,), (n,)):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {array.shape}")
    return np.broadcast_to(array, (n,)).copy()


def _joint_indices(joints: Sequence[int], n_joints: int) -> tuple[int, ...]:
    if int(n_joints) != n_joints or n_joints < 1:
        raise ValueError(f"n_joints must be a positive integer, got {n_joints}")
    idx = tuple(int(j) for j in joints)
    if not idx or len(set(idx)) != len(idx) or any(j != k for j, k in zip(idx, joints)):
        raise ValueError(f"joints must be distinct integer indices, got {joints}")
    if min(idx) < 0 or max(idx) >= n_joints:
        raise ValueError(f"joints must be 0-based indices below n_joints={n_joints}, got {joints}")
    return idx


def _sample_times(t_s: ArrayLike) -> np.ndarray:
    t = _finite_array("t_s", t_s)
    if t.ndim != 1:
        raise ValueError(f"t_s must be 1-D, got shape {t.shape}")
    return t


def _fmt(x: float) -> str:
    """Shortest text that reads back as exactly ``x``, without a trailing '.0'."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def _fmt_angles(q_rad: np.ndarray, unit: AngleUnit) -> str:
    """``a,b,...unit``; degrees rounded to 12 significant digits (rad is exact)."""
    if unit == "deg":
        return ",".join(_fmt(float(f"{v:.12g}")) for v in np.rad2deg(q_rad)) + "deg"
    return ",".join(_fmt(v) for v in q_rad) + "rad"
