"""The emergency stop of the live console (issue 5, run control): latched safe state in the loop thread.

Real-time runtimes of the real simulated plants behind FastAPI's TestClient. Waits are on
simulated time or on a condition with generous wall-clock deadlines.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, wait_sim_s, wait_until

from console.app import create_app
from console.control import EStopEngagedError
from console.runtime import Runtime

KL_PERIOD_S = 1.0 / 300.0  # King Louie's control period



@pytest.fixture
def kl() -> Iterator[tuple[Runtime, TestClient]]:
    """King Louie under CT-MPC with a step goal on the elbow and the wrist running."""
    with SimRuntime("king-louie") as rt, TestClient(create_app(rt, None)) as client:
        response = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 20, "hold_s": 30,
                                                 "joints": [2, 3]})
        assert response.status_code == 200, response.text
        wait_sim_s(rt, 0.5)
        yield rt, client


def chamber_kpa(state: dict) -> np.ndarray:
    return np.array(state["p_plus_kpa"] + state["p_minus_kpa"], dtype=float)


def test_estop_vents_king_louie_within_one_period_and_latches(kl) -> None:
    rt, client = kl
    assert client.get("/api/estop").json() == {"engaged": False, "since_t_s": None, "reason": None, "latency_ms": None}
    before = client.get("/api/state").json()
    assert not before["estop"] and np.any(np.array(before["u"]) > 1.0)
    p_before = chamber_kpa(before)

    # timed on the runtime itself (an HTTP round trip through the TestClient adds milliseconds)
    t_request = rt.sim_time_s()
    engaged = rt.engage_estop("test")
    # the loop took it at the start of its next iteration: within one control period of sim time
    # (plus one physics step: the published time is that of the last step)
    assert engaged.engaged and engaged.since_t_s - t_request <= KL_PERIOD_S + rt.dt_s + 1e-9
    status = client.get("/api/estop").json()
    assert status == {"engaged": True, "since_t_s": engaged.since_t_s, "reason": "test",
                      "latency_ms": engaged.latency_s * 1e3}
    assert engaged.latency_s >= 0.0  # how long the loop took to take it (the benchmarks measure it)
    state = client.get("/api/state").json()
    assert state["estop"] and client.get("/api/health").json()["estop"]
    assert state["u"] == [0.0] * 8  # every chamber vented: p_des = p_min = 0 kPa
    assert np.all(rt.command == 0.0)

    # the controller is not stepped and the pressures fall
    ticks = rt.snapshot().control.ticks
    wait_sim_s(rt, 0.5)
    after = client.get("/api/state").json()
    assert after["u"] == [0.0] * 8
    assert rt.snapshot().control.ticks == ticks
    assert chamber_kpa(after).sum() < 0.5 * p_before.sum(), (p_before, after)
    assert client.get("/api/goal").json()["running"] is False  # the goal stopped

    # latched: a controller change is taken but does not reach the plant
    response = client.put("/api/controller", json={"name": "fs-mpc"})
    assert response.status_code == 200, response.text
    wait_sim_s(rt, 0.1)
    assert client.get("/api/estop").json()["engaged"]
    assert client.get("/api/state").json()["u"] == [0.0] * 8
    assert rt.snapshot().control.ticks == 0  # fs-mpc swapped in, never stepped
    # open-loop commands and new goals are refused with 409 and a message
    response = client.put("/api/command", json={"u": [35.0] * 8})
    assert response.status_code == 409 and "emergency stop" in response.json()["detail"]
    response = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 10, "hold_s": 1, "joints": [2]})
    assert response.status_code == 409 and "emergency stop" in response.json()["detail"]
    # engaging again keeps the original time and reason
    again = client.post("/api/estop", json={"reason": "again"})
    assert again.status_code == 200 and again.json() == status

    # clearing resumes control from the held input, in the mode selected meanwhile
    response = client.post("/api/estop/clear")
    assert response.status_code == 200, response.text
    assert response.json() == {"engaged": False, "since_t_s": None, "reason": None, "latency_ms": None}
    wait_until(lambda: rt.snapshot().control.ticks > 10, "the controller to tick again")
    ctl = client.get("/api/controller").json()
    assert ctl["name"] == ctl["active"] == "fs-mpc" and ctl["faults"] == 0
    state = client.get("/api/state").json()
    assert not state["estop"]
    assert client.get("/api/goal").json()["running"] is False  # the operator restarts it
    wait_sim_s(rt, 0.2)
    assert np.any(np.array(client.get("/api/state").json()["u"]) > 1.0)  # the controller drives again


def test_estop_on_baxter_holds_the_measured_position() -> None:
    with SimRuntime("baxter") as rt, TestClient(create_app(rt, None)) as client:
        response = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 20, "hold_s": 30,
                                                 "joints": [3]})
        assert response.status_code == 200, response.text
        wait_sim_s(rt, 0.3)
        assert client.post("/api/estop").json()["engaged"]
        state = client.get("/api/state").json()
        q_des, q = np.array(state["u"]), np.array(state["q_rad"])
        assert np.max(np.abs(q_des - q)) < np.radians(1.0), (q_des, q)
        wait_sim_s(rt, 1.0)
        later = client.get("/api/state").json()
        assert later["u"] == pytest.approx(list(q_des), abs=1e-12)  # held, every tick
        assert np.max(np.abs(np.array(later["q_rad"]) - q)) < np.radians(3.0), (later["q_rad"], q)
        assert client.post("/api/estop/clear").json()["engaged"] is False
        wait_until(lambda: rt.snapshot().control.ticks > 10, "Baxter's controller to tick again")
        assert rt.snapshot().control.faults == 0


def test_the_estop_survives_a_plant_reset_and_works_without_a_loop_thread() -> None:
    rt = SimRuntime("grub", warm_up=False)  # no loop thread: requests are taken in the caller's thread
    rt.engage_estop("bench")
    assert rt.estop_status().engaged and np.all(rt.command == 0.0)
    with pytest.raises(EStopEngagedError, match="emergency stop"):
        rt.set_command([10.0, 10.0])
    rt.reset()
    assert rt.snapshot().estop and np.all(rt.command == 0.0)
    rt.clear_estop()
    assert not rt.estop_status().engaged
    assert rt.clear_estop().engaged is False  # clearing a released e-stop changes nothing
