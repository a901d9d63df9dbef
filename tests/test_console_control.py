"""Closed loop in the live console: controller modes, gains, goals and faults (console.control).

Each test runs a real-time :class:`console.runtime.Runtime` of the real simulated
plants, through FastAPI's TestClient or directly. Waits are on *simulated* time
or on a condition, with generous wall-clock deadlines; nothing asserts how fast
the machine is.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, SlowController, assert_refused, wait_sim_s, wait_until

from console.app import create_app
from console.control import GRUB_ONLY_MODES, ControlSpec, build_controller, control_modes
from console.goal import build_steps
from console.loop.clock import SimClock
from console.runtime import Runtime
from controllers.gains import TUNED_WEIGHTS, MPCWeights, PressureMPCWeights
from plant.interface import Fault
from plant.model import ArmModel
from plant.simulator import SimulatedPlant

JSON = {"content-type": "application/json"}


@dataclass
class Spy:
    """A controller factory that builds the real controllers and remembers them."""

    built: list[tuple[str, str, object]] = field(default_factory=list)  # (name, plant, controller)

    def __call__(self, name: str, model: ArmModel, spec: ControlSpec, weights: MPCWeights):
        controller = build_controller(name, model, spec, weights)
        self.built.append((name, model.name, controller))
        return controller

    def last(self) -> object:
        return self.built[-1][2]


@pytest.fixture
def kl() -> Iterator[tuple[Runtime, TestClient]]:
    """King Louie under CT-MPC (the console's default) behind the REST API."""
    with SimRuntime("king-louie") as rt, TestClient(create_app(rt, None)) as client:
        yield rt, client


# -- controller selection ------------------------------------------------------------


def test_the_console_starts_in_ct_mpc_and_reports_it(kl) -> None:
    rt, client = kl
    wait_until(lambda: rt.snapshot().control.ticks > 10, "control ticks")
    health = client.get("/api/health").json()
    assert health["controller"] == "ct-mpc"
    assert health["control_rate_hz"] >= 0.0
    state = client.get("/api/state").json()
    assert state["controller"] == "ct-mpc"
    assert len(state["q_goal_rad"]) == 4 and state["q_goal_rad"] == [0.0] * 4
    assert state["step_time_us"] is not None and state["step_time_us"] > 0.0
    ctl = client.get("/api/controller").json()
    assert ctl["name"] == ctl["active"] == "ct-mpc"
    assert ctl["known"] == list(control_modes("king-louie")) == client.get("/api/controllers").json()
    assert {"mrac-mpc", "mrac-direct", "composite-mpc"} <= set(ctl["known"])  # adaptive on every plant
    assert not set(GRUB_ONLY_MODES) & set(ctl["known"])  # the inertia estimators are the Grub's
    assert (ctl["rate_hz"], ctl["horizon"]) == (300.0, 35)  # thesis: King Louie at 300 Hz, T_c = 35
    assert ctl["faults"] == 0 and ctl["last_fault"] is None


def test_controller_switch_via_the_api_and_unknown_names_are_refused(kl) -> None:
    rt, client = kl
    for name in ("fs-mpc", "ts-mpc", "integrator", "ct-mpc"):
        response = client.put("/api/controller", json={"name": name})
        assert response.status_code == 200, response.text
        assert response.json()["name"] == name
        wait_until(lambda: (s := rt.snapshot().control).mode == name and s.ticks > 3, f"{name} to tick")
    detail = assert_refused(client.put("/api/controller", json={"name": "pid"}), "pid")
    for name in control_modes("king-louie"):
        assert name in detail  # lists the known ones
    assert client.get("/api/controller").json()["name"] == "ct-mpc"
    ticks = rt.snapshot().control.ticks
    wait_until(lambda: rt.snapshot().control.ticks > ticks, "the controller to keep ticking")


def test_open_loop_commands_need_open_loop(kl) -> None:
    rt, client = kl
    response = client.put("/api/command", json={"u": [35.0] * 8})
    assert response.status_code == 409, response.text
    assert "open-loop" in response.json()["detail"]
    assert client.put("/api/controller", json={"name": "open-loop"}).status_code == 200
    wait_until(lambda: rt.snapshot().control.mode == "open-loop", "open loop")
    u = [35.0] * 8
    u[1], u[5] = 80.0, 10.0
    response = client.put("/api/command", json={"u": u})
    assert response.status_code == 200, response.text
    wait_sim_s(rt, 0.1)
    assert client.get("/api/state").json()["u"] == pytest.approx(u)  # held: no controller overwrites it
    assert client.get("/api/state").json()["step_time_us"] is None


def test_a_plant_switch_rebuilds_the_controller_for_the_new_plant() -> None:
    spy = Spy()
    with SimRuntime("king-louie", controller="ts-mpc", controller_factory=spy, warm_up=False) as rt:
        rt.patch_weights({"alpha": [20.0] * 4})
        rt.switch_plant("grub")
        assert rt.controller == "ts-mpc"
        name, plant, controller = spy.built[-1]
        assert (name, plant) == ("ts-mpc", "grub")
        tuned = TUNED_WEIGHTS["grub"]  # the new plant's own start weights, not King Louie's patched ones
        assert rt.weights == PressureMPCWeights(alpha=tuned["alpha"], beta=tuned["beta"], gamma=tuned["gamma"],
                                                p_target_kpa=(35.0,))
        wait_until(lambda: rt.snapshot().control.ticks > 5, "the grub's controller to tick")
        assert controller.model is not None and controller.model.n_joints == 1
        rt.switch_plant("baxter")
        assert spy.built[-1][:2] == ("ts-mpc", "baxter")
        stats = wait_until(lambda: (s := rt.snapshot().control).ticks > 5 and s, "Baxter's controller to tick")
        assert (stats.rate_hz, stats.horizon) == (200.0, 20)  # thesis: physical Baxter, 200 Hz, T_c = 20


def test_the_controller_has_its_own_nominal_model() -> None:
    spy = Spy()
    with SimRuntime("grub", controller_factory=spy, warm_up=False) as rt:
        controller = spy.last()
        with rt._sim_lock:  # noqa: SLF001 - the true model lives in the simulator
            true_model = rt._sim.true_model  # noqa: SLF001
        assert controller.model is not true_model
        assert controller.model.body is not true_model.body


def test_reset_restarts_the_controller_with_the_same_mode_and_weights(kl) -> None:
    rt, client = kl
    client.put("/api/controller", json={"name": "integrator"})
    client.patch("/api/gains", json={"beta": [1.0, 1.0, 1.0, 1.0]})
    client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 10, "joints": [3]})
    wait_sim_s(rt, 0.3)
    state = client.post("/api/reset").json()
    assert state["t_s"] < 0.3
    assert client.get("/api/controller").json()["name"] == "integrator"
    assert client.get("/api/gains").json()["beta"] == [1.0] * 4
    goal = client.get("/api/goal").json()
    assert goal["kind"] == "hold" and goal["q_goal_rad"] == [0.0] * 4
    wait_until(lambda: rt.snapshot().control.ticks > 5, "the controller to tick after the reset")


