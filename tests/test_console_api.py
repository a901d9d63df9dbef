"""The console's REST API against a real-time runtime of the real simulated plants.

Each test drives a running :class:`console.runtime.Runtime` through FastAPI's
TestClient. Waits are on *simulated* time (with a generous wall-clock deadline),
never on how fast the loop runs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import assert_refused

from console.app import create_app
from console.runtime import Runtime

VISER_URL = "http://127.0.0.1:8080"
JSON = {"content-type": "application/json"}


@pytest.fixture
def runtime() -> Iterator[Runtime]:
    """King Louie in open loop: the inputs are the operator's (see test_console_control.py for closed loop)."""
    with Runtime("king-louie", controller="open-loop") as rt:
        yield rt


@pytest.fixture
def client(runtime: Runtime) -> Iterator[TestClient]:
    with TestClient(create_app(runtime, VISER_URL)) as c:
        yield c


def sim_time(client: TestClient) -> float:
    return client.get("/api/state").json()["t_s"]


def wait_sim_time(client: TestClient, duration_s: float, deadline_s: float = 30.0) -> dict:
    """Wait until the simulation has advanced ``duration_s``; return /api/state then."""
    start = sim_time(client)
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        state = client.get("/api/state").json()
        if state["t_s"] >= start + duration_s:
            return state
        time.sleep(0.02)
    pytest.fail(f"simulated time did not advance {duration_s} s within {deadline_s} s of wall time")


def test_health_reports_plant_rate_and_viewer(client: TestClient) -> None:
    wait_sim_time(client, 0.2)
    health = client.get("/api/health").json()
    assert health["status"] == "ok"
    assert health["plant"] == "king-louie"
    assert health["viser_url"] == VISER_URL
    assert health["t_s"] > 0.0
    assert health["loop_rate_hz"] > 0.0
    assert health["real_time_factor"] > 0.0


def test_state_describes_the_arm_at_rest(client: TestClient) -> None:
    state = client.get("/api/state").json()
    assert state["plant"] == "king-louie"
    assert len(state["q_rad"]) == len(state["qd_rad_s"]) == 4
    assert len(state["p_plus_kpa"]) == len(state["p_minus_kpa"]) == 4
    assert len(state["u"]) == 8
    assert state["payload_kg"] == 0.0
    assert state["faults"] == []
    assert np.allclose(state["q_rad"], 0.0, atol=1e-6)


def test_plants_lists_the_three_plants(client: TestClient) -> None:
    assert client.get("/api/plants").json() == ["grub", "king-louie", "baxter"]
    info = client.get("/api/plant").json()
    assert info["name"] == "king-louie"
    assert info["input_kind"] == "pressure"
    assert len(info["u_max"]) == 8


def test_unknown_plant_is_refused_and_the_old_one_keeps_running(client: TestClient) -> None:
    before = sim_time(client)
    detail = assert_refused(client.put("/api/plant", json={"name": "pr2"}), "pr2")
    assert "king-louie" in detail  # lists the valid names
    state = wait_sim_time(client, 0.1)
    assert state["plant"] == "king-louie"
    assert state["t_s"] > before


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ('{"kg": -1.0}', ["kg", "0"]),
        ('{"kg": NaN}', ["kg", "finite"]),
        ('{"kg": Infinity}', ["kg", "finite"]),
        ('{"kg": 50.0}', ["50", "maximum"]),
        ('{"kg": "heavy"}', ["kg"]),
    ],
)
def test_bad_payload_is_refused(client: TestClient, body: str, words: list[str]) -> None:
    assert_refused(client.put("/api/payload", content=body, headers=JSON), *words)
    assert client.get("/api/state").json()["payload_kg"] == 0.0


def test_payload_attaches_and_detaches(client: TestClient) -> None:
    response = client.put("/api/payload", json={"kg": 1.0})
    assert response.status_code == 200, response.text
    assert client.get("/api/state").json()["payload_kg"] == pytest.approx(1.0)
    assert client.put("/api/payload", json={"kg": 0}).status_code == 200
    assert client.get("/api/state").json()["payload_kg"] == 0.0


