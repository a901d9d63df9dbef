"""How rerun shows a softarm recording: the blueprint written into every file.

Opened without one, a recording gets rerun's automatic layout: a view per entity, nothing
saying which view answers which question. :func:`recording_blueprint` (one function, as
rerun's examples do) lays a recording out for the questions people ask of a run:

- the arm in 3D with its goal ghost (a translucent blue copy at q_goal) and, beside it, the
  text log of the events: weights and gains changed, goals started, payload, e-stop, faults;
- **Tracking: is the arm following its goal?** one plot per joint, q, q_goal and (adaptive
  runs) q_ref of that joint only, and the payload;
- **Chambers: what did the pressures do?** per joint, both chambers' pressures and their
  commands (the pneumatic arms), or the commands (Baxter's impedance setpoints);
- **Adaptation: did theta settle?** theta and Omega (adaptive runs), the estimated inertia
  (the Grub's estimators);
- **Timing: did the loop keep up?** the controller's step time, the tick latency against its
  deadline and the deadline misses (live runs), or the QP time and fallbacks (experiments);
- the run's meta/run document.

:func:`comparison_blueprint` lays out two recordings merged into one file (``softarm
recordings compare``): each joint's q of both runs over the goal, their step times, their
events and the metrics side by side. Both only read the layout of
:mod:`console.recording_layout`, so they name exactly the entities the writers write.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from console.recording_layout import (
    COMPARE_METRICS, COMMAND,
    DEADLINE_MISSES,
    EVENTS,
    FALLBACKS,
    GOAL,
    GOAL_GHOST,
    INERTIA,
    META_RUN,
    OMEGA,
    P_MINUS,
    P_PLUS,
    PAYLOAD,
    Q_REF,
    QP_TIME,
    STEP_TIME,
    THETA,
    TICK_LATENCY,
    TRANSFORMS,
    Q,
    RecordingContents,
    Series,
)

__all__ = ["recording_blueprint", "comparison_blueprint", "TAB_NAMES"]

TAB_NAMES = {
    "tracking": "Tracking: is the arm following its goal?",
    "chambers": "Chambers: what did the pressures do?",
    "commands": "Commands: what did the controller ask for?",
    "adaptation": "Adaptation: did theta settle?",
    "timing": "Timing: did the loop keep up?",
    "run": "The run (meta/run)",
}
"""The tabs of the blueprint, by key (tests and docs name them from here)."""

_BLUE, _ORANGE, _GREEN = (31, 119, 180), (255, 127, 14), (44, 160, 44)
_RED, _LIGHT_RED, _LIGHT_BLUE, _GREY = (214, 39, 40), (255, 152, 150), (174, 199, 232), (110, 110, 110)


def _lines(series: Series, contents: RecordingContents, label: str, color: Sequence[int], show: int | None = None,
           width: float | None = None) -> Any:
    """A ``SeriesLines`` override: every column of ``series`` named ``<label> <column>`` and drawn
    in ``color``; only column ``show`` visible when given (one joint of a per-joint entity)."""
    import rerun as rr

    names = series.names(contents)
    return rr.SeriesLines(
        names=[f"{label} {name}" for name in names], colors=[list(color)] * len(names),
        widths=[width] * len(names) if width is not None else None,
        visible_series=[i == show for i in range(len(names))] if show is not None else None,
    )


def _column(series: Series, contents: RecordingContents, joint: str) -> int | None:
    """Which column of ``series`` is ``joint``'s (None: it has none)."""
    names = series.names(contents)
    return names.index(joint) if joint in names else None


def _plot(name: str, parts: list[tuple[str, Any]], legend: bool = True) -> Any:
    """A time series view of exactly the entities of ``parts`` (entity, SeriesLines override).
    ``legend=False`` for the per-joint views: rerun lists a hidden series in the legend too, so
    their title names the colours instead."""
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(name=name, contents=[f"+ /{entity}" for entity, _ in parts],
                              overrides={f"/{entity}": [lines] for entity, lines in parts},
                              plot_legend=None if legend else rrb.PlotLegend(visible=False))


def _grid(views: list[Any], name: str) -> Any:
    import rerun.blueprint as rrb

    return rrb.Grid(*views, name=name, grid_columns=2 if len(views) <= 4 else 3)


