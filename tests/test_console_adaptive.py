"""Adaptation in the live console: adaptive modes, the law switched live, adaptive gains,
theta files and payloads (console.control, console.runtime, console.app).

Each test runs a real-time :class:`console.runtime.Runtime` of the real simulated
plants behind FastAPI's TestClient, with theta files in a temporary directory.
Waits are on simulated time or on a condition, with generous wall-clock deadlines.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, assert_refused, wait_sim_s, wait_until

from console.app import create_app
from console.runtime import Runtime
from plant import LB_KG

JSON = {"content-type": "application/json"}
# A deadband no tracking error reaches: the adaptive law then leaves theta exactly as it is.
FROZEN = {"deadband_deg": 1e6}



def ticking(rt: Runtime, mode: str, ticks: int = 5) -> None:
    """Wait until ``mode`` runs and has ticked ``ticks`` times."""
    wait_until(lambda: (s := rt.snapshot().control).mode == mode and s.ticks >= ticks, f"{mode} to tick")


def theta_of(client: TestClient) -> list[list[float]]:
    return [link["theta"] for link in client.get("/api/theta").json()["links"]]


@pytest.fixture
def kl(tmp_path: Path) -> Iterator[tuple[Runtime, TestClient]]:
    """King Louie under MRAC/MPC, theta files in a temporary directory."""
    with SimRuntime("king-louie", controller="mrac-mpc", theta_dir=tmp_path) as rt, \
            TestClient(create_app(rt, None)) as client:
        yield rt, client


def learn_something(rt: Runtime, client: TestClient) -> list[list[float]]:
    """3 lb on the arm and a step on links 2 and 3 until theta has moved; then freeze it."""
    assert client.put("/api/payload", json={"lb": 3}).status_code == 200
    assert client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 20, "hold_s": 30,
                                         "joints": [2, 3]}).status_code == 200
    wait_until(lambda: max(abs(v) for link in theta_of(client) for v in link) > 1e-3, "theta to move")
    assert client.patch("/api/adaptive/gains", json=FROZEN).status_code == 200
    wait_until(lambda: rt.adaptive_gains.deadband_deg == FROZEN["deadband_deg"], "the frozen gains")
    wait_sim_s(rt, 0.05)  # the loop has taken them
    return theta_of(client)


# -- modes ----------------------------------------------------------------------------


def test_mrac_mpc_runs_and_reports_q_ref_omega_and_theta_then_ct_mpc_again(tmp_path: Path) -> None:
    with SimRuntime("king-louie", theta_dir=tmp_path) as rt, TestClient(create_app(rt, None)) as client:
        assert {"mrac-mpc", "mrac-direct", "composite-mpc"} <= set(client.get("/api/controllers").json())
        assert client.get("/api/state").json()["theta"] is None  # CT-MPC adapts nothing
        assert client.put("/api/controller", json={"name": "mrac-mpc"}).status_code == 200
        ticking(rt, "mrac-mpc")
        state = client.get("/api/state").json()
        assert state["controller"] == "mrac-mpc" and state["adaptive_law"] == "mrac-mpc"
        layout = client.get("/api/adaptive").json()["regressor"]
        assert [len(link) for link in layout] == [6, 2, 10, 10]  # Eq 4.15
        named = client.get("/api/theta").json()["links"]
        assert [len(link) for link in state["theta"]] == [len(x["elements"]) + len(x["composite_elements"]) for x in named]
        assert len(state["q_ref_rad"]) == len(state["omega_rad_s2"]) == 4
        assert all(v is not None and math.isfinite(v) for v in state["q_ref_rad"])

        assert client.put("/api/controller", json={"name": "ct-mpc"}).status_code == 200
        ticking(rt, "ct-mpc")
        state = client.get("/api/state").json()
        assert state["theta"] is state["q_ref_rad"] is state["adaptive_law"] is None
        stats = rt.snapshot().control
        assert stats.faults == 0 and rt.running


def test_the_law_is_switched_live_and_theta_is_kept(kl) -> None:
    rt, client = kl
    learnt = learn_something(rt, client)
    for law in ("composite-mpc", "none", "mrac-direct"):
        response = client.put("/api/adaptive/law", json={"law": law})
        assert response.status_code == 200, response.text
        assert response.json()["law"] == law
        wait_until(lambda: (a := rt.snapshot().adaptive) is not None and a.law == law, f"law {law} running")
        wait_sim_s(rt, 0.1)
        assert theta_of(client) == learnt, law  # the same controller, theta untouched
    assert client.get("/api/controller").json()["name"] == "mrac-direct"  # a law that is a mode selects it
    # Away to plain CT-MPC and back: the adaptive controller (and its theta) waited.
    client.put("/api/controller", json={"name": "ct-mpc"})
    ticking(rt, "ct-mpc")
    client.put("/api/controller", json={"name": "mrac-mpc"})
    ticking(rt, "mrac-mpc")
    assert theta_of(client) == learnt
    # A plant reset does not erase what was learnt either.
    client.post("/api/reset")
    ticking(rt, "mrac-mpc")
    assert theta_of(client) == learnt
    assert rt.snapshot().control.faults == 0


def test_the_law_needs_an_adaptive_controller_and_a_known_name(tmp_path: Path) -> None:
    with SimRuntime("grub", theta_dir=tmp_path) as rt, TestClient(create_app(rt, None)) as client:
        response = client.put("/api/adaptive/law", json={"law": "mrac-mpc"})
        assert response.status_code == 409, response.text
        assert "mrac-mpc" in response.json()["detail"]  # says what to select
        assert rt.controller == "ct-mpc"
        client.put("/api/controller", json={"name": "mrac-mpc"})
        assert_refused(client.put("/api/adaptive/law", json={"law": "pid"}), "pid", "none", "composite-mpc")
        ticking(rt, "mrac-mpc")
        assert rt.snapshot().adaptive.law == "mrac-mpc"


def test_a_sine_goal_passes_the_reference_through_and_steps_do_not(kl) -> None:
    rt, client = kl
    client.put("/api/goal", json={"kind": "sine", "amplitude_deg": 10, "period_s": 4, "joints": [2]})
    wait_until(lambda: client.get("/api/adaptive").json()["reference_passthrough"] is True, "passthrough")
    wait_sim_s(rt, 0.2)
    status = rt.snapshot().adaptive
    assert status.reference_passthrough
    assert abs(status.q_ref_rad[1]) > 0.0  # follows the sine (q_ref = q_goal, thesis)
    client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 30, "hold_s": 30, "joints": [2]})
    wait_until(lambda: client.get("/api/adaptive").json()["reference_passthrough"] is False, "the reference model")
    wait_sim_s(rt, 0.1)
    state = client.get("/api/state").json()
    q_ref_deg, goal_deg = math.degrees(state["q_ref_rad"][1]), math.degrees(state["q_goal_rad"][1])
    assert goal_deg == pytest.approx(30.0)
    assert -10.0 < q_ref_deg < goal_deg - 3.0  # Eq 4.9: q_ref on its way to the step from the sine, not at it


def test_the_grub_offers_the_inertia_estimators_and_the_others_do_not(tmp_path: Path) -> None:
    with SimRuntime("grub", theta_dir=tmp_path) as rt, TestClient(create_app(rt, None)) as client:
        assert {"ls-mpc", "rls-mpc", "mhe-mpc"} <= set(client.get("/api/controllers").json())
        assert client.put("/api/controller", json={"name": "rls-mpc"}).status_code == 200
        ticking(rt, "rls-mpc")
        inertia = wait_until(lambda: client.get("/api/state").json()["inertia_kg_m2"], "an inertia estimate")
        assert 0.0 < inertia < 1.0
        # Another plant keeps the MPC underneath.
        client.put("/api/plant", json={"name": "king-louie"})
        assert client.get("/api/controller").json()["name"] == "ct-mpc"
        assert_refused(client.put("/api/controller", json={"name": "rls-mpc"}), "rls-mpc", "grub")
        ticking(rt, "ct-mpc")


# -- adaptive gains ---------------------------------------------------------------------


def test_adaptive_gains_are_patched_and_reach_the_controller(kl) -> None:
    rt, client = kl
    gains = client.get("/api/adaptive/gains").json()
    assert [len(link) for link in gains["gamma"]] == [6, 2, 10, 10] and len(gains["alpha_ref"]) == 4
    response = client.patch("/api/adaptive/gains", json={"alpha_ref": [2, 3, 4, 5], "sigma": [0.1, 0.2, 1, 1]})
    assert response.status_code == 200, response.text
    assert response.json()["alpha_ref"] == [2.0, 3.0, 4.0, 5.0]
    assert response.json()["sigma"][1] == [0.2, 0.2]  # one number sets a link's every element
    assert response.json()["gamma"] == gains["gamma"]  # the others are kept
    controller = rt._loop.adaptive_controller()  # noqa: SLF001 - the running controller itself
    wait_until(lambda: controller.gains.alpha_ref == (2.0, 3.0, 4.0, 5.0), "the loop to hand them over")


def test_bad_adaptive_gains_are_refused_and_the_loop_goes_on(kl) -> None:
    rt, client = kl
    ticking(rt, "mrac-mpc")
    before = client.get("/api/adaptive/gains").json()
    cases = [
        ('{"gamma": [1, [NaN, 1], 1, 1]}', ["gamma[1][0]", "link 2", "kl_shoulder_flexion", "a[2,6]", "finite"]),
        ('{"sigma": [0.1, 0.1, 0.1, [1, 1, 1, 1, 1, 1, 1, 1, 1, -1]]}', ["sigma[3][9]", "kl_wrist", "g[3]", ">= 0"]),
        ('{"alpha_ref": [2, 2, Infinity, 2]}', ["alpha_ref[2]", "link 3", "kl_elbow", "finite"]),
        ('{"alpha_ref": [2, 2]}', ["alpha_ref", "2 values", "4 links"]),
        ('{"gamma": [1, [1, 1, 1], 1, 1]}', ["gamma[1]", "3 values", "2 elements", "a[2,6]"]),
        ('{"alpha_ref": 0}', ["alpha_ref[0]", "> 0"]),
        ('{"deadband_deg": -1}', ["deadband_deg", ">= 0"]),
        ('{"Gamma": 1}', ["gamma", "sigma", "alpha_ref"]),
    ]
    for body, words in cases:
        assert_refused(client.patch("/api/adaptive/gains", content=body, headers=JSON), *words)
        assert client.get("/api/adaptive/gains").json() == before, body
    ticks = rt.snapshot().control.ticks
    wait_sim_s(rt, 0.1)
    stats = rt.snapshot().control
    assert stats.ticks > ticks and stats.faults == 0 and stats.mode == "mrac-mpc"


# -- theta files ----------------------------------------------------------------------


def test_theta_is_saved_reset_and_loaded_back(kl, tmp_path: Path) -> None:
    rt, client = kl
    learnt = learn_something(rt, client)
    saved = client.post("/api/theta/save", json={"name": "theta_m3lb"})
    assert saved.status_code == 200, saved.text
    assert saved.json()["plant"] == "king-louie"
    doc = json.loads((tmp_path / "theta_m3lb.json").read_text())
    assert doc["plant"] == "king-louie" and doc["theta"] == learnt
    unnamed = client.post("/api/theta/save").json()["name"]  # the time now
    listed = client.get("/api/theta").json()
    assert {f["name"] for f in listed["files"]} == {"theta_m3lb", unnamed}
    assert listed["links"][1]["elements"] == ["a[2,6]", "g[2]"]  # Eq 4.15, link 2

    reset = client.post("/api/theta/reset")
    assert reset.status_code == 200
    assert all(v == 0.0 for link in reset.json()["links"] for v in link["theta"])
    loaded = client.post("/api/theta/load", json={"name": "theta_m3lb"})
    assert loaded.status_code == 200, loaded.text
    assert [link["theta"] for link in loaded.json()["links"]] == learnt
    wait_sim_s(rt, 0.1)
    assert theta_of(client) == learnt  # and the controller runs on it
    assert rt.snapshot().control.faults == 0


def test_a_theta_file_of_another_plant_or_regressor_is_refused(kl, tmp_path: Path) -> None:
    rt, client = kl
    learnt = learn_something(rt, client)
    client.post("/api/theta/save", json={"name": "mine"})
    doc = json.loads((tmp_path / "mine.json").read_text())
    (tmp_path / "grubs.json").write_text(json.dumps({**doc, "plant": "grub"}))
    (tmp_path / "other-phi.json").write_text(json.dumps({**doc, "regressor": [["g[1]"]] * 4,
                                                         "theta": [[0.0]] * 4}))
    (tmp_path / "broken.json").write_text("{not json")
    client.post("/api/theta/reset")
    assert_refused(client.post("/api/theta/load", json={"name": "grubs"}), "grub", "king-louie")
    assert_refused(client.post("/api/theta/load", json={"name": "other-phi"}), "regressor")
    assert_refused(client.post("/api/theta/load", json={"name": "broken"}), "not a theta file")
    assert all(v == 0.0 for link in theta_of(client) for v in link)  # untouched by every refusal
    ticks = rt.snapshot().control.ticks
    wait_sim_s(rt, 0.1)
    assert rt.snapshot().control.ticks > ticks and rt.snapshot().control.faults == 0
    assert client.post("/api/theta/load", json={"name": "mine.json"}).status_code == 200
    assert theta_of(client) == learnt


def test_theta_file_names_cannot_leave_the_theta_directory(tmp_path: Path) -> None:
    theta_dir = tmp_path / "theta"
    with SimRuntime("king-louie", controller="mrac-mpc", theta_dir=theta_dir) as rt, \
            TestClient(create_app(rt, None)) as client:
        ticking(rt, "mrac-mpc")
        assert client.post("/api/theta/save", json={"name": "inside"}).status_code == 200
        (tmp_path / "outside.json").write_text((theta_dir / "inside.json").read_text())
        for name in ("../outside", "/etc/passwd", "..", "a/b", ".hidden", "..\\outside", "x" * 200):
            assert_refused(client.post("/api/theta/load", json={"name": name}), "name")
            assert_refused(client.post("/api/theta/save", json={"name": name}), "name")
        missing = client.post("/api/theta/load", json={"name": "nowhere"})
        assert missing.status_code == 404, missing.text
        assert "inside" in missing.json()["detail"]  # says which ones there are
        assert sorted(p.name for p in tmp_path.iterdir()) == ["outside.json", "theta"]  # nothing written outside
        assert [f["name"] for f in client.get("/api/theta").json()["files"]] == ["inside"]
        assert rt.snapshot().control.faults == 0


# -- payload --------------------------------------------------------------------------


def test_payload_buttons_attach_pounds_and_refuse_more_than_the_plant_carries(kl) -> None:
    rt, client = kl
    response = client.put("/api/payload", json={"lb": 1})
    assert response.status_code == 200, response.text
    assert response.json() == {"payload_kg": pytest.approx(LB_KG), "payload_lb": pytest.approx(1.0)}
    assert client.get("/api/state").json()["payload_kg"] == pytest.approx(LB_KG)
    assert_refused(client.put("/api/payload", json={"lb": 5}), "5 lb", "maximum", "3.00 lb")
    assert_refused(client.put("/api/payload", json={"lb": 1, "kg": 1}), "kg", "lb")
    assert client.get("/api/state").json()["payload_kg"] == pytest.approx(LB_KG)  # kept
    assert client.put("/api/payload", json={"lb": 0}).json()["payload_kg"] == 0.0
    assert rt.snapshot().control.faults == 0 and np.isfinite(rt.snapshot().measurement.q_rad).all()