@pytest.mark.parametrize(
    ("u_text", "words"),
    [
        ("[NaN, 35, 35, 35, 35, 35, 35, 35]", ["u[0]", "finite"]),
        ("[35, 35, Infinity, 35, 35, 35, 35, 35]", ["u[2]", "finite"]),
        ("[35, 35, 35, -Infinity, 35, 35, 35, 35]", ["u[3]", "finite"]),
        ("[35, 35, 35, 35, 35, 200, 35, 35]", ["u[5]", "137.9", "kPa"]),
        ("[35, -5, 35, 35, 35, 35, 35, 35]", ["u[1]", "below", "0"]),
        ("[35, 35, 35]", ["3", "8"]),
        ("[]", ["0", "8"]),
        ('"35"', ["u"]),
    ],
)
def test_bad_command_is_refused_and_the_sim_goes_on(
    client: TestClient, u_text: str, words: list[str]
) -> None:
    before = client.get("/api/state").json()
    response = client.put("/api/command", content=f'{{"u": {u_text}}}', headers=JSON)
    assert_refused(response, *words)
    after = wait_sim_time(client, 0.1)
    assert after["u"] == before["u"]  # the previous input is still held
    assert all(q is not None and math.isfinite(q) for q in after["q_rad"])
    assert np.allclose(after["q_rad"], 0.0, atol=1e-6)  # still at rest
    assert client.get("/api/health").json()["status"] == "ok"


def test_chamber_pressure_moves_the_joint(client: TestClient) -> None:
    u = [35.0] * 8
    u[0], u[4] = 137.9, 0.0  # joint 1: p+ full, p- vented
    response = client.put("/api/command", json={"u": u})
    assert response.status_code == 200, response.text
    assert response.json()["u"] == pytest.approx(u)
    state = wait_sim_time(client, 1.0)
    assert state["u"] == pytest.approx(u)
    assert math.degrees(abs(state["q_rad"][0])) > 5.0
    assert state["p_plus_kpa"][0] > 60.0


def test_reset_returns_the_arm_to_rest(client: TestClient) -> None:
    u = [35.0] * 8
    u[1], u[5] = 100.0, 0.0
    client.put("/api/command", json={"u": u})
    wait_sim_time(client, 0.5)
    state = client.post("/api/reset").json()
    assert state["t_s"] < 0.5
    assert state["u"] == [35.0] * 8
    assert np.allclose(state["q_rad"], 0.0, atol=1e-6)


def test_switching_plant_runs_the_new_plant(client: TestClient) -> None:
    response = client.put("/api/plant", json={"name": "grub"})
    assert response.status_code == 200, response.text
    assert response.json()["name"] == "grub"
    state = wait_sim_time(client, 0.2)
    assert state["plant"] == "grub"
    assert len(state["q_rad"]) == 1 and len(state["u"]) == 2
    assert client.get("/api/health").json()["plant"] == "grub"
    # A king-louie-sized command no longer fits.
    assert_refused(client.put("/api/command", json={"u": [35.0] * 8}), "8", "2")


def test_baxter_follows_a_joint_angle_command(client: TestClient) -> None:
    info = client.put("/api/plant", json={"name": "baxter"}).json()
    assert info["input_kind"] == "joint_angle"
    u = [0.0] * 7
    u[3] = 0.8  # right_e1 (elbow), rad
    assert client.put("/api/command", json={"u": u}).status_code == 200
    state = wait_sim_time(client, 1.5)
    assert state["p_plus_kpa"] == [] and state["p_minus_kpa"] == []
    assert math.degrees(state["q_rad"][3]) > 5.0
    # Out of the joint's range: refused with the limit in the message.
    u[3] = 4.0
    assert_refused(client.put("/api/command", json={"u": u}), "u[3]", "2.618", "rad")


def test_operator_page_and_api_docs_are_served(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200
    assert "text/html" in page.headers["content-type"]
    assert "<iframe" in page.text and "/web/app.js" in page.text
    assert client.get("/web/app.js").status_code == 200
    assert client.get("/web/style.css").status_code == 200
    assert client.get("/web/__init__.py").status_code == 404
    schema = client.get("/openapi.json").json()
    assert schema["openapi"].startswith("3.")
    for path in ("/api/health", "/api/state", "/api/plant", "/api/payload", "/api/command"):
        assert path in schema["paths"]
    docs = client.get("/docs")
    assert docs.status_code == 200
    # the docs page works offline: its script and style come from this server, not a CDN
    assert "/docs-static/swagger-ui-bundle.js" in docs.text and "cdn" not in docs.text.lower()
    assert client.get("/docs-static/swagger-ui-bundle.js").status_code == 200
    assert client.get("/docs-static/swagger-ui.css").status_code == 200


def test_history_holds_recent_angles_in_time_order(runtime: Runtime) -> None:
    deadline = time.monotonic() + 30.0
    while runtime.snapshot().measurement.t_s < 0.3 and time.monotonic() < deadline:
        time.sleep(0.02)
    history = runtime.history()
    assert len(history.t_s) >= 10
    assert history.q_rad.shape == (len(history.t_s), 4)
    assert np.all(np.diff(history.t_s) > 0)
