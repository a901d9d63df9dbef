"""The console's live uPlot charts: their series and the data they show, from the runtime's history.

Pure functions of a :class:`~console.runtime.History` (no viser server, no
clocks), so what an operator sees is testable:

- :func:`angle_series` / :func:`angle_data`: q (solid), q_goal (dashed) and
  q_ref (dotted) per joint in deg, and gain changes as markers along the top
  of the chart at the sim times they took effect;
- :func:`step_series` / :func:`step_data`: the controller's longest step per
  history sample against the control period, us, and the control rate
  achieved, Hz (the loop rate);
- :func:`pressure_series` / :func:`pressure_data`: measured chamber pressures
  (solid) and the commanded pressures (dashed) per input, kPa, on the
  pneumatic arms; Baxter's q_des commands, deg.

Each chart shows the last :data:`PLOT_WINDOW_S` of sim time.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import viser.uplot

from plant.interface import InputKind, PlantInfo

from console.runtime import History

__all__ = [
    "PLOT_COLORS", "PLOT_WINDOW_S", "MAX_POINTS", "GOAL_DASH", "REF_DASH",
    "window", "angle_series", "angle_data", "step_series", "step_axes", "step_data", "pressure_series", "pressure_data",
    "gain_marker_values", "angle_scales",
]

PLOT_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf")
PLOT_WINDOW_S = 10.0
MAX_POINTS = 400  # per series and chart: a chart 400 px wide shows no more; fewer to send
GOAL_DASH = (6.0, 4.0)
REF_DASH = (2.0, 3.0)
_MARKER = "#000000"
_MARKER_SCALE = "marker"
_MARKER_Y = 0.96  # markers along the top of the chart


def _color(i: int) -> str:
    return PLOT_COLORS[i % len(PLOT_COLORS)]


def window(history: History) -> tuple[np.ndarray, np.ndarray]:
    """Times and indices of the last :data:`PLOT_WINDOW_S` of ``history``, at most
    :data:`MAX_POINTS` of them (every k-th sample, the newest kept), at least two (repeated if
    need be: uPlot wants two). No samples: two times and no indices."""
    t_s = history.t_s
    if len(t_s) >= 2:
        keep = np.flatnonzero(t_s >= t_s[-1] - PLOT_WINDOW_S)
    else:
        keep = np.arange(len(t_s))
    if len(keep) > MAX_POINTS:
        stride = -(-len(keep) // MAX_POINTS)
        keep = keep[::-1][::stride][::-1]
    if len(keep) == 0:
        return np.array([0.0, 1e-3]), np.array([], int)
    if len(keep) < 2:
        return np.array([t_s[keep[0]], t_s[keep[0]] + 1e-3]), np.repeat(keep, 2)
    return t_s[keep], keep


def _axes() -> dict[str, viser.uplot.Scale]:
    return {"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)}


def angle_series(n_joints: int) -> tuple[viser.uplot.Series, ...]:
    """t, q, q_goal and q_ref per joint, then the gain-change markers (points, no line)."""
    series = [viser.uplot.Series(label="t (s)")]
    series += [viser.uplot.Series(label=f"J{i + 1} q", stroke=_color(i), width=2) for i in range(n_joints)]
    series += [viser.uplot.Series(label=f"J{i + 1} goal", stroke=_color(i), width=1.5, dash=GOAL_DASH)
               for i in range(n_joints)]
    series += [viser.uplot.Series(label=f"J{i + 1} q_ref", stroke=_color(i), width=1, dash=REF_DASH)
               for i in range(n_joints)]
    series.append(viser.uplot.Series(
        label="gain change", stroke=_MARKER, width=0, spanGaps=False, scale=_MARKER_SCALE,
        points=viser.uplot.Series_Points(show=True, size=9, fill=_MARKER, stroke=_MARKER),
    ))
    return tuple(series)


def angle_scales() -> dict[str, viser.uplot.Scale]:
    """The angle chart's scales: the markers on a fixed 0..1 scale of their own, so that their
    NaN (no marker) samples never enter the angles' auto range (uPlot takes null, not NaN, as a gap)."""
    return {**_axes(), _MARKER_SCALE: viser.uplot.Scale(auto=False, range=(0.0, 1.0))}


def gain_marker_values(t_s: np.ndarray, event_times_s: Sequence[float], top: float = _MARKER_Y) -> np.ndarray:
    """The marker series: ``top`` (near the top of the marker scale) at the sample nearest each
    gain change inside the window, NaN (no point) elsewhere."""
    values = np.full(len(t_s), np.nan)
    if len(t_s) == 0:
        return values
    for t_event in event_times_s:
        if t_s[0] <= t_event <= t_s[-1]:
            values[int(np.argmin(np.abs(t_s - t_event)))] = top
    return values