def _tracking(c: RecordingContents, prefix: str = "", label: str = "") -> list[Any]:
    views = []
    for j, joint in enumerate(c.joint_names):
        parts = [(prefix + Q.entity, _lines(Q, c, f"{label}q", _BLUE, j, 2.0)),
                 (prefix + GOAL.entity, _lines(GOAL, c, f"{label}q_goal", _ORANGE, j, 1.5))]
        k = _column(Q_REF, c, joint)
        if c.has(Q_REF) and k is not None:
            parts.append((prefix + Q_REF.entity, _lines(Q_REF, c, f"{label}q_ref", _GREEN, k, 1.0)))
        views.append(_plot(f"J{j + 1} {joint} [deg]: q blue, q_goal orange" + (", q_ref green" if len(parts) > 2 else ""),
                           parts, legend=False))
    if c.has(PAYLOAD):
        views.append(_plot("payload [kg]", [(prefix + PAYLOAD.entity, _lines(PAYLOAD, c, label, _GREY))]))
    return views


def _chambers(c: RecordingContents) -> Any | None:
    import rerun as rr
    import rerun.blueprint as rrb

    if not c.has(COMMAND):
        return None
    if not (c.has(P_PLUS) and c.has(P_MINUS)):  # Baxter: the impedance setpoints
        return rrb.TimeSeriesView(name=TAB_NAMES["commands"] + f" ({COMMAND.entity})", contents=[f"+ /{COMMAND.entity}"])
    inputs = list(c.input_names)
    colors = [list(_LIGHT_RED if "plus" in name else _LIGHT_BLUE) for name in inputs]
    views = []
    for j, joint in enumerate(c.joint_names):
        mine = set(c.inputs_of(joint))  # the command entity holds every input: show this joint's two
        commands = rr.SeriesLines(names=[f"command {n}" for n in inputs], colors=colors, widths=[1.0] * len(inputs),
                                  visible_series=[i in mine for i in range(len(inputs))])
        views.append(_plot(f"J{j + 1} {joint} [kPa]: p+ red, p- blue, commands light", [
            (P_PLUS.entity, _lines(P_PLUS, c, "p+", _RED, j, 2.0)),
            (P_MINUS.entity, _lines(P_MINUS, c, "p-", _BLUE, j, 2.0)),
            (COMMAND.entity, commands),
        ], legend=False))
    return _grid(views, TAB_NAMES["chambers"])


def _adaptation(c: RecordingContents) -> Any | None:
    import rerun.blueprint as rrb

    views = []
    if c.has(THETA):
        views.append(rrb.TimeSeriesView(name="theta: the adapted weights (settled when flat)",
                                        contents=[f"+ /{THETA.entity}"]))
    if c.has(OMEGA):
        views.append(rrb.TimeSeriesView(name="Omega per adapted joint [rad/s^2]", contents=[f"+ /{OMEGA.entity}"]))
    if c.has(INERTIA):
        views.append(rrb.TimeSeriesView(name="estimated inertia in the MPC model [kg m^2]",
                                        contents=[f"+ /{INERTIA.entity}"]))
    return rrb.Vertical(*views, name=TAB_NAMES["adaptation"]) if views else None


def _timing(c: RecordingContents) -> Any | None:
    import rerun.blueprint as rrb

    views = []
    if c.has(STEP_TIME):
        entities = [s for s in (STEP_TIME, QP_TIME) if c.has(s)]
        views.append(rrb.TimeSeriesView(name="controller step time" + (" and QP time" if len(entities) > 1 else "")
                                        + " [us]", contents=[f"+ /{s.entity}" for s in entities]))
    if c.has(TICK_LATENCY):
        deadline = (f" (a deadline miss: over one control period, {c.control_period_s * 1e6:.0f} us)"
                    if c.control_period_s else "")
        views.append(rrb.TimeSeriesView(name=f"tick latency [us]{deadline}", contents=[f"+ /{TICK_LATENCY.entity}"]))
    if c.has(DEADLINE_MISSES):
        views.append(rrb.TimeSeriesView(name="deadline misses in this run (cumulative; flat: none)",
                                        contents=[f"+ /{DEADLINE_MISSES.entity}"]))
    if c.has(FALLBACKS):
        views.append(rrb.TimeSeriesView(name="QP fallbacks to the previous plan", contents=[f"+ /{FALLBACKS.entity}"]))
    return rrb.Vertical(*views, name=TAB_NAMES["timing"]) if views else None


