"""The layout of a softarm recording: every entity path, once, for the writers and the readers.

A recording (``.rrd``) is written by the live recorder (:mod:`console.recorder`) and by the
experiments (:func:`console.recording.write_run_recording`), and read back by
:mod:`console.recording` (``softarm recordings list|show|compare``, the recordings API), by
the blueprint that says how rerun shows it (:mod:`console.recording_blueprint`) and by the
tests. All of them take the paths from here, so a writer and a reader cannot disagree on
where a quantity lives::

    meta/run                          the run: a JSON text document (static)
    plant/q_deg ... estimator/...     the time series of :data:`SERIES`, on the ``time`` timeline
    events/<kind>                     text logs (:func:`event_entity`)
    transforms/<joint>                the arm's joint transforms (:func:`transform_entity`)
    goal_ghost/...                    the goal ghost: the arm's moving links at q_goal
    A/..., B/..., compare/metrics     a comparison file: two recordings side by side

The paths are a contract (docs/operator-guide.md, "Recordings"): add, never rename.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "TIMELINE", "META_RUN", "EVENTS", "TRANSFORMS", "GOAL_GHOST", "GOAL_GHOST_FRAME_PREFIX",
    "GOAL_GHOST_RGBA", "COMPARE_PREFIXES", "COMPARE_METRICS", "Series", "SERIES", "SERIES_BY_ENTITY",
    "Q", "QD", "P_PLUS", "P_MINUS", "PAYLOAD", "GOAL", "COMMAND", "STEP_TIME", "QP_TIME", "FALLBACKS",
    "TICK_LATENCY", "DEADLINE_MISSES", "Q_REF", "OMEGA", "THETA", "INERTIA",
    "event_entity", "transform_entity", "ghost_transform_entity", "RecordingContents",
]

TIMELINE = "time"
"""The timeline of every series: seconds of plant (sim) time, kept by rerun in integer ns."""
META_RUN = "meta/run"
"""The run's description: a static JSON text document (plant, controller, joints, ...)."""
EVENTS = "events"
"""Parent of the text logs ``events/<kind>`` (:data:`console.loop.events.EVENT_KINDS` and ``run``)."""
TRANSFORMS = "transforms"
"""Parent of the joints' ``Transform3D`` series, one entity per joint (named frames of the URDF)."""
GOAL_GHOST = "goal_ghost"
"""Parent of the goal ghost: a translucent copy of the arm's moving links, posed at q_goal."""
GOAL_GHOST_FRAME_PREFIX = "goal_ghost/"
"""The ghost's URDF frames are the arm's with this prefix (rerun's ``frame_prefix``)."""
GOAL_GHOST_RGBA = (89, 166, 255, 90)
"""The ghost's colour, translucent blue (the 3D view's ghost: console.arm_scene)."""
COMPARE_PREFIXES = ("A", "B")
"""A comparison file (``softarm recordings compare``) holds its two recordings' entities under these."""
COMPARE_METRICS = "compare/metrics"
"""A comparison file's markdown table of the two runs' metrics side by side."""

Columns = Literal["joints", "inputs", "adapted", "theta", "single"]


@dataclass(frozen=True)
class Series:
    """One time series of a recording.

    Attributes:
        entity: its path.
        what: what it is, for people (the docs and the blueprint's titles).
        unit: its unit as shown ("deg", "kPa", "us", "" for none).
        columns: what its columns are: one per joint, per input, per adapted link, per theta
            element, or a single one named ``label``.
        label: the name of a single column.
        degrees: stored in degrees, held in radians in memory (the writers convert).
    """

    entity: str
    what: str
    unit: str
    columns: Columns
    label: str = ""
    degrees: bool = False

    def names(self, contents: RecordingContents) -> list[str]:
        """The names of this series' columns in a recording of ``contents``."""
        return {
            "joints": list(contents.joint_names),
            "inputs": list(contents.input_names),
            "adapted": list(contents.adapted_links),
            "theta": list(contents.theta_names),
            "single": [self.label],
        }[self.columns]