def test_ticks_keep_the_control_rate_in_sim_time() -> None:
    """300 Hz over 1 kHz physics: every tick runs or is counted as skipped, none lost or doubled."""
    with SimRuntime("grub") as rt:
        wait_sim_s(rt, 1.0)
    stats = rt.snapshot().control
    step = round(rt.sim_time_s() / 0.001)
    # tick k runs at the last physics step at or before k / 300 s, floor(k * 10 / 3): those
    # due by step S are the k < 0.3 (S + 1)
    scheduled = math.ceil(0.3 * (step + 1) - 1e-9)
    assert scheduled - 2 <= stats.ticks + stats.skipped_ticks <= scheduled


def test_the_api_documents_the_control_endpoints_and_the_gains_from_their_schema(kl) -> None:
    _rt, client = kl
    schema = client.get("/openapi.json").json()
    for path, methods in {
        "/api/controller": {"get", "put"}, "/api/controllers": {"get"},
        "/api/gains": {"get", "patch"}, "/api/goal": {"get", "put", "delete"},
    }.items():
        assert methods <= set(schema["paths"][path]), path
    patch = schema["components"]["schemas"]["GainsPatch"]["properties"]
    assert set(patch) == {"alpha", "beta", "gamma", "p_target_kpa"}  # every gain of controllers.gains
    assert "tracking weight" in patch["alpha"]["description"]
    assert "409" in schema["paths"]["/api/command"]["put"]["responses"]


# -- gains ---------------------------------------------------------------------------


