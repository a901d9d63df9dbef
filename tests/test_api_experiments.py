"""Headless experiments launched over HTTP (issue 5, operator page): /api/experiments.

Each experiment is a real `softarm experiment` child process, shortened with overrides.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, wait_until

from console.app import create_app
from console.runtime import Runtime

SHORT = {"set": ["duration_s=1"]}


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    runtime = Runtime("king-louie", warm_up=False, recordings_dir=tmp_path)
    app = create_app(runtime, None)
    with TestClient(app) as c:
        yield c
    app.state.experiments.close()


def wait_done(client: TestClient, job_id: int) -> dict:
    return wait_until(
        lambda: (j := client.get(f"/api/experiments/jobs/{job_id}").json())["state"] != "running" and j,
        "the experiment to finish", timeout_s=240,
    )


def test_an_experiment_runs_in_its_own_process_and_its_table_and_metrics_come_back(client, tmp_path) -> None:
    assert "king-louie-steps" in client.get("/api/experiments").json()
    started = client.post("/api/experiments/king-louie-steps", json=SHORT)
    assert started.status_code == 202, started.text
    job = started.json()
    assert job["state"] == "running" and job["overrides"] == ["duration_s=1"]
    done = wait_done(client, job["id"])
    assert done["state"] == "done" and done["returncode"] == 0, done
    assert done["progress_percent"] == 100
    assert "CT-MPC" in done["table"] and "RMS" in done["table"]
    out = Path(done["out_dir"])
    assert out.parent == tmp_path / "experiments" / "king-louie-steps"  # a folder of its own (issue 12)
    assert done["metrics"] == json.loads((out / "metrics.json").read_text())
    assert [j["id"] for j in client.get("/api/experiments/jobs").json()] == [job["id"]]


def test_bad_requests_are_refused_before_any_process_starts(client) -> None:
    unknown = client.post("/api/experiments/juggling")
    assert unknown.status_code == 404 and "king-louie-steps" in unknown.json()["detail"]
    bad = client.post("/api/experiments/king-louie-steps", json={"set": ["duration_s=-3"]})
    assert bad.status_code == 422, bad.text
    assert isinstance(bad.json()["detail"], str) and "duration_s" in bad.json()["detail"]
    typo = client.post("/api/experiments/king-louie-steps", json={"sett": []})
    assert typo.status_code == 422
    assert client.get("/api/experiments/jobs").json() == []
    assert client.get("/api/experiments/jobs/7").status_code == 404


def test_one_experiment_at_a_time_and_a_running_one_can_be_cancelled(client) -> None:
    long = client.post("/api/experiments/king-louie-steps").json()  # the full 24 s run
    second = client.post("/api/experiments/grub-mrac", json=SHORT)
    assert second.status_code == 409 and "king-louie-steps" in second.json()["detail"]
    cancelled = client.delete(f"/api/experiments/jobs/{long['id']}").json()
    assert cancelled["state"] == "cancelled"
    assert cancelled["returncode"] is not None  # the process is gone
    assert client.post("/api/experiments/grub-mrac", json=SHORT).status_code == 202