Q = Series("plant/q_deg", "joint angles, measured", "deg", "joints", degrees=True)
QD = Series("plant/qd_deg_s", "joint velocities, measured", "deg/s", "joints", degrees=True)
P_PLUS = Series("plant/p_plus_kpa", "pressure of the + chambers, measured", "kPa", "joints")
P_MINUS = Series("plant/p_minus_kpa", "pressure of the - chambers, measured", "kPa", "joints")
PAYLOAD = Series("plant/payload_kg", "payload", "kg", "single", "payload")
GOAL = Series("goal/q_deg", "the goal the controller tracked", "deg", "joints", degrees=True)
COMMAND = Series("command/u", "the input written", "", "inputs")
STEP_TIME = Series("controller/step_time_us", "controller step (NaN when none ran)", "us", "single", "step")
QP_TIME = Series("controller/qp_time_us", "the QP solver's own time", "us", "single", "qp")
FALLBACKS = Series("controller/fallbacks", "problems that fell back to the previous plan", "", "single",
                   "fallbacks")
TICK_LATENCY = Series("controller/tick_latency_us", "from when the tick was due to its command written", "us",
                      "single", "latency")
DEADLINE_MISSES = Series("controller/deadline_misses",
                         "ticks of this run whose command was written more than one control period after they "
                         "were due (console.deadline), cumulative", "", "single", "misses")
Q_REF = Series("adaptive/q_ref_deg", "the adaptive reference model (Eq 4.9)", "deg", "adapted", degrees=True)
OMEGA = Series("adaptive/omega_rad_s2", "Omega, the adaptive term (Eq 4.12)", "rad/s^2", "adapted")
THETA = Series("adaptive/theta", "theta, the adapted weights Omega is made of", "", "theta")
INERTIA = Series("estimator/inertia_kg_m2", "the estimated inertia in the MPC model", "kg m^2", "single", "I")

SERIES: tuple[Series, ...] = (Q, QD, P_PLUS, P_MINUS, PAYLOAD, GOAL, COMMAND, STEP_TIME, QP_TIME, FALLBACKS,
                              TICK_LATENCY, DEADLINE_MISSES, Q_REF, OMEGA, THETA, INERTIA)
"""Every time series a recording may hold, in the order of the docs' table."""
SERIES_BY_ENTITY: dict[str, Series] = {s.entity: s for s in SERIES}


def event_entity(kind: str) -> str:
    """The text log of events of ``kind`` (a plain slug: letters, digits, ``_``, ``-``)."""
    return f"{EVENTS}/{kind}"


def transform_entity(joint: str) -> str:
    """Where the arm's joint ``joint`` is moved (``Transform3D`` with the URDF's frames)."""
    return f"{TRANSFORMS}/{joint}"


def ghost_transform_entity(joint: str) -> str:
    """Where the goal ghost's joint ``joint`` is moved."""
    return f"{GOAL_GHOST}/{TRANSFORMS}/{joint}"


@dataclass(frozen=True)
class RecordingContents:
    """What one recording holds, as its blueprint needs to know it.

    Attributes:
        joint_names, input_names: the plant's joints and inputs.
        series: the entities of :data:`SERIES` the recording has.
        adapted_links, theta_names: an adaptive run's adapted joints and theta elements.
        robot: the entity of the arm's URDF (rerun's loader logs it at ``/<robot name>``), or
            None without a 3D arm.
        ghost: whether the goal ghost is there.
        control_period_s: the control period (the deadline of a tick), or None.
        title: what the recording is, one line (plant, controller).
        eye: where the 3D view looks from and at, (position, target) in m, or None (rerun's choice).
    """

    joint_names: tuple[str, ...]
    input_names: tuple[str, ...]
    series: frozenset[str]
    adapted_links: tuple[str, ...] = ()
    theta_names: tuple[str, ...] = ()
    robot: str | None = None
    ghost: bool = False
    control_period_s: float | None = None
    title: str = ""
    eye: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def has(self, series: Series) -> bool:
        """Whether the recording holds ``series``."""
        return series.entity in self.series

    def inputs_of(self, joint: str) -> list[int]:
        """The inputs of ``joint`` (input names are ``<joint>/<what>``), by index."""
        return [i for i, name in enumerate(self.input_names) if name.split("/", 1)[0] == joint]