def test_patch_gains_changes_what_the_controller_uses() -> None:
    spy = Spy()
    with SimRuntime("king-louie", controller_factory=spy, warm_up=False) as rt, TestClient(create_app(rt, None)) as client:
        before = client.get("/api/gains").json()
        assert before["alpha"] == list(TUNED_WEIGHTS["king-louie"]["alpha"])  # the simulated plant's start
        assert set(before) == {"alpha", "beta", "gamma", "p_target_kpa"}
        response = client.patch("/api/gains", json={"alpha": [10, 12, 10, 10]})
        assert response.status_code == 200, response.text
        assert response.json()["alpha"] == [10.0, 12.0, 10.0, 10.0]
        assert response.json()["beta"] == before["beta"]  # the others are kept
        controller = spy.last()
        wait_until(lambda: rt.active_weights.alpha == (10.0, 12.0, 10.0, 10.0), "the loop to swap the weights in")
        assert controller.weights.alpha == (10.0, 12.0, 10.0, 10.0)  # the controller's own copy
        assert client.get("/api/gains").json()["alpha"] == [10.0, 12.0, 10.0, 10.0]
        # One number sets every joint.
        assert client.patch("/api/gains", json={"gamma": 0}).json()["gamma"] == [0.0] * 4
        wait_until(lambda: controller.weights.gamma == (0.0,) * 4, "gamma = 0 in the controller")
        # A new controller starts with the weights in force.
        client.put("/api/controller", json={"name": "fs-mpc"})
        assert spy.last().weights.alpha == (10.0, 12.0, 10.0, 10.0)


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ('{"alpha": [10, NaN, 10, 10]}', ["alpha[1]", "kl_shoulder_flexion", "finite"]),
        ('{"beta": [0.7, 0.7, Infinity, 0.7]}', ["beta[2]", "kl_elbow", "finite"]),
        ('{"gamma": [0, 0, 0, -1]}', ["gamma[3]", "kl_wrist", ">= 0"]),
        ('{"alpha": [10, 12]}', ["alpha", "2 values", "4 joints"]),
        ('{"delta": [1, 1, 1, 1]}', ["delta", "alpha", "p_target_kpa"]),
        ('{"alpha": ["x", 1, 1, 1]}', ["alpha"]),
    ],
)
def test_bad_gains_are_refused_and_the_loop_goes_on(kl, body: str, words: list[str]) -> None:
    rt, client = kl
    before = client.get("/api/gains").json()
    assert_refused(client.patch("/api/gains", content=body, headers=JSON), *words)
    assert client.get("/api/gains").json() == before
    ticks = rt.snapshot().control.ticks
    wait_sim_s(rt, 0.1)
    assert rt.snapshot().control.ticks > ticks
    assert rt.snapshot().control.faults == 0
    assert client.get("/api/health").json()["status"] == "ok"


def test_baxter_gains_have_no_pressure_target() -> None:
    with SimRuntime("baxter", controller="open-loop") as rt, TestClient(create_app(rt, None)) as client:
        gains = client.get("/api/gains").json()
        assert set(gains) == {"alpha", "beta", "gamma"}
        assert gains["gamma"] == list(TUNED_WEIGHTS["baxter"]["gamma"])  # its start weights, in order
        assert_refused(client.patch("/api/gains", json={"p_target_kpa": [1.0] * 7}), "p_target_kpa")
        # In open loop the gains wait for the next controller.
        assert client.patch("/api/gains", json={"alpha": 4.0}).status_code == 200
        wait_until(lambda: rt.active_weights.alpha == (4.0,) * 7, "the weights to be in force")


# -- goals ---------------------------------------------------------------------------


def test_a_step_goal_via_the_api_makes_the_arm_follow() -> None:
    with SimRuntime("grub") as rt, TestClient(create_app(rt, None)) as client:
        response = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 20, "hold_s": 30, "joints": [1]})
        assert response.status_code == 200, response.text
        goal = response.json()
        assert goal["kind"] == "steps" and goal["running"] and goal["repeat"]
        assert goal["q_goal_rad"] == pytest.approx([math.radians(20.0)])
        wait_sim_s(rt, 3.0)
        state = client.get("/api/state").json()
        assert state["q_goal_rad"] == pytest.approx([math.radians(20.0)])
        error_deg = math.degrees(abs(state["q_goal_rad"][0] - state["q_rad"][0]))
        assert error_deg < 0.5 * 20.0, state  # the arm moved more than half way to the goal
        assert math.degrees(state["q_rad"][0]) > 5.0
        assert client.get("/api/controller").json()["faults"] == 0


def test_a_step_on_two_king_louie_links_is_followed(kl) -> None:
    rt, client = kl
    response = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 20, "hold_s": 30,
                                             "joints": ["kl_elbow", 4]})
    assert response.status_code == 200, response.text
    wait_sim_s(rt, 3.0)
    state = client.get("/api/state").json()
    q, goal = np.degrees(state["q_rad"]), np.degrees(state["q_goal_rad"])
    assert goal == pytest.approx([0.0, 0.0, 20.0, 20.0])
    assert np.all(np.abs(goal[2:] - q[2:]) < 0.5 * 20.0), state
    assert np.all(np.abs(q[:2]) < 5.0)  # the others stay near their goal


