"""The loop survives its own exceptions, and the REST e-stop never waits behind other requests.

Real-time runtimes of the simulated Grub behind FastAPI; waits are on conditions with
generous wall-clock deadlines, never on a sleep's length.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from conftest import SimRuntime, free_port, wait_until

from console.app import create_app
from console.runtime import Runtime
from plant.simulator import SimulatedPlant


class FaultyPlant:
    """The simulated Grub whose physics step raises once ``armed`` is set (a numerical blow-up,
    a driver bug): every attribute but ``step`` is the real plant's."""

    def __init__(self, name: str) -> None:
        self._plant = SimulatedPlant.create(name, payload_kg=0.0, seed=0)
        self.armed = threading.Event()

    def step(self) -> None:
        if self.armed.is_set():
            raise ZeroDivisionError("the plant's integrator blew up")
        self._plant.step()

    def __getattr__(self, name: str):
        return getattr(self._plant, name)


@pytest.fixture
def faulty() -> Iterator[tuple[Runtime, FaultyPlant, TestClient]]:
    plants: list[FaultyPlant] = []

    def build(name: str) -> FaultyPlant:
        plants.append(FaultyPlant(name))
        return plants[-1]

    with SimRuntime("grub", controller="ct-mpc", plant_factory=build, warm_up=False) as rt, \
            TestClient(create_app(rt, None)) as client:
        wait_until(lambda: rt.snapshot().control.ticks > 10, "the controller to run")
        yield rt, plants[-1], client


def test_an_exception_in_the_loop_vents_and_latches_and_the_estop_keeps_answering(faulty) -> None:
    rt, plant, client = faulty
    u = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 20, "hold_s": 30}).json()
    assert u["running"]
    wait_until(lambda: np.any(rt.command > 1.0), "the chambers to be commanded")
    plant.armed.set()  # from now on every iteration raises

    status = wait_until(lambda: (s := client.get("/api/estop").json())["engaged"] and s, "the latch")
    assert "control loop fault" in status["reason"] and "ZeroDivisionError" in status["reason"]
    assert rt.running  # the loop thread lives on
    assert np.all(rt.command == 0.0)  # the safe state: every chamber vented
    health = client.get("/api/health").json()
    assert health["estop"] and "blew up" in health["loop_fault"] and health["loop_faults"] >= 1
    assert client.get("/api/state").json()["u"] == [0.0, 0.0]
    # the e-stop routes answer, never a 500, while every iteration still raises
    assert client.post("/api/estop", json={"reason": "operator"}).status_code == 200
    assert client.post("/api/estop/clear").status_code == 200
    again = wait_until(lambda: (s := client.get("/api/estop").json())["engaged"] and s, "the latch again")
    assert "control loop fault" in again["reason"]  # the fault persists: it latches again at once
    assert np.all(rt.command == 0.0)

    plant.armed.clear()  # the cause is gone: clearing now resumes control
    assert client.post("/api/estop/clear").json()["engaged"] is False
    faults = client.get("/api/health").json()["loop_faults"]
    wait_until(lambda: rt.snapshot().control.ticks > 20, "control to resume")
    assert not client.get("/api/estop").json()["engaged"]
    assert client.get("/api/health").json()["loop_faults"] == faults


def test_the_rest_estop_does_not_wait_behind_slow_requests(tmp_path) -> None:
    """60 reads that hold every worker thread of the server (the API's sync routes run in a
    pool of 40): the e-stop still engages and answers at once, while all 60 are in flight."""
    with SimRuntime("grub", controller="ct-mpc", warm_up=False) as rt:
        app = create_app(rt, None)
        release = threading.Event()

        @app.get("/slow-read")
        def slow_read() -> dict:
            release.wait(60.0)
            return {"ok": True}

        port = free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                               lifespan="off"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        wait_until(lambda: server.started, "the server")

        async def scenario() -> tuple[int, int, dict]:
            limits = httpx.Limits(max_connections=100)
            async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=90.0, limits=limits) as client:
                reads = [asyncio.create_task(client.get("/slow-read")) for _ in range(60)]
                await asyncio.sleep(0.5)  # let them all reach the server
                response = await asyncio.wait_for(client.post("/api/estop", json={"reason": "test"}), timeout=30.0)
                in_flight = sum(not r.done() for r in reads)
                release.set()
                await asyncio.gather(*reads)
                return response.status_code, in_flight, response.json()

        try:
            status, in_flight, body = asyncio.run(scenario())
        finally:
            release.set()
            server.should_exit = True
            thread.join(timeout=10.0)
        assert status == 200 and body["engaged"] and body["reason"] == "test"
        assert in_flight == 60  # it answered while every slow read was still being served
        assert rt.estop_status().engaged and np.all(rt.command == 0.0)
