"""Step-response metrics per link, as the thesis reports them (Tables 3.2, 4.2, 4.3).

Definitions (docs/architecture.md, "Metrics, defined once"). A step segment of a link runs
from one change of that link's goal to the next. With y0 the angle at the step,
yf the final value (the last sample before the next step) and the step
``yf - y0``:

- RMS error: ``sqrt(mean((q_goal - q)^2))`` over the whole run, per sample.
- q_goal error: ``|q_goal - yf|``. The thesis reports it instead of a
  steady-state error because some responses never settle (Sec 4.2.2).
- 90% / 95% rise time: from the step until the response first covers 90% / 95%
  of ``yf - y0``; rise is to the final value, not to q_goal (Sec 4.2.2), so a
  step always rises by its last sample.
- +-5% settling time: from the step until the response stays strictly within
  ``5% |yf - y0|`` of yf (a sample at exactly 5% is outside, as in
  python-control's ``step_info``).
- overshoot: the largest excursion past yf in the step's direction, in % of
  ``|yf - y0|`` (0 when the response never passes yf).

Times are sample times (no interpolation), so they resolve one sample period.
For steps from zero these equal python-control's ``step_info`` with
``RiseTimeLimits=(0.0, 0.9)`` and ``SettlingTimeThreshold=0.05`` (tested).

Per link the thesis averages over its step tests ("an average over four step
tests", Table 3.2): :func:`step_metrics` takes the mean of q_goal error over all
of the link's segments, and of rise, settling and overshoot over its steps,
i.e. segments with ``|yf - y0| >= min_step_rad`` (default 0.5 deg): on a
smaller move (a held goal while another joint steps, an arm already at its
goal) these ratios measure noise, so such segments are left out and counted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "LINK_METRIC_NAMES",
    "MIN_STEP_RAD",
    "LinkMetrics",
    "metric_heading",
    "SegmentMetrics",
    "rise_time_s",
    "rms_error_deg",
    "segment_metrics",
    "settling_time_s",
    "step_metrics",
]

MIN_STEP_RAD = float(np.deg2rad(0.5))  # smaller moves are not steps (module docstring)


@dataclass(frozen=True)
class SegmentMetrics:
    """The response of one link over one step segment; angles rad, times s from the step.

    ``t_start_s`` and ``t_end_s`` bound the hold (``t_end_s`` inf: to the end
    of the record). Rise, settling, overshoot and peak are NaN when ``yf == y0``.
    """

    t_start_s: float
    t_end_s: float
    q_goal_rad: float
    y0_rad: float
    yf_rad: float
    rise_time_90_s: float
    rise_time_95_s: float
    settling_time_5pct_s: float
    overshoot_pct: float
    peak_rad: float
    peak_time_s: float

    @property
    def step_rad(self) -> float:
        """``yf - y0``."""
        return self.yf_rad - self.y0_rad

    @property
    def goal_error_rad(self) -> float:
        """``|q_goal - yf|``."""
        return abs(self.q_goal_rad - self.yf_rad)


@dataclass(frozen=True)
class LinkMetrics:
    """One link's metrics, averaged over its segments as in Tables 3.2, 4.2 and 4.3.

    The six metric fields are the metrics.json keys (docs/architecture.md, "Contracts").
    ``n_segments`` counts the segments (q_goal error averages over them),
    ``n_steps`` the steps among them (rise, settling and overshoot average
    over those; NaN when there are none).
    """

    rms_error_deg: float
    goal_error_deg: float
    rise_time_90_s: float
    rise_time_95_s: float
    settling_time_5pct_s: float
    overshoot_pct: float
    n_segments: int
    n_steps: int

    def as_dict(self) -> dict[str, float | int | None]:
        """The fields as plain Python numbers, NaN as None (strict JSON has no NaN)."""
        return {k: None if isinstance(v, float) and np.isnan(v) else v for k, v in asdict(self).items()}


LINK_METRIC_NAMES: tuple[str, ...] = tuple(f.name for f in fields(LinkMetrics) if not f.name.startswith("n_"))
"""The per-link metrics, in table order: :class:`LinkMetrics`' metric fields, the metrics.json keys."""
_LABELS = {"rms_error_deg": "RMS error", "goal_error_deg": "q_goal error", "rise_time_90_s": "rise 90%",
           "rise_time_95_s": "rise 95%", "settling_time_5pct_s": "settling 5%", "overshoot_pct": "overshoot"}
_UNITS = {"deg": "deg", "s": "s", "pct": "%"}


def metric_heading(name: str, brackets: str = "()") -> str:
    """A per-link metric's column heading, its unit in ``brackets``: ``"RMS error (deg)"``."""
    return f"{_LABELS[name]} {brackets[0]}{_UNITS[name.rsplit('_', 1)[1]]}{brackets[1]}"