def test_goal_text_is_parsed_and_errors_name_the_line(kl) -> None:
    rt, client = kl
    text = "step t=0s q=0,0,0,0 deg\nstep t=0.5s kl_elbow=15deg\nend t=1s\n"
    response = client.put("/api/goal", json={"text": text})
    assert response.status_code == 200, response.text
    goal = response.json()
    assert goal["kind"] == "text" and not goal["repeat"] and goal["duration_s"] == 1.0
    wait_sim_s(rt, 1.2)
    goal = client.get("/api/goal").json()
    assert not goal["running"]  # a one-shot script ends ...
    assert goal["q_goal_rad"] == pytest.approx([0.0, 0.0, math.radians(15.0), 0.0])  # ... and holds its last goal

    bad = "step t=0s q=0,0,0,0 deg\nstep t=2s kl_ankle=10deg\n"
    assert_refused(client.put("/api/goal", json={"text": bad}), "line 2", "kl_ankle")
    assert_refused(client.put("/api/goal", json={"text": "step t=0 q=1,2,3,4\nend t=1"}), "line 1", "unit")
    assert_refused(client.put("/api/goal", json={"text": "# nothing\n"}), "no step or sine")


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"kind": "steps", "joints": [5]}, ["joints", "5", "1..4"]),
        ({"kind": "steps", "joints": []}, ["joints"]),
        ({"kind": "steps", "hold_s": 0}, ["hold_s", "> 0"]),
        ({"kind": "sine", "period_s": -1}, ["period_s"]),
        ({"kind": "sine", "amplitude_deg": 120, "joints": [3]}, ["kl_elbow", "120", "range"]),
        ({"kind": "steps", "text": "step t=0 q=0,0,0,0\nend t=1"}, ["either"]),
        ({}, ["either"]),
        ({"kind": "jump"}, ["kind"]),
    ],
)
def test_bad_goals_are_refused(kl, body: dict, words: list[str]) -> None:
    _rt, client = kl
    assert_refused(client.put("/api/goal", json=body), *words)
    assert client.get("/api/goal").json()["kind"] == "hold"


def test_a_sine_goal_runs_and_stop_holds_where_it_was(kl) -> None:
    rt, client = kl
    response = client.put("/api/goal", json={"kind": "sine", "amplitude_deg": 10, "period_s": 4, "joints": [2]})
    assert response.status_code == 200, response.text
    assert response.json()["kind"] == "sine"
    wait_sim_s(rt, 0.5)
    q_goal = client.get("/api/state").json()["q_goal_rad"]
    assert 0.0 < math.degrees(q_goal[1]) <= 10.0 and q_goal[0] == q_goal[2] == q_goal[3] == 0.0
    stopped = client.delete("/api/goal").json()
    assert stopped["kind"] == "hold" and not stopped["running"]
    held = stopped["q_goal_rad"]
    wait_sim_s(rt, 0.3)
    assert client.get("/api/goal").json()["q_goal_rad"] == pytest.approx(held)
    assert client.get("/api/state").json()["q_goal_rad"] == pytest.approx(held)


# -- faults --------------------------------------------------------------------------


class FaultyController:
    """A fake controller: every ``every``-th step raises, the others return ``output``."""

    def __init__(self, model: ArmModel, output: Callable[[int], np.ndarray], every: int = 2) -> None:
        self.model = model
        self.output = output
        self.every = every
        self.steps = 0
        self.resets: list[np.ndarray | None] = []
        self.weights_swaps = 0
        self.swapped_inside_step = False
        self._in_step = False

    @property
    def failures(self) -> int:
        return 7

    def reset(self, u_applied: np.ndarray | None = None) -> None:
        self.resets.append(None if u_applied is None else np.array(u_applied))

    def set_weights(self, weights: MPCWeights) -> None:
        self.swapped_inside_step |= self._in_step
        self.weights_swaps += 1

    def step(self, x: np.ndarray, q_goal_rad: np.ndarray):
        self._in_step = True
        try:
            time.sleep(0.0005)  # give a weight swap the chance to land inside, if the loop allowed it
            self.steps += 1
            if self.steps % self.every == 0:
                raise RuntimeError(f"solver exploded at step {self.steps}")
            return type("Out", (), {"u": self.output(self.steps)})()
        finally:
            self._in_step = False


