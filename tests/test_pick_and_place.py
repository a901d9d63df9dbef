"""Pick-and-place scripts and run control (issue 5, operator workflow).

A goal script's ``grasp``/``release`` lines attach and detach the payload on the
simulated arm at their times (every cycle when looping); "add this pose" captures
the arm's pose into a script; the shipped King Louie demo runs under its controller;
pause freezes sim time and the script. Runtimes run in real time behind FastAPI's
TestClient; waits are on sim time with generous wall-clock deadlines.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, wait_sim_s, wait_until

import plant
from console.app import create_app
from console.goal import LiveGoal, append_pose, demo_scripts, parse_goal_text
from console.runtime import Runtime
from controllers.goals import GoalEvent, GoalScriptError, StepSequence, parse_goal_script

KL_JOINTS = ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")
PICK = """\
step t=0s q=0,20,20,0 deg
grasp t=0.4s payload=3lb
step t=0.6s q=0,40,20,0 deg
release t=1.0s
end t=1.4s
"""


# -- the script format -----------------------------------------------------------------


def test_grasp_and_release_parse_in_kg_and_survive_a_round_trip() -> None:
    script = parse_goal_script(PICK, KL_JOINTS)
    assert script.events == (
        GoalEvent(0.4, "grasp", 3 * plant.LB_KG),
        GoalEvent(1.0, "release", 0.0),
    )
    again = parse_goal_script(script.to_text(), KL_JOINTS)
    assert again.events == script.events
    np.testing.assert_array_equal(again.targets_rad, script.targets_rad)
    assert parse_goal_script("step t=0 q=0,0,0,0\ngrasp t=1s payload=0.5kg\nend t=2", KL_JOINTS).events == (
        GoalEvent(1.0, "grasp", 0.5),
    )


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("step t=0 q=0,0,0,0\ngrasp t=3s payload=1lb\nend t=2", ("line 2", "after the run's end")),
        ("step t=0 q=0,0,0,0\ngrasp t=1s payload=1\nend t=2", ("line 2", "lb or kg")),
        ("step t=0 q=0,0,0,0\ngrasp t=1s payload=0lb\nend t=2", ("line 2", "> 0")),
        ("step t=0 q=0,0,0,0\ngrasp payload=1lb\nend t=2", ("line 2", "t and payload")),
        ("step t=0 q=0,0,0,0\nrelease t=1 payload=1lb\nend t=2", ("line 2", "exactly one field")),
        ("sine joints=1 amplitude=5deg period=2\nrelease t=1", ("line 2", "not with a sine")),
    ],
)
def test_malformed_payload_events_are_refused_with_their_line(text: str, words: tuple[str, ...]) -> None:
    with pytest.raises(GoalScriptError) as info:
        parse_goal_script(text, KL_JOINTS)
    for word in words:
        assert word in str(info.value)


def test_a_grasp_beyond_the_plants_payload_limit_is_refused_before_it_runs() -> None:
    info = Runtime("king-louie", warm_up=False).info
    with pytest.raises(ValueError, match="maximum payload"):
        parse_goal_text("step t=0 q=0,0,0,0\ngrasp t=1s payload=4lb\nend t=2", info)


def test_events_fire_once_per_cycle_at_their_sim_times() -> None:
    script = StepSequence([0.0], [[0.0]], duration_s=2.0,
                          events=[GoalEvent(0.0, "grasp", 1.0), GoalEvent(1.5, "release")])
    looping = LiveGoal.start("text", script, t_start_s=10.0, repeat=True)
    fired = looping.events_between(9.0, 14.0)
    assert [(e.t_s, e.kind) for e in fired] == [(10.0, "grasp"), (11.5, "release"), (12.0, "grasp"),
                                                (13.5, "release"), (14.0, "grasp")]
    # split into many small intervals, the same events come out, each once
    edges = np.linspace(9.0, 14.0, 5001)
    pieces = [e for a, b in zip(edges[:-1], edges[1:]) for e in looping.events_between(a, b)]
    assert [(round(e.t_s, 9), e.kind) for e in pieces] == [(e.t_s, e.kind) for e in fired]
    once = LiveGoal.start("text", script, t_start_s=10.0, repeat=False)
    assert [e.t_s for e in once.events_between(9.0, 20.0)] == [10.0, 11.5]
    assert once.stopped(11.0).events_between(0.0, 100.0) == []


def test_add_this_pose_appends_a_step_where_the_script_ended_and_keeps_other_lines() -> None:
    text = append_pose("", np.deg2rad([0, 10, 20, 0]), 4.0)
    assert text == "step t=0s q=0.0,10.0,20.0,0.0 deg\nend t=4s\n"
    text = append_pose(text.replace("end", "grasp t=4s payload=1lb\nend"), np.deg2rad([0, 30, 20, 5]), 2.0)
    script = parse_goal_script(text, KL_JOINTS)
    np.testing.assert_allclose(script.times_s, [0.0, 4.0])
    np.testing.assert_allclose(np.rad2deg(script.targets_rad[-1]), [0, 30, 20, 5])
    assert script.duration_s == 6.0 and script.events == (GoalEvent(4.0, "grasp", plant.LB_KG),)
    with pytest.raises(ValueError, match="positive"):
        append_pose(text, np.zeros(4), 0.0)
    with pytest.raises(ValueError, match="finite"):
        append_pose(text, [np.nan, 0, 0, 0], 1.0)


def test_the_shipped_demos_parse_for_their_plants_and_name_a_controller_they_have() -> None:
    for name in ("king-louie", "grub"):
        rt = SimRuntime(name, warm_up=False)
        demo = demo_scripts(name)["pick-and-place"]
        script = parse_goal_text(demo.text, rt.info)
        kinds = [e.kind for e in script.events]
        assert kinds == ["grasp", "release"]
        assert demo.controller in rt.controller_names


# -- the live loop ---------------------------------------------------------------------



@pytest.fixture
def kl() -> Iterator[tuple[Runtime, TestClient]]:
    with SimRuntime("king-louie") as rt, TestClient(create_app(rt, None)) as client:
        yield rt, client


def test_a_running_script_attaches_and_detaches_the_payload_at_its_times(kl) -> None:
    rt, client = kl
    response = client.put("/api/goal", json={"text": PICK, "repeat": True})
    assert response.status_code == 200, response.text
    t0 = response.json()["t_start_s"]
    grasped = wait_until(lambda: (s := rt.snapshot()).payload_kg > 0 and s, "the grasp")
    assert grasped.last_goal_event.kind == "grasp"
    # carried out at its sim time (within a few physics steps of the loop's iterations)
    assert grasped.last_goal_event.t_s == pytest.approx(t0 + 0.4, abs=0.02)
    assert grasped.payload_kg == pytest.approx(3 * plant.LB_KG)
    released = wait_until(lambda: (s := rt.snapshot()).payload_kg == 0.0 and s, "the release")
    assert released.last_goal_event.kind == "release"
    again = wait_until(lambda: (s := rt.snapshot()).payload_kg > 0 and s.measurement.t_s > t0 + 1.4 and s,
                       "the grasp of the second cycle")
    assert again.last_goal_event.t_s == pytest.approx(t0 + 1.4 + 0.4, abs=0.02)
    run = client.get("/api/run").json()
    assert run["last_goal_event"]["kind"] in ("grasp", "release")


def test_pause_freezes_sim_time_and_the_script_and_start_resumes(kl) -> None:
    rt, client = kl
    client.put("/api/goal", json={"text": PICK, "repeat": False})
    paused = client.post("/api/run/pause")
    assert paused.status_code == 200 and paused.json()["paused"]
    t_paused = rt.sim_time_s()
    script_t = client.get("/api/goal").json()["script_time_s"]
    time.sleep(0.5)  # wall time passes; sim time must not
    assert rt.sim_time_s() == pytest.approx(t_paused, abs=2e-3)
    assert client.get("/api/goal").json()["script_time_s"] == pytest.approx(script_t, abs=2e-3)
    assert rt.snapshot().paused
    resumed = client.post("/api/run/start")
    assert resumed.status_code == 200 and not resumed.json()["paused"]
    wait_sim_s(rt, 0.3)
    assert client.get("/api/goal").json()["script_time_s"] > script_t + 0.25


def test_pause_is_refused_under_the_estop_and_the_estop_resumes_a_paused_run(kl) -> None:
    rt, client = kl
    assert client.post("/api/run/pause").json()["paused"]
    rt.engage_estop("test")
    assert not rt.paused  # the vent must happen in the physics
    wait_sim_s(rt, 0.2)
    refused = client.post("/api/run/pause")
    assert refused.status_code == 409 and "emergency stop" in refused.json()["detail"]
    rt.clear_estop()


def test_the_demo_endpoint_switches_controller_and_loops_the_pick_and_place(kl) -> None:
    rt, client = kl
    listed = client.get("/api/goal/demos").json()
    assert [d["name"] for d in listed] == ["pick-and-place"] and "grasp" in listed[0]["text"]
    missing = client.post("/api/goal/demos/juggling")
    assert missing.status_code == 404 and "pick-and-place" in missing.json()["detail"]
    started = client.post("/api/goal/demos/pick-and-place")
    assert started.status_code == 200, started.text
    wait_until(lambda: rt.snapshot().control.mode == "composite-mpc", "the demo's controller")
    goal = client.get("/api/goal").json()
    assert goal["running"] and goal["repeat"] and "grasp" in goal["text"]
    rt.engage_estop("test")
    refused = client.post("/api/goal/demos/pick-and-place")
    assert refused.status_code == 409
    rt.clear_estop()


# -- the shipped demo, faster than real time ------------------------------------------------


def demo_pose_errors_deg(controller: str) -> np.ndarray:
    """King Louie's shipped pick-and-place, one cycle under ``controller`` from theta = 0, as the
    live loop runs it (events carried out at their times): |q_goal - q| at the end of each pose
    (50 ms before the next), deg, shape (poses, joints)."""
    from console.control import build_controller, control_spec
    from controllers.gains import default_weights
    from plant.interface import Command
    from plant.simulator import SimulatedPlant

    sim = SimulatedPlant.create("king-louie")
    model = plant.load_model("king-louie")
    spec = control_spec(sim.info)
    ctl = build_controller(controller, model, spec, default_weights(model))
    script = parse_goal_text(demo_scripts("king-louie")["pick-and-place"].text, sim.info)
    goal = LiveGoal.start("text", script, 0.0, repeat=False)
    ctl.reset(sim.u)
    pose_ends = [t - 0.05 for t in (*script.times_s[1:], script.duration_s)]
    errors, done_s = [], -1.0
    for k in range(int(round(script.duration_s / spec.period_s))):
        t = k * spec.period_s
        sim.advance_to(t)
        for event in goal.events_between(done_s, t):
            sim.set_payload(event.payload_kg if event.kind == "grasp" else 0.0)
        done_s = t
        m = sim.read()
        q_goal = goal.q_goal(t)
        sim.write(Command(ctl.step(m.x, q_goal).u))
        if pose_ends and t >= pose_ends[0]:
            pose_ends.pop(0)
            errors.append(np.rad2deg(np.abs(q_goal - m.q_rad)))
    return np.array(errors)


def test_the_king_louie_demo_holds_its_poses_under_its_adaptive_controller() -> None:
    """The README's numbers: every pose of the demo ends within 14 deg under composite-mpc
    (the first pose after the unannounced 3 lb grasp is the worst); plain CT-MPC with the
    thesis's weights ends poses more than twice as far off."""
    adaptive = demo_pose_errors_deg("composite-mpc")
    plain = demo_pose_errors_deg("ct-mpc")
    assert adaptive.shape == plain.shape == (6, 4)
    print("composite-mpc worst link per pose:", adaptive.max(axis=1).round(1))
    print("ct-mpc worst link per pose:       ", plain.max(axis=1).round(1))
    assert adaptive.max() < 14.0
    assert plain.max() > 2.0 * adaptive.max()
