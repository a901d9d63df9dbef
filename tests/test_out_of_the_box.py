"""Out of the box the console reaches its goal: on every simulated plant it starts on the
shipped tuned weights (:data:`controllers.gains.TUNED_WEIGHTS`), and a 20 deg step on every
joint ends within 1 deg of the goal and stays there for a minute (Baxter: the end effector
within 1 cm too). Driven on the simulated clock (:class:`conftest.SimRuntime`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import SimRuntime, wait_sim_s
from console.control import ClosedLoop
from console.goal import build_steps
from console.experiments.schema import load_experiment
from controllers.gains import TUNED_WEIGHTS, WEIGHT_SETS, default_weights, weight_set
from plant import PLANT_NAMES, load_model
from plant.simulator import SimulatedPlant

HOLD_S = 60.0
SETTLE_S = 10.0  # the step's transient, before the minute that must stay within 1 deg


def step_of(plant_name: str) -> tuple[np.ndarray, np.ndarray, bool]:
    """The plant's `<plant>-goal` experiment's step, deg: the pose it starts from (its offset),
    the pose 20 deg on (times its direction factors), and whether it reports the end effector."""
    e = load_experiment(f"{plant_name}-goal")
    assert e.goal.amplitude_deg == 20.0 and len(e.goal.links) == load_model(plant_name).n_joints  # every joint
    start = np.broadcast_to(np.asarray(e.goal.offset_deg, float), (load_model(plant_name).n_joints,)).copy()
    direction = np.ones(len(e.goal.links)) if e.goal.direction is None else np.asarray(e.goal.direction, float)
    return start, start + e.goal.amplitude_deg * direction, e.report.end_effector


@pytest.mark.parametrize("plant_name", PLANT_NAMES)
def test_a_20_deg_step_on_every_joint_ends_within_1_deg_and_stays_there_for_a_minute(plant_name: str) -> None:
    with SimRuntime(plant_name, controller="ct-mpc", warm_up=False) as rt:
        n = rt.info.n_joints
        assert rt.weights == weight_set(load_model(plant_name), "tuned")  # what the console starts on
        offset, goal_deg, reports_end_effector = step_of(plant_name)
        rt.start_goal("steps", build_steps(rt.info, 0.0, 5.0, list(range(n)), offset.tolist()), repeat=False)
        wait_sim_s(rt, 5.0)  # at rest in the start pose
        # one step of 20 deg (times baxter-goal's direction factors) on every joint, held
        rt.start_goal("steps", build_steps(rt.info, 0.0, 2 * HOLD_S, list(range(n)), goal_deg.tolist()),
                      repeat=False)
        wait_sim_s(rt, SETTLE_S)
        worst_deg, worst_m = np.zeros(n), 0.0
        model = load_model(plant_name)
        goal_rad = np.deg2rad(goal_deg)
        for _ in range(int(HOLD_S)):
            wait_sim_s(rt, 1.0)
            snap = rt.snapshot()
            q = snap.measurement.q_rad
            np.testing.assert_allclose(snap.q_goal_rad, goal_rad, atol=1e-12)
            worst_deg = np.maximum(worst_deg, np.rad2deg(np.abs(q - goal_rad)))
            if reports_end_effector:
                worst_m = max(worst_m, float(np.linalg.norm(model.end_effector_position(q)
                                                            - model.end_effector_position(goal_rad))))
        print(f"{plant_name}: worst |q - goal| over {HOLD_S:g} s after {SETTLE_S:g} s: "
              f"{np.round(worst_deg, 3)} deg; end effector {worst_m * 100:.2f} cm")
        assert np.all(worst_deg < 1.0), f"{plant_name} joints off their goal by {np.round(worst_deg, 2)} deg"
        assert worst_m < 0.01
        assert rt.snapshot().control.faults == 0


def test_every_plant_ships_both_weight_sets_and_tuned_differs_from_the_thesis() -> None:
    assert WEIGHT_SETS == ("thesis", "tuned")
    for name in PLANT_NAMES:
        model = load_model(name)
        assert weight_set(model, "thesis") == default_weights(model)
        tuned = weight_set(model, "tuned")
        assert set(TUNED_WEIGHTS[name]) <= set(type(tuned).model_fields)
        assert all(len(v) == model.n_joints for v in TUNED_WEIGHTS[name].values())
        assert tuned != default_weights(model), name
        assert weight_set(model, "tuned", (0,)).alpha == (tuned.alpha[0],)  # a subset of the joints
        for key, values in TUNED_WEIGHTS[name].items():  # on the sliders' grid: the GUI shows what runs
            extra = type(tuned).model_fields[key].json_schema_extra
            for v in values:
                steps = v / extra["slider_step"]
                assert extra["slider_min"] <= v <= extra["slider_max"] and abs(steps - round(steps)) < 1e-6, (
                    name, key, v)
    with pytest.raises(ValueError, match="thesis, tuned"):
        weight_set(load_model("grub"), "fast")


def test_a_real_robot_starts_on_the_thesis_weights() -> None:
    """The tuned weights were found on the simulated plants' assumed parameters; on a robot the
    console starts on the weights the thesis ran on the physical arms."""
    sim = SimulatedPlant.create("king-louie", payload_kg=0.0)
    model = load_model("king-louie")
    loop = ClosedLoop(sim.info, model, "ct-mpc", rest_input=sim.rest_input(), start_weights="thesis")
    assert loop.weights == default_weights(model) == loop.default_weights()
    assert loop.default_weights("tuned") == weight_set(model, "tuned")
    assert not math.isclose(loop.default_weights("tuned").alpha[0], loop.weights.alpha[0])