def faulty_factory(output: Callable[[int], np.ndarray], every: int = 2) -> tuple[list, Callable]:
    built: list[FaultyController] = []

    def factory(name: str, model: ArmModel, spec: ControlSpec, weights: MPCWeights) -> FaultyController:
        controller = FaultyController(model, output, every)
        built.append(controller)
        return controller

    return built, factory


def test_a_controller_that_raises_does_not_kill_the_loop() -> None:
    # Every other step raises; the others ask for far too much pressure in one chamber.
    built, factory = faulty_factory(lambda k: np.array([500.0, -50.0]))
    with SimRuntime("grub", controller_factory=factory, warm_up=False) as rt:
        stats = wait_until(lambda: (s := rt.snapshot().control).faults >= 5 and s, "faults")
        assert rt.running and rt.snapshot().stats.running
        assert "RuntimeError: solver exploded" in stats.last_fault
        assert stats.clamped_commands >= 1  # counted, not silently clipped by the plant
        assert stats.solver_failures == 7
        controller = built[-1]
        assert controller.resets  # reset to the safe command after a fault
        for _ in range(20):  # whatever the controller did, the plant holds a command within limits
            snap = rt.snapshot()
            assert np.all(snap.u >= snap.info.u_min) and np.all(snap.u <= snap.info.u_max)
            assert np.all(np.isfinite(snap.u))
            time.sleep(0.01)
        assert not (rt.snapshot().faults & Fault.CLAMPED_COMMAND)
        t0 = rt.sim_time_s()
        wait_until(lambda: rt.sim_time_s() > t0 + 0.2, "sim time to go on")
        # The API keeps answering and reports the fault.
        with TestClient(create_app(rt, None)) as client:
            ctl = client.get("/api/controller").json()
            assert ctl["faults"] >= 5 and "solver exploded" in ctl["last_fault"]
            assert client.get("/api/health").json()["status"] == "ok"


def test_a_fault_on_a_pneumatic_plant_writes_the_rest_input() -> None:
    _built, factory = faulty_factory(lambda k: np.array([100.0, 20.0]), every=1)  # every step raises
    with SimRuntime("grub", controller_factory=factory, warm_up=False) as rt:
        wait_until(lambda: rt.snapshot().control.faults >= 3, "faults")
        assert rt.command == pytest.approx(rt.rest_input())


def test_a_fault_on_baxter_holds_the_last_valid_command() -> None:
    held = np.zeros(7)
    held[3] = 0.5

    def output(k: int) -> np.ndarray:
        return held if k == 1 else np.full(7, np.nan)  # one valid command, then NaN

    _built, factory = faulty_factory(output, every=10**9)
    with SimRuntime("baxter", controller_factory=factory, warm_up=False) as rt:
        stats = wait_until(lambda: (s := rt.snapshot().control).faults >= 3 and s, "NaN commands as faults")
        assert "non-finite" in stats.last_fault
        assert rt.command == pytest.approx(held)


def test_weights_are_swapped_in_between_steps_never_inside_one() -> None:
    built, factory = faulty_factory(lambda k: np.array([35.0, 35.0]), every=10**9)
    with SimRuntime("grub", controller_factory=factory, warm_up=False) as rt:
        controller = wait_until(lambda: built and built[-1].steps > 3 and built[-1], "the fake to step")
        for k in range(30):
            rt.patch_weights({"alpha": [float(k)]})
            time.sleep(0.003)
        wait_until(lambda: rt.active_weights.alpha == (29.0,), "the last weights in force")
        assert controller.weights_swaps >= 1
        assert not controller.swapped_inside_step


def test_a_slow_controller_misses_deadlines_and_the_physics_goes_on() -> None:
    # a step of 6 ms on the loop's clock, longer than the 3.3 ms control period
    clock = SimClock()
    with SimRuntime("grub", clock=clock, controller_factory=lambda *args: SlowController(0.006, clock),
                    warm_up=False) as rt:
        stats = wait_until(lambda: (s := rt.snapshot().control).deadline_misses >= 5 and s, "deadline misses")
        assert stats.skipped_ticks >= 5
        assert stats.faults == 0
        t0 = rt.sim_time_s()
        wait_until(lambda: rt.sim_time_s() > t0 + 0.3, "sim time to go on")


def test_a_goal_for_another_plant_is_refused() -> None:
    kl_script = build_steps(SimulatedPlant.create("king-louie").info, 10.0, 1.0, (0,))
    with SimRuntime("grub", controller="open-loop") as rt:
        with pytest.raises(ValueError, match="4 joints"):
            rt.start_goal("steps", kl_script, repeat=True)
        assert rt.goal.kind == "hold"
