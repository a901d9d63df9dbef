"""Step metrics: closed-form responses, python-control's step_info, MATLAB's stepinfo example."""

from __future__ import annotations

import json

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.goals import StepSequence
from controllers.metrics import (
    MIN_STEP_RAD,
    LinkMetrics,
    rise_time_s,
    rms_error_deg,
    segment_metrics,
    settling_time_s,
    step_metrics,
)

DT = 1e-3


def first_order(t: np.ndarray, tau: float) -> np.ndarray:
    """Unit step response of 1 / (tau s + 1), zero for t < 0."""
    return np.where(t >= 0.0, 1.0 - np.exp(-np.clip(t, 0.0, None) / tau), 0.0)


def second_order(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), zeta < 1, zero for t < 0."""
    tc = np.clip(t, 0.0, None)
    wd = wn * np.sqrt(1.0 - zeta**2)
    y = 1.0 - np.exp(-zeta * wn * tc) * (np.cos(wd * tc) + zeta / np.sqrt(1.0 - zeta**2) * np.sin(wd * tc))
    return np.where(t >= 0.0, y, 0.0)


def overshoot_closed_form_pct(zeta: float) -> float:
    return 100.0 * np.exp(-zeta * np.pi / np.sqrt(1.0 - zeta**2))


def only(metrics: dict[int, LinkMetrics]) -> LinkMetrics:
    (m,) = metrics.values()
    return m


# --- closed-form responses -------------------------------------------------------------------------


@pytest.mark.parametrize("tau", [0.05, 0.5, 2.0])
def test_first_order_step(tau: float) -> None:
    t = np.arange(0.0, 25.0 * tau, DT * tau)
    y = 0.7 * first_order(t, tau)  # 40 deg
    m = only(step_metrics(t, y, np.full_like(t, 0.7)))
    dt = DT * tau
    assert m.rise_time_90_s == pytest.approx(tau * np.log(10.0), abs=dt)
    assert m.rise_time_95_s == pytest.approx(tau * np.log(20.0), abs=dt)
    assert m.settling_time_5pct_s == pytest.approx(tau * np.log(20.0), abs=dt)
    assert m.overshoot_pct == 0.0
    assert m.goal_error_deg == pytest.approx(0.0, abs=1e-6)
    assert (m.n_segments, m.n_steps) == (1, 1)


@pytest.mark.parametrize("zeta", [0.1, 0.3, 0.6])
def test_second_order_overshoot_and_peak(zeta: float) -> None:
    wn = 4.0
    t = np.arange(0.0, 12.0 / (zeta * wn), DT)
    y = second_order(t, zeta, wn)
    (seg,) = segment_metrics(t, y, np.ones_like(t))[1]
    wd = wn * np.sqrt(1.0 - zeta**2)
    assert seg.overshoot_pct == pytest.approx(overshoot_closed_form_pct(zeta), rel=1e-4, abs=1e-4)
    assert seg.peak_time_s == pytest.approx(np.pi / wd, abs=DT)
    assert seg.peak_rad == pytest.approx(1.0 + overshoot_closed_form_pct(zeta) / 100.0, rel=1e-5)
    # the response passes 90% before the peak and settles after it
    assert 0.0 < seg.rise_time_90_s < seg.rise_time_95_s < seg.peak_time_s < seg.settling_time_5pct_s


def test_delayed_step_counts_from_the_goal_change() -> None:
    tau, delay = 0.4, 0.3
    t = np.arange(0.0, 10.0, DT)
    goal = np.where(t >= 2.0, 0.7, 0.0)
    y = 0.7 * first_order(t - 2.0 - delay, tau)
    m = only(step_metrics(t, y, goal))
    assert m.rise_time_90_s == pytest.approx(delay + tau * np.log(10.0), abs=2 * DT)
    assert m.settling_time_5pct_s == pytest.approx(delay + tau * np.log(20.0), abs=2 * DT)
    # the hold at 0 before the step is a segment (q_goal error 0) but not a step
    assert (m.n_segments, m.n_steps) == (2, 1)


def test_up_then_down_measures_the_down_step_with_its_sign() -> None:
    """0 -> 40 deg at 1 s, -> 10 deg at 11 s: by superposition the down step is the up one scaled by -3/4."""
    zeta, wn = 0.3, 5.0
    seq = StepSequence([1.0, 11.0], np.deg2rad([[40.0], [10.0]]), duration_s=21.0)
    t = np.arange(0.0, 21.0, DT)
    y = np.deg2rad(40.0) * second_order(t - 1.0, zeta, wn) - np.deg2rad(30.0) * second_order(t - 11.0, zeta, wn)
    y = y[:, None]  # (N, 1), as seq.sample(t)
    up, down = segment_metrics(t, y, seq.sample(t), seq.segments())[1]
    assert np.rad2deg([up.y0_rad, up.yf_rad, down.y0_rad, down.yf_rad]) == pytest.approx([0, 40, 40, 10], abs=1e-3)
    assert down.step_rad < 0.0
    assert down.peak_rad < down.yf_rad  # the overshoot of a down step lies below its final value
    for seg in (up, down):
        assert seg.overshoot_pct == pytest.approx(overshoot_closed_form_pct(zeta), rel=1e-3)
    assert down.rise_time_90_s == pytest.approx(up.rise_time_90_s, abs=DT)
    assert down.settling_time_5pct_s == pytest.approx(up.settling_time_5pct_s, abs=DT)
    assert down.peak_time_s == pytest.approx(up.peak_time_s, abs=DT)

    given_ = only(step_metrics(t, y, seq.sample(t), seq.segments()))
    inferred = only(step_metrics(t, y, seq.sample(t)))
    assert (given_.n_segments, given_.n_steps) == (2, 2)
    assert (inferred.n_segments, inferred.n_steps) == (3, 2)  # plus the hold before the first step
    assert given_.rise_time_90_s == pytest.approx(inferred.rise_time_90_s)
    assert given_.overshoot_pct == pytest.approx(overshoot_closed_form_pct(zeta), rel=1e-3)


def test_rise_is_to_the_final_value_and_goal_error_is_the_offset() -> None:
    """Thesis Sec 4.2.2: a response that stops short rises to where it stops; q_goal error is the gap."""
    tau = 0.5
    t = np.arange(0.0, 15.0, DT)
    y = 0.6 * first_order(t, tau)
    m = only(step_metrics(t, y, np.full_like(t, 0.7)))
    assert m.goal_error_deg == pytest.approx(np.rad2deg(0.1), abs=1e-6)
    assert m.rise_time_95_s == pytest.approx(tau * np.log(20.0), abs=DT)


def test_held_joint_is_one_segment_and_no_step() -> None:
    """Joint 2 holds at 10 deg while joint 1 steps; a small coupled wobble is no step."""
    t = np.arange(0.0, 20.0, DT)
    seq = StepSequence([0.0, 10.0], np.deg2rad([[40.0, 10.0], [0.0, 10.0]]), initial_rad=np.deg2rad([0.0, 10.0]))
    q = np.column_stack(
        [
            np.deg2rad(40.0) * first_order(t, 0.3) - np.deg2rad(40.0) * first_order(t - 10.0, 0.3),
            np.deg2rad(10.0 + 0.2 * np.sin(t)),
        ]
    )
    for segments in (None, seq.segments()):
        m = step_metrics(t, q, seq.sample(t), segments, link_numbers=(3, 4))
        assert set(m) == {3, 4}
        assert (m[3].n_segments, m[3].n_steps) == (2, 2)
        assert (m[4].n_segments, m[4].n_steps) == (1, 0)
        assert np.isnan(m[4].rise_time_90_s) and np.isnan(m[4].overshoot_pct)
        assert m[4].goal_error_deg == pytest.approx(abs(0.2 * np.sin(t[-1])), abs=1e-9)
    record = m[4].as_dict()
    assert record["rise_time_90_s"] is None and record["n_steps"] == 0
    json.dumps({k: v.as_dict() for k, v in m.items()}, allow_nan=False)  # strict JSON for metrics.json


def test_tiny_steps_are_left_out_of_the_averages() -> None:
    t = np.arange(0.0, 20.0, DT)
    big, tiny = np.deg2rad(20.0), 0.5 * MIN_STEP_RAD
    goal = np.where(t < 10.0, big, big + tiny)
    y = big * first_order(t, 0.5) + tiny * second_order(t - 10.0, 0.1, 2.0)
    m = only(step_metrics(t, y, goal))
    assert (m.n_segments, m.n_steps) == (2, 1)
    assert m.overshoot_pct == 0.0  # the tiny step's large relative overshoot is not averaged in
    assert m.rise_time_90_s == pytest.approx(0.5 * np.log(10.0), abs=DT)


def test_rms_error_deg() -> None:
    t = np.arange(0.0, 8.0, 0.01)  # two whole periods of 4 s
    goal = np.column_stack([np.deg2rad(20.0) * np.sin(2 * np.pi * t / 4.0), np.full_like(t, 0.3)])
    q = np.column_stack([np.zeros_like(t), np.full_like(t, 0.3 - np.deg2rad(2.0))])
    assert rms_error_deg(q, goal) == pytest.approx([20.0 / np.sqrt(2.0), 2.0])
    assert rms_error_deg(q[:, 1], goal[:, 1]) == pytest.approx([2.0])
    assert only(step_metrics(t, q[:, 1], goal[:, 1])).rms_error_deg == pytest.approx(2.0)


@settings(max_examples=60, deadline=None)
@given(
    zeta=st.floats(0.05, 0.95),
    size_rad=st.floats(0.02, 2.0),
    sign=st.sampled_from([-1.0, 1.0]),
    offset_rad=st.floats(-2.0, 2.0),
    shift_s=st.floats(0.0, 100.0),
)
def test_invariant_to_sign_offset_size_and_time_shift(
    zeta: float, size_rad: float, sign: float, offset_rad: float, shift_s: float
) -> None:
    t = np.arange(0.0, 40.0, 0.01)
    y = second_order(t, zeta, 2.0)
    ref = only(step_metrics(t, y, np.ones_like(t)))
    moved = only(step_metrics(t + shift_s, offset_rad + sign * size_rad * y, np.full_like(t, offset_rad + sign * size_rad)))
    for name in ("rise_time_90_s", "rise_time_95_s", "settling_time_5pct_s"):
        assert getattr(moved, name) == pytest.approx(getattr(ref, name), abs=0.0101)
    assert moved.overshoot_pct == pytest.approx(ref.overshoot_pct, rel=1e-6, abs=1e-6)


# --- python-control and MATLAB ---------------------------------------------------------------------

SYSTEMS = {
    "first order 1/(s+1)": control.tf([1], [1, 1]),
    "underdamped 4/(s^2+1.2s+4)": control.tf([4], [1, 1.2, 4]),
    "third order 6/((s+1)(s^2+s+6))": control.tf([6], np.polymul([1, 1], [1, 1, 6])),
    "undershoot (-s+1)/(s^2+s+1)": control.tf([-1, 1], [1, 1, 1]),
    "negative gain (s-1)/(s^2+s+1)": control.tf([1, -1], [1, 1, 1]),
    "with a zero 2(s+0.5)/(s^2+0.8s+1)": control.tf([2, 1], [1, 0.8, 1]),
}


@pytest.mark.parametrize("name", SYSTEMS)
def test_agrees_with_python_control_step_info(name: str) -> None:
    """Steps from zero, where step_info with RiseTimeLimits=(0, f) measures what we do (DESIGN.md)."""
    sys = SYSTEMS[name]
    t, y = control.step_response(sys, T=np.linspace(0.0, 60.0, 30001))
    dt = t[1] - t[0]
    (seg,) = segment_metrics(t, y, np.full_like(t, sys.dcgain()))[1]

    def info(rise_to: float) -> dict:
        return control.step_info(y, T=t, RiseTimeLimits=(0.0, rise_to), SettlingTimeThreshold=0.05)

    ref = info(0.9)
    assert seg.rise_time_90_s == pytest.approx(ref["RiseTime"], abs=dt / 2)
    assert seg.rise_time_95_s == pytest.approx(info(0.95)["RiseTime"], abs=dt / 2)
    assert seg.settling_time_5pct_s == pytest.approx(ref["SettlingTime"], abs=dt / 2)
    assert seg.overshoot_pct == pytest.approx(ref["Overshoot"], rel=1e-9, abs=1e-9)
    assert abs(seg.peak_rad) == pytest.approx(ref["Peak"], rel=1e-9)
    assert seg.peak_time_s == pytest.approx(ref["PeakTime"], abs=dt / 2)
    assert seg.yf_rad == pytest.approx(ref["SteadyStateValue"], rel=1e-12)


def test_matlab_stepinfo_example() -> None:
    """MATLAB's documented stepinfo example, as python-control's timeresp_test uses it.

    G(s) = (s^2 + 5s + 5) / (s^4 + 1.65s^3 + 5s^2 + 6.5s + 2): RiseTime (10-90%) 3.8456,
    SettlingTime (2%) 27.9762, Overshoot 7.4915 %, Peak 2.6873 at 8.0530 s, final value 2.5.
    MATLAB samples more coarsely than we do here, so times agree to 0.05 s and the peak
    and overshoot to 0.5 % (python-control allows about 0.12 s and 0.5 %).
    """
    sys = control.tf([1, 5, 5], [1, 1.65, 5, 6.5, 2])
    t, y = control.step_response(sys, T=np.linspace(0.0, 200.0, 200001))
    (seg,) = segment_metrics(t, y, np.full_like(t, 2.5))[1]
    assert seg.yf_rad == pytest.approx(2.5, rel=1e-6)
    assert rise_time_s(t, y, 0.9) - rise_time_s(t, y, 0.1) == pytest.approx(3.8456, abs=0.05)
    assert settling_time_s(t, y, 0.02) == pytest.approx(27.9762, abs=0.05)
    assert seg.overshoot_pct == pytest.approx(7.4915, rel=5e-3)
    assert seg.peak_rad == pytest.approx(2.6873, rel=5e-3)
    assert seg.peak_time_s == pytest.approx(8.0530, abs=0.05)


# --- helpers and validation ------------------------------------------------------------------------


def test_helpers_on_a_flat_segment_give_nan() -> None:
    t = np.arange(5.0)
    assert np.isnan(rise_time_s(t, np.ones(5), 0.9))
    assert np.isnan(settling_time_s(t, np.ones(5), 0.05))
    (seg,) = segment_metrics(t, np.ones(5), np.ones(5))[1]
    assert np.isnan(seg.overshoot_pct) and seg.goal_error_rad == 0.0


def test_helpers_measure_from_the_given_step_time() -> None:
    t = np.arange(10.0, 20.0, 0.5)
    y = np.clip(t - 12.0, 0.0, 4.0)
    assert rise_time_s(t, y, 0.5) == 4.0
    assert rise_time_s(t, y, 0.5, t_step_s=9.0) == 5.0
    assert settling_time_s(t, y, 0.05, t_step_s=9.0) == 7.0


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: step_metrics([0, 1, 1], np.zeros(3), np.zeros(3)), "t_s must be strictly increasing"),
        (lambda: step_metrics([0, np.nan, 2], np.zeros(3), np.zeros(3)), "t_s must be finite"),
        (lambda: step_metrics(np.zeros((2, 2)), np.zeros(2), np.zeros(2)), "t_s must be a non-empty 1-D"),
        (lambda: step_metrics([0, 1, 2], np.zeros(4), np.zeros(4)), r"q_rad must have shape \(3,\)"),
        (lambda: step_metrics([0, 1, 2], np.zeros((3, 2)), np.zeros(3)), r"q_goal_rad must have shape \(3, 2\)"),
        (lambda: step_metrics([0, 1, 2], [0, np.inf, 0], np.zeros(3)), "q_rad must be finite"),
        (lambda: step_metrics([0, 1, 2], np.zeros(3), np.zeros(3), link_numbers=(1, 2)), "link_numbers"),
        (lambda: step_metrics([0, 1, 2], np.zeros(3), np.zeros(3), min_step_rad=0.0), "min_step_rad"),
        (lambda: step_metrics([0, 1, 2], np.zeros(3), np.zeros(3), [(0, 1)]), r"segments\[0\] must be"),
        (lambda: step_metrics([0, 1, 2], np.zeros(3), np.zeros(3), [(1, 1, [0])]), r"segments\[0\]: need"),
        (lambda: step_metrics([0, 1, 2], np.zeros(3), np.zeros(3), [(0, 2, [0]), (1, 3, [1])]), r"segments\[1\] starts"),
        (lambda: step_metrics([0, 1, 2], np.zeros(3), np.zeros(3), [(0, 2, [0, 1])]), r"segments\[0\]: q_goal_rad"),
        (lambda: rise_time_s([0, 1], [0, 1], 0.0), "fraction"),
        (lambda: settling_time_s([0, 1], [0, 1], -0.1), "band"),
        (lambda: rise_time_s([0, 1], [0, 1, 2], 0.9), r"y must have shape \(2,\)"),
    ],
)
def test_bad_inputs_are_refused_by_name(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_the_metric_names_are_the_link_metrics_fields_and_every_table_heads_them() -> None:
    """One list: the metrics type's fields are metrics.json's keys, and every table's columns come
    from it (a metric added to LinkMetrics needs only its label)."""
    from console.experiments.runner import _COLUMNS
    from console.recording import _LINK_METRICS
    from console.tuning.space import LINK_METRICS
    from controllers.metrics import LINK_METRIC_NAMES, LinkMetrics, metric_heading

    assert LINK_METRIC_NAMES == ("rms_error_deg", "goal_error_deg", "rise_time_90_s", "rise_time_95_s",
                                 "settling_time_5pct_s", "overshoot_pct")  # metrics.json's (a contract)
    assert set(LINK_METRIC_NAMES) < set(LinkMetrics.__dataclass_fields__)
    assert LINK_METRICS == LINK_METRIC_NAMES
    assert [n for n, _h in _COLUMNS] == [n for n, _h in _LINK_METRICS] == list(LINK_METRIC_NAMES)
    assert metric_heading("overshoot_pct") == "overshoot (%)" and metric_heading("rms_error_deg", "[]") == "RMS error [deg]"