def rms_error_deg(q_rad: ArrayLike, q_goal_rad: ArrayLike) -> np.ndarray:
    """RMS tracking error per joint, deg: ``sqrt(mean((q_goal - q)^2))`` over the samples.

    Parameters
    ----------
    q_rad, q_goal_rad : array, shape (N,) or (N, n)
        Measured and goal angles, rad; (N,) is one joint.

    Returns
    -------
    np.ndarray, shape (n,)
    """
    q = _signal("q_rad", q_rad)
    goal = _signal("q_goal_rad", q_goal_rad, np.shape(q_rad))
    return np.rad2deg(np.sqrt(np.mean((goal - q) ** 2, axis=0)))


def rise_time_s(t_s: ArrayLike, y: ArrayLike, fraction: float, *, t_step_s: float | None = None) -> float:
    """Time from the step until ``y`` first covers ``fraction`` of ``y[-1] - y[0]``.

    Parameters
    ----------
    t_s : array, shape (N,)
        Strictly increasing sample times of one segment, s.
    y : array, shape (N,)
        The response over the segment (y0 = y[0], yf = y[-1]).
    fraction : float
        In (0, 1]; 0.9 for the thesis's 90% rise time.
    t_step_s : float, optional
        Time of the step (default ``t_s[0]``).

    Returns
    -------
    float
        Seconds; NaN if ``yf == y0``.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    t, d = _segment(t_s, y)
    step = d[-1]
    if step == 0.0:
        return float("nan")
    first = np.argmax(np.sign(step) * (d - fraction * step) >= 0.0)  # the last sample always qualifies
    return float(t[first] - (t[0] if t_step_s is None else t_step_s))


def settling_time_s(t_s: ArrayLike, y: ArrayLike, band: float, *, t_step_s: float | None = None) -> float:
    """Time from the step after which ``|y - yf| < band |yf - y0|`` for good.

    Parameters are as for :func:`rise_time_s`; ``band`` > 0 is the relative
    half-width (0.05 for the thesis's +-5% settling time). NaN if ``yf == y0``.
    """
    if not band > 0.0:
        raise ValueError(f"band must be > 0, got {band}")
    t, d = _segment(t_s, y)
    step = d[-1]
    if step == 0.0:
        return float("nan")
    outside = np.flatnonzero(np.abs(d - step) >= band * abs(step))  # never the last sample
    settled = outside[-1] + 1 if outside.size else 0
    return float(t[settled] - (t[0] if t_step_s is None else t_step_s))


def segment_metrics(
    t_s: ArrayLike,
    q_rad: ArrayLike,
    q_goal_rad: ArrayLike,
    segments: Sequence[tuple[float, float, ArrayLike]] | None = None,
    *,
    link_numbers: Sequence[int] | None = None,
) -> dict[int, list[SegmentMetrics]]:
    """The metrics of every step segment of every link.

    Parameters
    ----------
    t_s : array, shape (N,)
        Strictly increasing sample times, s.
    q_rad, q_goal_rad : array, shape (N, n) or (N,)
        Measured and goal angles, rad.
    segments : sequence of (t_start_s, t_end_s, q_goal_rad (n,)), optional
        The holds of the goal, as :meth:`controllers.goals.StepSequence.segments`
        gives them; a segment takes the samples with ``t_start_s <= t < t_end_s``
        and its time counts from ``t_start_s``. For each link, consecutive
        segments in which its goal stays the same join into one. Default: one
        segment from the first sample and one from every sample at which the
        link's ``q_goal_rad`` changes.
    link_numbers : sequence of int, optional
        The key of each column (default 1..n, the thesis's link numbers).

    Returns
    -------
    dict mapping link number to its segments in time order (segments
    without samples are left out).
    """
    t = _times(t_s)
    q = _signal("q_rad", q_rad, (t.size,) + np.shape(q_rad)[1:])
    goal = _signal("q_goal_rad", q_goal_rad, np.shape(q_rad))
    links = _link_numbers(link_numbers, q.shape[1])
    holds = _inferred_holds(t, goal) if segments is None else _given_holds(segments, q.shape[1])
    result = {}
    for j, link in enumerate(links):
        result[link] = []
        for t_start, t_end, goal_j in holds[j]:
            a, b = np.searchsorted(t, [t_start, t_end], side="left")
            if b > a:
                result[link].append(_one_segment(t[a:b], q[a:b, j], t_start, t_end, goal_j))
    return result


def step_metrics(
    t_s: ArrayLike,
    q_rad: ArrayLike,
    q_goal_rad: ArrayLike,
    segments: Sequence[tuple[float, float, ArrayLike]] | None = None,
    *,
    link_numbers: Sequence[int] | None = None,
    min_step_rad: float = MIN_STEP_RAD,
) -> dict[int, LinkMetrics]:
    """Per-link step metrics of a run, averaged over segments (Tables 3.2, 4.2, 4.3).

    Parameters are as for :func:`segment_metrics`; ``min_step_rad`` (> 0) is
    the smallest ``|yf - y0|`` that counts as a step (module docstring).

    Returns
    -------
    dict mapping link number to :class:`LinkMetrics`.
    """
    if not (np.isfinite(min_step_rad) and min_step_rad > 0.0):
        raise ValueError(f"min_step_rad must be finite and > 0, got {min_step_rad}")
    per_link = segment_metrics(t_s, q_rad, q_goal_rad, segments, link_numbers=link_numbers)
    rms_deg = rms_error_deg(q_rad, q_goal_rad)
    result = {}
    for (link, segs), rms in zip(per_link.items(), rms_deg):
        steps = [s for s in segs if abs(s.step_rad) >= min_step_rad]
        result[link] = LinkMetrics(
            rms_error_deg=float(rms),
            goal_error_deg=float(np.rad2deg(_mean([s.goal_error_rad for s in segs]))),
            rise_time_90_s=_mean([s.rise_time_90_s for s in steps]),
            rise_time_95_s=_mean([s.rise_time_95_s for s in steps]),
            settling_time_5pct_s=_mean([s.settling_time_5pct_s for s in steps]),
            overshoot_pct=_mean([s.overshoot_pct for s in steps]),
            n_segments=len(segs),
            n_steps=len(steps),
        )
    return result


# --- helpers -----------------------------------------------------------------

_Hold = tuple[float, float, float]  # t_start_s, t_end_s, goal of one link (rad)


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def _one_segment(t: np.ndarray, y: np.ndarray, t_start: float, t_end: float, goal: float) -> SegmentMetrics:
    y0, yf = float(y[0]), float(y[-1])
    step = yf - y0
    nan = float("nan")
    if step == 0.0:
        rise_90 = rise_95 = settle = overshoot = peak = peak_time = nan
    else:
        rise_90 = rise_time_s(t, y, 0.9, t_step_s=t_start)
        rise_95 = rise_time_s(t, y, 0.95, t_step_s=t_start)
        settle = settling_time_s(t, y, 0.05, t_step_s=t_start)
        k = int(np.argmax(np.sign(step) * y))
        peak, peak_time = float(y[k]), float(t[k] - t_start)
        overshoot = 100.0 * max(0.0, float(np.sign(step)) * (peak - yf)) / abs(step)
    return SegmentMetrics(
        float(t_start), float(t_end), float(goal), y0, yf, rise_90, rise_95, settle, overshoot, peak, peak_time
    )


def _inferred_holds(t: np.ndarray, goal: np.ndarray) -> list[list[_Hold]]:
    """Per link: a hold from the first sample and from every change of its goal."""
    holds = []
    for g in goal.T:
        starts = np.concatenate([[0], np.flatnonzero(g[1:] != g[:-1]) + 1])
        ends = np.append(t[starts[1:]], np.inf)
        holds.append([(float(t[a]), float(e), float(g[a])) for a, e in zip(starts, ends)])
    return holds


def _given_holds(segments: Sequence[tuple[float, float, ArrayLike]], n: int) -> list[list[_Hold]]:
    """Per link: the given segments, with consecutive ones at the same goal joined."""
    holds: list[list[_Hold]] = [[] for _ in range(n)]
    previous_end = -np.inf
    for i, segment in enumerate(segments):
        if len(segment) != 3:
            raise ValueError(f"segments[{i}] must be (t_start_s, t_end_s, q_goal_rad), got {segment!r}")
        t_start, t_end = float(segment[0]), float(segment[1])
        goal = np.asarray(segment[2], dtype=float).reshape(-1)
        if not np.isfinite(t_start) or np.isnan(t_end) or not t_end > t_start:
            raise ValueError(f"segments[{i}]: need a finite t_start_s < t_end_s, got ({t_start}, {t_end})")
        if t_start < previous_end:
            raise ValueError(f"segments[{i}] starts at {t_start}, before segments[{i - 1}] ends at {previous_end}")
        if goal.shape != (n,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"segments[{i}]: q_goal_rad must be {n} finite values, got {segment[2]!r}")
        previous_end = t_end
        for j, link_holds in enumerate(holds):
            if link_holds and link_holds[-1][2] == goal[j] and link_holds[-1][1] == t_start:
                link_holds[-1] = (link_holds[-1][0], t_end, goal[j])
            else:
                link_holds.append((t_start, t_end, float(goal[j])))
    return holds


def _times(t_s: ArrayLike) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_s must be a non-empty 1-D array, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("t_s must be strictly increasing")
    return t


def _signal(name: str, value: ArrayLike, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``value`` as (N, n) floats; (N,) becomes one column; ``shape`` is the shape it must have."""
    array = np.asarray(value, dtype=float)
    if shape is not None and array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if array.ndim not in (1, 2) or array.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N,) or (N, n) with N > 0, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array.reshape(array.shape[0], -1)


def _segment(t_s: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Times and ``y - y[0]`` of one segment, checked."""
    t = _times(t_s)
    y = _signal("y", y, t.shape)[:, 0]
    return t, y - y[0]


def _link_numbers(link_numbers: Sequence[int] | None, n: int) -> tuple[int, ...]:
    if link_numbers is None:
        return tuple(range(1, n + 1))
    links = tuple(int(k) for k in link_numbers)
    if len(links) != n or len(set(links)) != n:
        raise ValueError(f"link_numbers must be {n} distinct integers, one per column, got {link_numbers}")
    return links