def angle_data(history: History, gain_change_times_s: Sequence[float] = ()) -> tuple[np.ndarray, ...]:
    """The data of :func:`angle_series`, in deg."""
    t_s, keep = window(history)
    n = history.q_rad.shape[1]
    if len(keep) == 0:
        zeros = np.zeros(2)
        return (t_s, *([zeros] * (3 * n)), np.full(2, np.nan))
    q_deg = np.rad2deg(history.q_rad[keep])
    goal_deg = np.rad2deg(history.q_goal_rad[keep])
    ref_deg = np.rad2deg(history.q_ref_rad[keep])
    return (t_s, *(q_deg[:, j] for j in range(n)), *(goal_deg[:, j] for j in range(n)),
            *(ref_deg[:, j] for j in range(n)), gain_marker_values(t_s, gain_change_times_s))


def step_series() -> tuple[viser.uplot.Series, ...]:
    """t, the controller's step and the control period (us, left axis), and the control rate
    achieved (Hz, right axis)."""
    return (
        viser.uplot.Series(label="t (s)"),
        viser.uplot.Series(label="step (us)", stroke="#444444", width=1.5),
        viser.uplot.Series(label="period (us)", stroke="#d62728", width=1, dash=GOAL_DASH),
        viser.uplot.Series(label="control rate (Hz)", stroke="#2ca02c", width=1.5, scale="hz"),
    )


def step_axes() -> tuple[dict[str, viser.uplot.Scale], tuple[viser.uplot.Axis, ...]]:
    """The step chart's scales and axes: us on the left, Hz on the right."""
    scales = {**_axes(), "hz": viser.uplot.Scale(auto=True)}
    axes = (viser.uplot.Axis(), viser.uplot.Axis(label="us"),
            viser.uplot.Axis(scale="hz", side=1, label="Hz", grid=viser.uplot.Axis_Grid(show=False)))
    return scales, axes


def step_data(
    history: History, rate_hz: float, rate_samples: tuple[Sequence[float], Sequence[float]] = ((), ())
) -> tuple[np.ndarray, ...]:
    """t, the longest step per sample and the control period, in us, and the control rate
    achieved: ``rate_samples`` (sim times, Hz) interpolated at the chart's times (NaN without)."""
    t_s, keep = window(history)
    step_us = history.step_time_us[keep] if len(keep) else np.zeros(2)
    t_rate, hz = np.asarray(rate_samples[0], dtype=float), np.asarray(rate_samples[1], dtype=float)
    rate = np.interp(t_s, t_rate, hz) if t_rate.size else np.full(len(t_s), np.nan)
    return t_s, step_us, np.full(len(t_s), 1e6 / rate_hz), rate


def _input_label(info: PlantInfo, k: int) -> str:
    """"J2+" for a joint's p+ chamber on the pneumatic arms, "J2" for Baxter's q_des."""
    name = info.input_names[k]
    joint, _, part = name.partition("/")
    j = info.joint_names.index(joint) + 1 if joint in info.joint_names else k + 1
    return f"J{j}{'+' if part.endswith('plus') else '-' if part.endswith('minus') else ''}"


def pressure_series(info: PlantInfo) -> tuple[viser.uplot.Series, ...]:
    """Pneumatic arms: measured (solid) and commanded (dashed) pressure per chamber, kPa (p+ and
    p- of a joint share its color); Baxter: q_des per joint, deg."""
    pneumatic = info.input_kind == InputKind.PRESSURE
    n = info.n_joints
    series = [viser.uplot.Series(label="t (s)")]
    if pneumatic:
        series += [viser.uplot.Series(label=f"{_input_label(info, k)} p", stroke=_color(k % n),
                                      width=2 if k < n else 1) for k in range(info.n_inputs)]
    series += [viser.uplot.Series(label=f"{_input_label(info, k)} cmd", stroke=_color(k % n), width=1,
                                  dash=GOAL_DASH if pneumatic else None) for k in range(info.n_inputs)]
    return tuple(series)


def pressure_data(history: History, info: PlantInfo) -> tuple[np.ndarray, ...]:
    """The data of :func:`pressure_series`: kPa, or deg of q_des on Baxter."""
    t_s, keep = window(history)
    pneumatic = info.input_kind == InputKind.PRESSURE
    n_rows = len(t_s)
    if len(keep) == 0:
        columns = (info.n_inputs * 2 if pneumatic else info.n_inputs)
        return (t_s, *([np.zeros(n_rows)] * columns))
    u = history.u[keep] if pneumatic else np.rad2deg(history.u[keep])
    p = history.pressure_kpa[keep]
    measured = tuple(p[:, k] for k in range(info.n_inputs)) if pneumatic else ()
    return (t_s, *measured, *(u[:, k] for k in range(info.n_inputs)))


def chart(server_gui, data: tuple[np.ndarray, ...], series: tuple[viser.uplot.Series, ...], title: str,
          aspect: float, scales: dict | None = None, axes: tuple | None = None) -> viser.GuiUplotHandle:
    """One live chart with the console's axes (or ``scales`` and ``axes``) and legend."""
    return server_gui.add_uplot(
        data=data, series=series, title=title, scales=scales or _axes(), axes=axes,
        legend=viser.uplot.Legend(show=True), aspect=aspect,
    )
