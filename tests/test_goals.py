"""Goal scripts: step sequences, sines, and the operator's text format."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.goals import MIN_CYCLE_S, GoalScriptError, SineTrajectory, StepSequence, parse_goal_script

KL = ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")
D20, D40 = np.deg2rad(20.0), np.deg2rad(40.0)


# --- StepSequence ------------------------------------------------------------------------------------


def test_step_sequence_is_piecewise_constant_and_right_continuous() -> None:
    seq = StepSequence([1.0, 3.0], [[1.0, 2.0], [3.0, 4.0]], initial_rad=[-1.0, -2.0])
    t = np.array([0.0, 0.999, 1.0, 2.5, 3.0, 100.0])
    expected = [[-1, -2], [-1, -2], [1, 2], [1, 2], [3, 4], [3, 4]]
    np.testing.assert_array_equal(seq.sample(t), expected)
    np.testing.assert_array_equal(np.array([seq(ti) for ti in t]), expected)
    assert seq(2.0).shape == (2,) and seq.sample([]).shape == (0, 2)
    assert seq.n_joints == 2
    assert seq.duration_s == 5.0  # the last interval once more


def test_step_sequence_segments() -> None:
    seq = StepSequence([0.0, 2.0, 5.0], [[0.0], [1.0], [0.5]], duration_s=9.0)
    segments = seq.segments()
    assert [(s.t_start_s, s.t_end_s) for s in segments] == [(0.0, 2.0), (2.0, 5.0), (5.0, 9.0)]
    assert [s.q_goal_rad.tolist() for s in segments] == [[0.0], [1.0], [0.5]]
    for t_start, _, q_goal in segments:
        np.testing.assert_array_equal(seq(t_start), q_goal)


def test_alternating_steps_toggle_between_offset_and_offset_plus_amplitude() -> None:
    seq = StepSequence.alternating(4, joints=(1, 2), amplitude_rad=D40, hold_s=5.0, n_steps=4, start_s=1.0, offset_rad=0.1)
    np.testing.assert_allclose(seq.times_s, [1.0, 6.0, 11.0, 16.0])
    up = [0.1, 0.1 + D40, 0.1 + D40, 0.1]
    rest = [0.1] * 4
    np.testing.assert_allclose(seq.targets_rad, [up, rest, up, rest])
    np.testing.assert_allclose(seq.initial_rad, rest)
    assert seq.duration_s == 21.0
    per_joint = StepSequence.alternating(2, joints=[0, 1], amplitude_rad=[1.0, -2.0], hold_s=1.0, n_steps=1)
    np.testing.assert_array_equal(per_joint.targets_rad, [[1.0, -2.0]])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"times_s": [], "targets_rad": np.zeros((0, 1))}, "times_s must be a non-empty"),
        ({"times_s": [1.0, 0.5], "targets_rad": [[0.0], [1.0]]}, "times_s must be strictly increasing"),
        ({"times_s": [-1.0, 0.5], "targets_rad": [[0.0], [1.0]]}, "times_s must be >= 0"),
        ({"times_s": [0.0, np.inf], "targets_rad": [[0.0], [1.0]]}, "times_s must be finite"),
        ({"times_s": [0.0, 1.0], "targets_rad": [0.0, 1.0]}, r"targets_rad must have shape \(len\(times_s\)"),
        ({"times_s": [0.0, 1.0], "targets_rad": [[0.0], [np.nan]]}, "targets_rad must be finite"),
        ({"times_s": [0.0, 1.0], "targets_rad": [[0.0], [1.0]], "initial_rad": [0, 0]}, r"initial_rad must have shape \(1,\)"),
        ({"times_s": [0.0], "targets_rad": [[1.0]]}, "duration_s is needed for a single step"),
        ({"times_s": [0.0, 2.0], "targets_rad": [[0.0], [1.0]], "duration_s": 1.0}, "duration_s must be"),
    ],
)
def test_step_sequence_refuses_bad_fields_by_name(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        StepSequence(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"joints": (4,)}, "0-based indices below n_joints=4"),
        ({"joints": (1, 1)}, "joints must be distinct"),
        ({"joints": ()}, "joints must be distinct"),
        ({"hold_s": 0.0}, "hold_s"),
        ({"n_steps": 0}, "n_steps"),
        ({"n_steps": 2.5}, "n_steps"),
        ({"start_s": -1.0}, "start_s"),
        ({"amplitude_rad": [1.0, 2.0, 3.0]}, r"amplitude_rad must be a scalar or have shape \(1,\)"),
        ({"offset_rad": [0.0, 0.0]}, r"offset_rad must be a scalar or have shape \(4,\)"),
    ],
)
def test_alternating_refuses_bad_fields_by_name(kwargs: dict, match: str) -> None:
    args = {"n_joints": 4, "joints": (2,), "amplitude_rad": D40, "hold_s": 5.0, "n_steps": 2} | kwargs
    with pytest.raises(ValueError, match=match):
        StepSequence.alternating(**args)


def test_sampling_refuses_non_finite_or_2d_times() -> None:
    seq = StepSequence([0.0, 1.0], [[0.0], [1.0]])
    with pytest.raises(ValueError, match="t_s must be finite"):
        seq(np.nan)
    with pytest.raises(ValueError, match="t_s must be 1-D"):
        seq.sample(np.zeros((2, 2)))


# --- SineTrajectory ----------------------------------------------------------------------------------


def test_sine_values_at_quarter_periods() -> None:
    sine = SineTrajectory(amplitude_rad=[D20, 2 * D20], period_s=8.0, offset_rad=[0.0, 0.1, 0.2, 0.3], joints=(1, 3), n_joints=4)
    q = sine.sample([0.0, 2.0, 4.0, 6.0])
    np.testing.assert_allclose(q[:, 1], 0.1 + D20 * np.array([0, 1, 0, -1]), atol=1e-15)
    np.testing.assert_allclose(q[:, 3], 0.3 + 2 * D20 * np.array([0, 1, 0, -1]), atol=1e-15)
    np.testing.assert_array_equal(q[:, [0, 2]], [[0.0, 0.2]] * 4)  # unlisted joints sit at their offset
    np.testing.assert_array_equal(sine(2.0), q[1])
    assert sine.duration_s == 8.0  # one period unless told
    shifted = SineTrajectory(D20, 8.0, 0.0, (0,), 1, phase_rad=np.pi / 2, duration_s=40.0)
    assert shifted(0.0)[0] == pytest.approx(D20)
    assert shifted.duration_s == 40.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"period_s": 0.0}, "period_s must be finite and > 0"),
        ({"period_s": np.nan}, "period_s must be finite and > 0"),
        ({"amplitude_rad": np.inf}, "amplitude_rad must be finite"),
        ({"amplitude_rad": [1.0, 2.0]}, r"amplitude_rad must be a scalar or have shape \(1,\)"),
        ({"offset_rad": [0.0, 0.0]}, r"offset_rad must be a scalar or have shape \(4,\)"),
        ({"phase_rad": [0.0, 0.0]}, r"phase_rad must be a scalar or have shape \(1,\)"),
        ({"joints": (-1,)}, "0-based indices"),
        ({"n_joints": 0}, "n_joints must be a positive integer"),
        ({"duration_s": -1.0}, "duration_s must be finite and > 0"),
    ],
)
def test_sine_refuses_bad_fields_by_name(kwargs: dict, match: str) -> None:
    args = {"amplitude_rad": D20, "period_s": 8.0, "offset_rad": 0.0, "joints": (2,), "n_joints": 4} | kwargs
    with pytest.raises(ValueError, match=match):
        SineTrajectory(**args)


# --- text format -------------------------------------------------------------------------------------

EXAMPLE = """
# King Louie: step the elbow, then the wrist
initial q=0,0,0,0 deg        # optional
step t=0s q=0,20,0,0 deg
step t=5s kl_elbow=40deg     # by name; the others keep their goal
step t=10 q3=-40deg 4=0.2rad # by link number
end t=15s
"""


def test_parse_the_documented_step_example() -> None:
    seq = parse_goal_script(EXAMPLE, KL)
    assert isinstance(seq, StepSequence)
    np.testing.assert_array_equal(seq.times_s, [0.0, 5.0, 10.0])
    np.testing.assert_allclose(seq.targets_rad, [[0, D20, 0, 0], [0, D20, D40, 0], [0, D20, -D40, 0.2]])
    np.testing.assert_array_equal(seq.initial_rad, np.zeros(4))
    assert seq.duration_s == 15.0


def test_parse_the_documented_sine_example() -> None:
    sine = parse_goal_script("sine joints=2,3 amplitude=20deg period=8s offset=0 phase=0deg\nend t=40s", KL)
    assert isinstance(sine, SineTrajectory)
    assert sine.joints == (1, 2) and sine.period_s == 8.0 and sine.duration_s == 40.0
    np.testing.assert_allclose(sine(2.0), [0.0, D20, D20, 0.0])


@pytest.mark.parametrize(
    "line",
    [
        "step t=1 q=0,20,0,0deg",  # unit on the list
        "step t=1 q=0,20,0,0 deg",  # bare unit word
        "step t=1 deg q=0,20,0,0",  # anywhere on the line
        "step t=1s q=0,0.3490658503988659,0,0rad",
        "step t=1 q=0,20deg,0,0",  # a zero needs no unit
        "STEP T=1S Q = 0, 20, 0, 0 DEG",  # case and spaces
        "step t=1.0 kl_shoulder_flexion=20deg",
        "step t=1e0 q2=20deg",
        "step t=+1 2=2e1deg",
        "step\tt=1\tq2=0.3490658503988659rad   # comment",
    ],
)
def test_equivalent_ways_to_write_a_step(line: str) -> None:
    seq = parse_goal_script(line + "\nend t=2", KL)
    np.testing.assert_allclose(seq.targets_rad, [[0.0, D20, 0.0, 0.0]], rtol=1e-15)
    assert seq.times_s.tolist() == [1.0]


def test_per_element_units_and_default_run_length() -> None:
    seq = parse_goal_script("step t=0 q=10deg,0.5rad,1,2deg\nstep t=4 q1=0", KL)
    np.testing.assert_allclose(seq.targets_rad[0], [np.deg2rad(10), 0.5, np.deg2rad(1), np.deg2rad(2)])
    np.testing.assert_allclose(seq.targets_rad[1], [0.0, 0.5, np.deg2rad(1), np.deg2rad(2)])
    assert seq.duration_s == 8.0


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        ("stpe t=0 q=0,0,0,0", 1, "unknown command 'stpe'"),
        ("step t=0 q=0,0,0,0\nstep t=1 q=1,1,1,1", 2, "an angle needs a unit"),
        ("step t=0 q=0,0,0 deg", 1, "q needs 4 value"),
        ("step q=0,0,0,0", 1, "a step needs a time"),
        ("step t=1deg q=0,0,0,0", 1, "t is a time in seconds"),
        ("step t=-1 q=0,0,0,0", 1, "t must be >= 0"),
        ("step t=0 q=0,0,0,0\n\n# c\nstep t=0 q=0,0,0,0", 4, "step times must increase"),
        ("step t=0 kl_knee=10deg", 1, "unknown joint 'kl_knee'"),
        ("step t=0 q5=10deg", 1, "unknown joint 'q5'"),
        ("step t=0 q=0,0,0,0 kl_elbow=1deg", 1, "either q=... or joint=value"),
        ("step t=0 q3=1deg kl_elbow=1deg", 1, "joint kl_elbow is given twice"),
        ("step t=0 q2=1deg q2=2deg", 1, "'q2' is given twice"),
        ("step t=0 q2=20 deg rad", 1, "two units"),
        ("step t=0 q2=20s", 1, "q2 is an angle"),
        ("step t=0 q2=abc", 1, "not a number"),
        ("step t=0 q2=1e999deg", 1, "not a finite number"),
        ("step t=0 q2", 1, "expected key=value"),
        ("step t=0", 1, "give the goal"),
        ("step t=0 q2=1deg\nend t=5 x=1", 2, "'end' takes exactly one field"),
        ("step t=3 q2=1deg\nend t=2", 2, "comes before the last step"),
        ("step t=0 q2=1deg\nend t=5\nstep t=6 q2=0", 3, "nothing may follow the end line"),
        ("step t=0 q2=1deg\ninitial q=0,0,0,0", 2, "'initial' must come before"),
        ("sine joints=2 amplitude=1deg period=1\nstep t=0 q2=1deg", 2, "either steps or one sine"),
        ("sine joints=2 amplitude=1deg period=0", 1, "period must be > 0"),
        ("sine joints=2 amplitude=1deg", 1, "a sine needs period"),
        ("sine joints=2,2 amplitude=1deg period=1", 1, "distinct"),
        ("sine joints=2 amplitude=1deg period=1 speed=3", 1, "unknown sine field"),
        ("sine joints=2,3 amplitude=1,2,3deg period=1", 1, "amplitude needs 1 or 2 value"),
        ("sine joints=2 amplitude=1deg period=1 offset=1,2deg", 1, "offset needs 1 or 4 value"),
        ("# nothing\n", None, "no step or sine line"),
        ("step t=0 q2=1deg", None, "single step needs an 'end"),
        ("step t=0 q2=1deg\nstep t=1e308 q2=0", None, "duration_s must be finite"),
    ],
)
def test_malformed_scripts_name_the_line_and_the_problem(text: str, line: int | None, match: str) -> None:
    with pytest.raises(GoalScriptError, match=match) as caught:
        parse_goal_script(text, KL)
    assert caught.value.line == line
    if line is not None:
        assert str(caught.value).startswith(f"line {line}: ")


def test_joint_names_must_be_usable() -> None:
    with pytest.raises(ValueError, match="joint_names"):
        parse_goal_script("step t=0 q=0\nend t=1", ("a", "A"))


finite_rad = st.floats(-4.0, 4.0, allow_subnormal=False)


@st.composite
def step_sequences(draw: st.DrawFn) -> StepSequence:
    n = draw(st.integers(1, 5))
    gaps = draw(st.lists(st.floats(1e-3, 50.0), min_size=1, max_size=6))
    times = np.cumsum(gaps) - gaps[0] + draw(st.floats(0.0, 10.0))
    targets = draw(st.lists(st.lists(finite_rad, min_size=n, max_size=n), min_size=len(times), max_size=len(times)))
    initial = draw(st.lists(finite_rad, min_size=n, max_size=n))
    duration = max(times[-1] + draw(st.floats(0.0, 20.0)), MIN_CYCLE_S)  # the text format's shortest script
    return StepSequence(times, targets, initial, duration)


@settings(max_examples=100, deadline=None)
@given(seq=step_sequences())
def test_step_sequences_round_trip_through_text(seq: StepSequence) -> None:
    names = tuple(f"j{i}" for i in range(seq.n_joints))
    exact = parse_goal_script(seq.to_text("rad"), names)
    for field in ("times_s", "targets_rad", "initial_rad"):
        np.testing.assert_array_equal(getattr(exact, field), getattr(seq, field))
    assert exact.duration_s == seq.duration_s
    in_deg = parse_goal_script(seq.to_text(), names)
    np.testing.assert_array_equal(in_deg.times_s, seq.times_s)
    np.testing.assert_allclose(in_deg.targets_rad, seq.targets_rad, rtol=1e-11, atol=1e-13)


def test_sine_round_trips_through_text() -> None:
    sine = SineTrajectory([0.1, 0.2], 7.5, [0.0, 0.3, -0.2], (2, 0), 3, phase_rad=[0.5, -1.0], duration_s=30.0)
    back = parse_goal_script(sine.to_text("rad"), ("a", "b", "c"))
    assert back.joints == sine.joints and back.period_s == sine.period_s and back.duration_s == sine.duration_s
    for field in ("amplitude_rad", "offset_rad", "phase_rad"):
        np.testing.assert_array_equal(getattr(back, field), getattr(sine, field))


KEYS = ["t", "q", "q2", "q9", "4", "kl_elbow", "joints", "amplitude", "period", "offset", "phase", "x"]
VALUES = st.one_of(st.sampled_from(["0", "1", "-3", "2.5", ".5", "5.", "1e308", "1e999", "nan", ""]), st.floats().map(repr))
FIELDS = st.builds(
    lambda key, values, unit: f"{key}={','.join(values)}{unit}",
    st.sampled_from(KEYS),
    st.lists(VALUES, min_size=1, max_size=5),
    st.sampled_from(["", "deg", "rad", "s", " deg", " rad"]),
)
LINES = st.builds(
    lambda command, fields: " ".join([command, *fields]),
    st.sampled_from(["step", "sine", "end", "initial", "stp", "#"]),
    st.lists(FIELDS, max_size=5),
)


@settings(max_examples=500, deadline=None)
@given(text=st.one_of(st.text(), st.lists(LINES, max_size=6).map("\n".join)))
def test_arbitrary_text_raises_only_goal_script_errors(text: str) -> None:
    try:
        script = parse_goal_script(text, KL)
    except GoalScriptError:
        return
    q = script.sample(np.linspace(0.0, script.duration_s, 5))
    assert q.shape == (5, 4) and np.all(np.isfinite(q))
