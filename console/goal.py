"""Goals as the live console runs them: built from an operator's few numbers, run in sim time.

The operator asks for a goal in one of three ways (the viser "Goal" folder or
``PUT /api/goal``):

- steps: the chosen joints toggle between ``offset`` and ``offset + amplitude``
  every ``hold_s`` seconds (:meth:`controllers.goals.StepSequence.alternating`),
  the first step at once;
- sine: the chosen joints swing ``offset + amplitude sin(2 pi t / period_s)``
  (:class:`controllers.goals.SineTrajectory`);
- a goal script in the text format of :mod:`controllers.goals`.

A :class:`LiveGoal` ties such a script to the sim time at which it started
(goal times are relative to it) and says what happens after the script's
``duration_s``: repeat it (steps and sine, until stopped) or hold its last goal
(text scripts, which say how long they run with ``end t=...``). Stopping holds
the goal the script had reached. Pure and immutable: the control loop swaps one
:class:`LiveGoal` for another between ticks.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from importlib import resources
from dataclasses import dataclass
from typing import Literal

import numpy as np

from controllers.goals import MIN_CYCLE_S, GoalEvent, GoalScript, SineTrajectory, StepSequence, parse_goal_script
from plant import LB_KG
from plant.interface import PlantInfo
from plant.model import PAYLOAD_TOLERANCE_KG, payload_limit_text

__all__ = [
    "GoalKind",
    "LiveGoal",
    "resolve_joints",
    "build_steps",
    "build_sine",
    "parse_goal_text",
    "check_goal_limits",
    "demo_scripts",
    "DemoScript",
    "append_pose",
]

GoalKind = Literal["steps", "sine", "text", "hold"]

# Slack on joint limits (rad), so a goal exactly at a limit given in degrees is accepted.
_LIMIT_TOLERANCE_RAD = 1e-9


def resolve_joints(refs: Sequence[int | str], info: PlantInfo) -> tuple[int, ...]:
    """0-based joint indices of ``refs``: link numbers from 1 (as in the thesis) or joint names.

    Raises:
        ValueError: an empty list, an unknown name or number, or a joint named twice.
    """
    if not refs:
        raise ValueError(f"joints: name at least one joint (link numbers 1..{info.n_joints} or joint names)")
    names = [n.lower() for n in info.joint_names]
    out: list[int] = []
    for ref in refs:
        if isinstance(ref, bool):  # a JSON true is not link 1
            index = -1
        elif isinstance(ref, int):
            index = ref - 1
        else:
            text = str(ref).strip().lower()
            index = names.index(text) if text in names else (int(text) - 1 if text.isdigit() else -1)
        if not 0 <= index < info.n_joints:
            raise ValueError(
                f"joints: unknown joint {ref!r}; {info.name} has links 1..{info.n_joints} "
                f"({', '.join(info.joint_names)})"
            )
        if index in out:
            raise ValueError(f"joints: {info.joint_names[index]} is given twice")
        out.append(index)
    return tuple(out)


def _offset_rad(offset_deg: float | Sequence[float], info: PlantInfo) -> np.ndarray:
    offset = np.asarray(offset_deg, dtype=float)
    if offset.shape not in ((), (info.n_joints,)):
        raise ValueError(f"offset_deg: give one value or {info.n_joints} (one per joint), got {offset.size}")
    if not np.all(np.isfinite(offset)):
        raise ValueError("offset_deg must be finite")
    return np.deg2rad(np.broadcast_to(offset, (info.n_joints,))).copy()


def _at_least(name: str, value: float, minimum: float, why: str) -> float:
    """``value`` as a float, or a ValueError: not finite, not > 0, or below ``minimum`` (``why`` says why)."""
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value:g}")
    if value < minimum:
        raise ValueError(f"{name} = {value:g} s: must be at least {minimum:g} s ({why})")
    return value


def build_steps(
    info: PlantInfo,
    amplitude_deg: float,
    hold_s: float,
    joints: Sequence[int],
    offset_deg: float | Sequence[float] = 0.0,
) -> StepSequence:
    """One period of alternating steps: ``offset + amplitude`` on ``joints`` for ``hold_s``, then ``offset``.

    Args:
        info: the plant (joint count and limits).
        amplitude_deg: step size, deg (negative steps the other way).
        hold_s: how long each goal is held, s.
        joints: 0-based joints that step (see :func:`resolve_joints`).
        offset_deg: the goal of every joint between steps (one value or one per joint).

    Returns a :class:`StepSequence` of two steps lasting ``2 hold_s``; run it with
    ``repeat=True`` to step until stopped. Raises ValueError for bad numbers, a hold
    shorter than half of :data:`controllers.goals.MIN_CYCLE_S` (the cycle, two holds,
    lasts at least 0.5 s, so that the goal cannot chatter at the control rate) or a goal
    outside the joint limits.
    """
    if not math.isfinite(float(amplitude_deg)):
        raise ValueError(f"amplitude_deg must be finite, got {amplitude_deg}")
    hold = _at_least("hold_s", hold_s, MIN_CYCLE_S / 2, f"a cycle of two holds lasts at least {MIN_CYCLE_S:g} s")
    script = StepSequence.alternating(
        info.n_joints, joints, math.radians(amplitude_deg), hold, 2,
        offset_rad=_offset_rad(offset_deg, info),
    )
    check_goal_limits(script, info)
    return script


def build_sine(
    info: PlantInfo,
    amplitude_deg: float,
    period_s: float,
    joints: Sequence[int],
    offset_deg: float | Sequence[float] = 0.0,
) -> SineTrajectory:
    """One period of ``offset + amplitude sin(2 pi t / period_s)`` on ``joints`` (0-based).

    Raises ValueError for bad numbers, a period shorter than
    :data:`controllers.goals.MIN_CYCLE_S` (0.5 s) or a goal outside the joint limits.
    """
    if not math.isfinite(float(amplitude_deg)):
        raise ValueError(f"amplitude_deg must be finite, got {amplitude_deg}")
    period = _at_least("period_s", period_s, MIN_CYCLE_S, "the shortest cycle of a goal")
    script = SineTrajectory(
        math.radians(amplitude_deg), period, _offset_rad(offset_deg, info),
        joints, info.n_joints,
    )
    check_goal_limits(script, info)
    return script


def parse_goal_text(text: str, info: PlantInfo) -> GoalScript:
    """A goal script in the text format of :mod:`controllers.goals`, for ``info``'s joints
    (within that module's limits: size, lines, a cycle of at least 0.5 s, events per cycle).

    Raises:
        controllers.goals.GoalScriptError: a malformed line (the message starts
            with ``line N:``).
        ValueError: a goal outside the joint limits.
    """
    script = parse_goal_script(text, info.joint_names)
    check_goal_limits(script, info)
    return script


@dataclass(frozen=True)
class DemoScript:
    """A goal script shipped with softarm: its name, text and the controller it is meant for
    (the file's ``# controller: NAME`` line; the console switches to it for the demo)."""

    name: str
    text: str
    controller: str | None


_DEMO_CONTROLLER_RE = re.compile(r"^#\s*controller:\s*([a-z0-9-]+)\s*$", re.MULTILINE)


def demo_scripts(plant: str) -> dict[str, DemoScript]:
    """The goal scripts shipped for ``plant`` (``console/demos/<plant>-<name>.txt``), by name;
    King Louie and the Grub have a "pick-and-place" cycle."""
    folder = resources.files("console") / "demos"
    prefix = f"{plant}-"
    demos = {}
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.startswith(prefix) and entry.name.endswith(".txt"):
            name = entry.name[len(prefix) : -len(".txt")]
            text = entry.read_text(encoding="utf-8")
            match = _DEMO_CONTROLLER_RE.search(text)
            demos[name] = DemoScript(name, text, match[1] if match else None)
    return demos


_STEP_TIME_RE = re.compile(r"^\s*step\s+t\s*=\s*([0-9.eE+-]+)\s*s?\b", re.IGNORECASE | re.MULTILINE)
_END_LINE_RE = re.compile(r"^\s*end\s+t\s*=\s*([0-9.eE+-]+)\s*s?\b.*$\n?", re.IGNORECASE | re.MULTILINE)


def append_pose(text: str, q_rad: Sequence[float] | np.ndarray, hold_s: float) -> str:
    """``text`` (a step script, possibly empty) with one more pose: ``step`` to ``q_rad`` (every
    joint, in deg) where the script ended, held ``hold_s``; the ``end`` line moves after it.

    This is the console's "add this pose": capture the arm where it stands as the next pose of a
    pick-and-place script. The script's other lines (grasp, release, comments) are kept.

    Raises:
        ValueError: ``hold_s`` not a positive number, or ``q_rad`` not finite.
    """
    hold = float(hold_s)
    if not (math.isfinite(hold) and hold > 0.0):
        raise ValueError(f"hold_s must be a positive number of seconds, got {hold_s!r}")
    q_deg = np.rad2deg(np.asarray(q_rad, dtype=float))
    if q_deg.ndim != 1 or not np.all(np.isfinite(q_deg)):
        raise ValueError("the pose must be finite joint angles")
    end = _END_LINE_RE.search(text)
    steps = [float(t) for t in _STEP_TIME_RE.findall(text)]
    if end is not None:
        t_new = float(end[1])
        text = text[: end.start()] + text[end.end():]
    else:
        t_new = steps[-1] + hold if steps else 0.0
    if steps and t_new <= steps[-1]:
        t_new = steps[-1] + hold
    body = text.rstrip("\n")
    angles = ",".join(f"{v:.1f}" for v in q_deg)
    lines = ([body] if body else []) + [f"step t={t_new:g}s q={angles} deg", f"end t={t_new + hold:g}s"]
    return "\n".join(lines) + "\n"


def _goal_extremes(script: GoalScript) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest goal per joint over the script, rad."""
    if isinstance(script, StepSequence):
        table = np.vstack([script.initial_rad, script.targets_rad])
        return table.min(axis=0), table.max(axis=0)
    if isinstance(script, SineTrajectory):
        lo, hi = script.offset_rad.copy(), script.offset_rad.copy()
        lo[list(script.joints)] -= np.abs(script.amplitude_rad)
        hi[list(script.joints)] += np.abs(script.amplitude_rad)
        return lo, hi
    samples = script.sample(np.linspace(0.0, script.duration_s, 2001))
    return samples.min(axis=0), samples.max(axis=0)


def check_goal_limits(script: GoalScript, info: PlantInfo) -> None:
    """Raise ValueError naming the joint when the script asks for an angle outside its limits,
    or naming the event when it grasps more than the plant can carry (beyond the plant's
    half-gram tolerance, :data:`plant.model.PAYLOAD_TOLERANCE_KG`: "payload=1.361kg", the
    thesis's figure for 3 lb, is 3 lb), with the limit exactly."""
    if script.n_joints != info.n_joints:
        raise ValueError(f"the goal has {script.n_joints} joints; {info.name} has {info.n_joints}")
    for event in script.events:  # the plant's own check (plant.model.validate_payload), ahead of time
        if event.payload_kg > info.max_payload_kg + PAYLOAD_TOLERANCE_KG:
            raise ValueError(
                f"the grasp at t={event.t_s:g} s takes {event.payload_kg:.6g} kg "
                f"({event.payload_kg / LB_KG:.6g} lb), more than {info.name}'s maximum payload of "
                f"{payload_limit_text(info.max_payload_kg)}"
            )
    lo, hi = _goal_extremes(script)
    for j, name in enumerate(info.joint_names):
        q_min, q_max = float(info.q_min_rad[j]), float(info.q_max_rad[j])
        for value in (lo[j], hi[j]):
            if value < q_min - _LIMIT_TOLERANCE_RAD or value > q_max + _LIMIT_TOLERANCE_RAD:
                raise ValueError(
                    f"the goal takes J{j + 1} ({name}) to {math.degrees(value):.1f} deg, outside its range "
                    f"{math.degrees(q_min):.1f} .. {math.degrees(q_max):.1f} deg"
                )


@dataclass(frozen=True)
class LiveGoal:
    """A goal script started at sim time ``t_start_s``, or a held goal.

    Attributes:
        kind: "steps", "sine", "text" or "hold" (no script: ``hold_rad`` throughout).
        script: the script (None when holding).
        t_start_s: sim time at which the script started; script time is
            ``t - t_start_s``.
        repeat: after ``script.duration_s``, start over (True) or hold the last goal.
        hold_rad: the goal when there is no script, shape (n_joints,).
    """

    kind: GoalKind
    script: GoalScript | None
    t_start_s: float
    repeat: bool
    hold_rad: np.ndarray

    @classmethod
    def hold(cls, q_rad: np.ndarray) -> LiveGoal:
        """Hold ``q_rad`` (rad, shape (n_joints,))."""
        q = np.array(q_rad, dtype=float)
        q.setflags(write=False)
        return cls("hold", None, 0.0, False, q)

    @classmethod
    def start(cls, kind: GoalKind, script: GoalScript, t_start_s: float, repeat: bool) -> LiveGoal:
        """Run ``script`` from sim time ``t_start_s``."""
        return cls(kind, script, float(t_start_s), bool(repeat), np.zeros(script.n_joints))

    def script_time_s(self, t_s: float) -> float:
        """Script time at sim time ``t_s``: from 0, wrapped when repeating, held at the end otherwise."""
        if self.script is None:
            return 0.0
        tau = max(0.0, t_s - self.t_start_s)
        duration = self.script.duration_s
        if self.repeat:
            return math.fmod(tau, duration)
        return min(tau, duration)

    def running(self, t_s: float) -> bool:
        """Whether a script drives the goal at sim time ``t_s`` (a finished one-shot script does not)."""
        if self.script is None:
            return False
        return self.repeat or t_s - self.t_start_s < self.script.duration_s

    def q_goal(self, t_s: float) -> np.ndarray:
        """The goal at sim time ``t_s``, rad, shape (n_joints,)."""
        if self.script is None:
            return self.hold_rad
        return self.script(self.script_time_s(t_s))

    def events_between(self, t0_s: float, t1_s: float) -> list[GoalEvent]:
        """The script's payload events due in the sim-time interval ``(t0_s, t1_s]``, in order.

        A repeating script fires its events again in every cycle (the event at
        script time 0 of cycle k at ``t_start_s + k * duration_s``); a one-shot
        script fires each once. The returned events carry their sim times.
        """
        if self.script is None or not self.script.events or t1_s <= t0_s:
            return []
        duration = self.script.duration_s
        start = self.t_start_s
        if self.repeat and duration > 0.0:
            first = max(0, math.floor((t0_s - start) / duration))
            last = max(0, math.floor((t1_s - start) / duration))
        else:
            first = last = 0
        due = []
        for cycle in range(first, last + 1):
            for event in self.script.events:
                t = start + cycle * duration + event.t_s
                if t0_s < t <= t1_s:
                    due.append(event._replace(t_s=t))
        return due

    def stopped(self, t_s: float) -> LiveGoal:
        """Stop the script at sim time ``t_s``: hold the goal it had reached."""
        return LiveGoal.hold(self.q_goal(t_s))

    def text(self) -> str | None:
        """The script in the text format (None when holding)."""
        return None if self.script is None else self.script.to_text("deg")
