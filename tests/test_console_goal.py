"""Goals as the live console runs them (console.goal): building, limits, repeat, hold and stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from console.goal import LiveGoal, build_sine, build_steps, check_goal_limits, parse_goal_text, resolve_joints
from controllers.goals import GoalScriptError, StepSequence
from plant.simulator import SimulatedPlant


@pytest.fixture(scope="module")
def kl_info():
    return SimulatedPlant.create("king-louie").info


def test_joints_are_link_numbers_from_one_or_names(kl_info) -> None:
    assert resolve_joints([1, "kl_elbow", "4", "KL_Shoulder_Flexion"], kl_info) == (0, 2, 3, 1)
    for bad, words in (([0], "1..4"), ([5], "1..4"), (["kl_ankle"], "kl_ankle"), ([2, 2], "twice"), ([], "at least")):
        with pytest.raises(ValueError, match=words):
            resolve_joints(bad, kl_info)


def test_repeating_steps_toggle_every_hold_from_the_start_time(kl_info) -> None:
    script = build_steps(kl_info, 20.0, 2.0, (2, 3))
    goal = LiveGoal.start("steps", script, t_start_s=10.0, repeat=True)
    up = np.deg2rad([0.0, 0.0, 20.0, 20.0])
    for t_s, expected in ((10.0, up), (11.9, up), (12.0, np.zeros(4)), (13.9, np.zeros(4)), (14.0, up), (1010.5, up)):
        assert goal.q_goal(t_s) == pytest.approx(expected), t_s
    assert goal.running(1e6)
    assert goal.q_goal(5.0) == pytest.approx(up)  # before the start (a reset raced it): the script's start


def test_a_one_shot_script_holds_its_last_goal(kl_info) -> None:
    script = parse_goal_text("step t=0 kl_elbow=10deg\nstep t=1s kl_elbow=30deg\nend t=2s", kl_info)
    goal = LiveGoal.start("text", script, t_start_s=3.0, repeat=False)
    assert goal.running(4.9) and not goal.running(5.0)
    assert math.degrees(goal.q_goal(3.5)[2]) == pytest.approx(10.0)
    assert math.degrees(goal.q_goal(100.0)[2]) == pytest.approx(30.0)
    assert goal.script_time_s(100.0) == 2.0
    assert goal.text() is not None and "step t=1s" in goal.text()


def test_stop_holds_where_the_goal_was(kl_info) -> None:
    goal = LiveGoal.start("sine", build_sine(kl_info, 30.0, 4.0, (1,)), t_start_s=0.0, repeat=True)
    held = goal.stopped(1.0)  # a quarter period: the top of the swing
    assert held.kind == "hold" and held.script is None and not held.running(1.0)
    assert np.rad2deg(held.q_goal(123.0)) == pytest.approx([0.0, 30.0, 0.0, 0.0])
    assert held.text() is None
    with pytest.raises(ValueError):
        held.hold_rad[0] = 1.0  # immutable: the loop and the API threads share it


def test_goals_outside_the_joint_limits_are_refused(kl_info) -> None:
    with pytest.raises(ValueError, match=r"J3 \(kl_elbow\) to 100.0 deg, outside its range -90.0 .. 90.0"):
        build_steps(kl_info, 100.0, 1.0, (2,))
    with pytest.raises(ValueError, match="kl_wrist"):
        build_sine(kl_info, 50.0, 2.0, (3,), offset_deg=[0, 0, 0, 60])
    with pytest.raises(ValueError, match="kl_shoulder_flexion"):
        parse_goal_text("step t=0 q2=-1rad\nend t=1", kl_info)
    check_goal_limits(StepSequence([0.0], [[0.0, 0.0, math.pi / 2, -math.pi / 2]], duration_s=1.0), kl_info)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"amplitude_deg": float("nan")}, "finite"),
        ({"hold_s": 0.0}, "hold_s"),
        ({"hold_s": float("inf")}, "hold_s"),
        ({"offset_deg": [0, 0]}, "offset_deg"),
    ],
)
def test_bad_step_numbers_are_refused(kl_info, kwargs: dict, words: str) -> None:
    args = {"amplitude_deg": 10.0, "hold_s": 1.0, "joints": (0,)} | kwargs
    with pytest.raises(ValueError, match=words):
        build_steps(kl_info, **args)


def test_a_script_error_names_its_line(kl_info) -> None:
    with pytest.raises(GoalScriptError, match="^line 3: "):
        parse_goal_text("# comment\nstep t=0 q=0,0,0,0\nstep t=0 q=0,0,0,0\n", kl_info)