def _arm(c: RecordingContents) -> Any:
    import rerun.blueprint as rrb

    if c.robot is None:
        return rrb.TextDocumentView(name="The run", origin=f"/{META_RUN}")
    contents = [f"+ /{c.robot.strip('/')}/**", f"- /{c.robot.strip('/')}/collision_geometries/**",
                f"+ /{TRANSFORMS}/**"]
    if c.ghost:
        contents.append(f"+ /{GOAL_GHOST}/**")
    eye = (rrb.EyeControls3D(position=c.eye[0], look_target=c.eye[1], eye_up=(0.0, 0.0, 1.0))
           if c.eye is not None else None)
    return rrb.Spatial3DView(name="The arm" + (" and its goal (the blue ghost)" if c.ghost else ""), origin="/",
                             contents=contents, eye_controls=eye)


def _panels() -> list[Any]:
    import rerun.blueprint as rrb

    return [rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="expanded")]


def recording_blueprint(contents: RecordingContents) -> Any:
    """The blueprint of a recording of ``contents`` (module docstring): write it into the file with
    ``RecordingStream.send_blueprint`` so that rerun opens the file laid out."""
    import rerun.blueprint as rrb

    c = contents
    left = rrb.Vertical(
        _arm(c),
        rrb.TextLogView(name="Events: gains, goals, payload, e-stop, faults", origin=f"/{EVENTS}"),
        row_shares=[3, 2],
    )
    tabs = [_grid(_tracking(c), TAB_NAMES["tracking"]), _chambers(c), _adaptation(c), _timing(c),
            rrb.TextDocumentView(name=TAB_NAMES["run"], origin=f"/{META_RUN}")]
    right = rrb.Tabs(*[t for t in tabs if t is not None], active_tab=0)
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[2, 3]), *_panels(), auto_views=False)


def comparison_blueprint(a: RecordingContents, b: RecordingContents, prefix_a: str, prefix_b: str,
                         label_a: str, label_b: str) -> Any:
    """The blueprint of two recordings merged into one file under ``prefix_a/`` and ``prefix_b/``
    (their entities, and their times from their starts): per joint both runs' q over the first
    one's goal, their step times, their events, and the metrics table (:data:`COMPARE_METRICS`)."""
    import rerun.blueprint as rrb

    joints = list(dict.fromkeys([*a.joint_names, *b.joint_names]))
    views = []
    for j, joint in enumerate(joints):
        parts = []
        for c, prefix, label, color in ((a, prefix_a, label_a, _BLUE), (b, prefix_b, label_b, _RED)):
            k = _column(Q, c, joint)
            if k is not None and c.has(Q):
                parts.append((f"{prefix}/{Q.entity}", _lines(Q, c, f"{label}: q", color, k, 2.0)))
        for c, prefix, label in ((a, prefix_a, label_a), (b, prefix_b, label_b)):
            k = _column(GOAL, c, joint)
            if k is not None and c.has(GOAL):
                parts.append((f"{prefix}/{GOAL.entity}", _lines(GOAL, c, f"{label}: q_goal", _GREY, k, 1.0)))
        views.append(_plot(f"J{j + 1} {joint} [deg]: {label_a} blue, {label_b} red, q_goal grey", parts,
                           legend=False))
    step = [(f"{p}/{STEP_TIME.entity}", _lines(STEP_TIME, c, label, color))
            for c, p, label, color in ((a, prefix_a, label_a, _BLUE), (b, prefix_b, label_b, _RED)) if c.has(STEP_TIME)]
    left = rrb.Vertical(
        rrb.TextDocumentView(name="Metrics side by side", origin=f"/{COMPARE_METRICS}"),
        rrb.TextLogView(name=f"Events of {label_a}", origin=f"/{prefix_a}/{EVENTS}"),
        rrb.TextLogView(name=f"Events of {label_b}", origin=f"/{prefix_b}/{EVENTS}"),
        row_shares=[3, 1, 1],
    )
    tabs = [_grid(views, TAB_NAMES["tracking"])]
    if step:
        tabs.append(rrb.Vertical(_plot("controller step time [us]", step), name=TAB_NAMES["timing"]))
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Tabs(*tabs, active_tab=0), column_shares=[2, 3]), *_panels(),
                         auto_views=False)
