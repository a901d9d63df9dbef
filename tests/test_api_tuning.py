"""Gain-tuning studies launched over HTTP (issue 7, item 5): /api/tuning.

Each study is a real `softarm tune` child process of a shipped space, kept short (3 trials, one
worker); its best preset is then loaded into a running console.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, wait_until

from console.app import create_app
from console.presets import PresetStore
from console.runtime import Runtime

STUDY_TIMEOUT_S = 240  # 3 trials and the two full runs of the report; ~15 s idle, far more on a loaded machine
TOKEN = "tuning-test-token-0123456789"


@pytest.fixture
def console(tmp_path: Path) -> Iterator[tuple[Runtime, TestClient]]:
    """A running King Louie console; recordings (and so recordings/tuning) and presets in tmp_path."""
    with SimRuntime("king-louie", warm_up=False, recordings_dir=tmp_path) as rt:
        app = create_app(rt, None, presets=PresetStore(tmp_path / "presets"))
        with TestClient(app) as client:
            yield rt, client
        app.state.tuning.close()


def wait_finished(client: TestClient, study_id: int, timeout_s: float = STUDY_TIMEOUT_S) -> dict:
    return wait_until(
        lambda: (s := client.get(f"/api/tuning/{study_id}").json())["state"] not in ("running", "reporting") and s,
        "the study to finish", timeout_s=timeout_s, poll_s=0.5,
    )


def test_the_shipped_spaces_are_listed(console) -> None:
    _rt, client = console
    spaces = {s["name"]: s for s in client.get("/api/tuning/spaces").json()}
    assert {"king-louie-steps", "king-louie-mrac"} <= set(spaces)
    assert spaces["king-louie-steps"]["experiment"] == "king-louie-steps"
    assert Path(spaces["king-louie-steps"]["path"]).is_file()


def test_bad_requests_are_refused_before_any_process_starts(console, tmp_path: Path) -> None:
    _rt, client = console
    too_many_workers = (os.cpu_count() or 1) + 1
    for body, word in [({"space": "juggling"}, "king-louie-steps"), ({"space": "../king-louie-steps"}, "space"),
                       ({"space": "king-louie-steps", "trials": 0}, "trials"),
                       ({"space": "king-louie-steps", "trials": 501}, "trials"),
                       ({"space": "king-louie-steps", "trials": 2.5}, "trials"),
                       ({"space": "king-louie-steps", "workers": 0}, "workers"),
                       ({"space": "king-louie-steps", "workers": too_many_workers}, "workers"),
                       ({"space": "king-louie-steps", "sampler": "grid"}, "sampler"), ({}, "space")]:
        response = client.post("/api/tuning", json=body)
        assert response.status_code == 422, (body, response.text)
        assert isinstance(response.json()["detail"], str) and word in response.json()["detail"], response.text
    for raw in ('{"space": "king-louie-steps", "trials": NaN}', '{"space": "king-louie-steps", "workers": Infinity}'):
        response = client.post("/api/tuning", content=raw, headers={"content-type": "application/json"})
        assert response.status_code == 422, (raw, response.text)
    assert client.get("/api/tuning").json() == []
    assert not (tmp_path / "tuning").exists()
    assert client.get("/api/tuning/1").status_code == 404
    assert client.post("/api/tuning/1/stop").status_code == 404
    assert client.post("/api/tuning/1/load-best").status_code == 404


def test_a_study_runs_to_done_and_its_best_preset_loads_into_the_running_controller(console, tmp_path: Path) -> None:
    rt, client = console
    odd = {"alpha": [3.0, 3.0, 3.0, 3.0], "beta": [0.2, 0.2, 0.2, 0.2]}
    assert client.patch("/api/gains", json=odd).status_code == 200  # away from the defaults (trial 0)

    started = client.post("/api/tuning", json={"space": "king-louie-steps", "trials": 3, "workers": 1})
    assert started.status_code == 202, started.text
    study = started.json()
    assert study["id"] == 1 and study["state"] == "running" and study["trials_total"] == 3
    assert study["preset_name"] == "tuned-king-louie-steps-1" and not study["best_preset"]
    assert Path(study["out_dir"]) == tmp_path / "tuning" / "1"
    second = client.post("/api/tuning", json={"space": "king-louie-mrac", "trials": 2, "workers": 1})
    assert second.status_code == 409 and "king-louie-steps" in second.json()["detail"]
    early = client.post("/api/tuning/1/load-best")  # its trials have only just begun
    assert early.status_code == 409 and "no best preset yet" in early.json()["detail"]

    done = wait_finished(client, 1)
    assert done["state"] == "done" and done["returncode"] == 0, done
    assert done["trials_done"] == 3 and done["trials_failed"] == 0
    assert done["defaults"]["trial"] == 0 and done["best"]["value"] <= done["defaults"]["value"]
    assert done["best"]["params"] and done["best_preset"] and done["error"] is None
    assert set(done["comparison"]) == {"2", "3", "4"}  # King Louie's tuned links
    assert set(done["comparison"]["2"]["rms_error_deg"]) == {"defaults", "best"}
    assert [s["id"] for s in client.get("/api/tuning").json()] == [1]

    loaded = client.post("/api/tuning/1/load-best")
    assert loaded.status_code == 200, loaded.text
    assert loaded.json()["preset"] == "tuned-king-louie-steps-1" and loaded.json()["plant"] == "king-louie"
    preset = tomllib.loads((tmp_path / "tuning" / "1" / "best-preset.toml").read_text())
    assert client.get("/api/gains").json() == preset["weights"]
    assert preset["weights"]["alpha"] != odd["alpha"]
    assert rt.controller == preset["controller"]
    saved = client.get("/api/presets/tuned-king-louie-steps-1")
    assert saved.status_code == 200 and saved.json()["weights"] == preset["weights"]

    # a Grub console on the same recordings folder lists the study (an earlier server's) but refuses its preset
    with SimRuntime("grub", controller="ct-mpc", warm_up=False, recordings_dir=tmp_path, record=False) as grub:
        grub_store = PresetStore(tmp_path / "grub-presets")
        grub_app = create_app(grub, None, presets=grub_store)
        with TestClient(grub_app) as grub_client:
            assert grub_client.get("/api/tuning/1").json()["state"] == "done"
            weights = grub_client.get("/api/gains").json()
            refused = grub_client.post("/api/tuning/1/load-best")
            assert refused.status_code == 422, refused.text
            assert "king-louie" in refused.json()["detail"] and "grub" in refused.json()["detail"]
            assert grub_client.get("/api/gains").json() == weights  # nothing changed
            assert grub_store.names() == []  # nor kept
            started = grub_client.post("/api/tuning", json={"space": "king-louie-steps", "trials": 1, "workers": 1})
            assert started.status_code == 202 and started.json()["id"] == 2  # never into study 1's folder
            grub_client.post("/api/tuning/2/stop")
        grub_app.state.tuning.close()


def test_a_running_study_can_be_stopped_and_is_then_interrupted(console, tmp_path: Path) -> None:
    _rt, client = console
    study = client.post("/api/tuning", json={"space": "king-louie-steps", "trials": 200, "workers": 1}).json()
    wait_until(lambda: client.get(f"/api/tuning/{study['id']}").json()["trials_done"] >= 1, "a first trial",
               timeout_s=120, poll_s=0.5)
    stopped = client.post(f"/api/tuning/{study['id']}/stop")
    assert stopped.status_code == 200 and stopped.json()["stop_requested"]
    ended = wait_finished(client, study["id"], timeout_s=120)
    assert ended["state"] == "interrupted", ended
    assert 1 <= ended["trials_done"] < 200 and ended["error"] is None
    assert (tmp_path / "tuning" / str(study["id"]) / "study.db").is_file()  # resumable
    assert client.post(f"/api/tuning/{study['id']}/load-best").status_code == 409
    assert client.post(f"/api/tuning/{study['id']}/stop").json()["state"] == "interrupted"  # left as it is


def test_starting_and_stopping_need_the_operator_token(tmp_path: Path) -> None:
    with SimRuntime("king-louie", warm_up=False, recordings_dir=tmp_path, record=False) as rt:
        app = create_app(rt, None, token=TOKEN, presets=PresetStore(tmp_path / "presets"))
        with TestClient(app) as client:
            body = {"space": "king-louie-steps", "trials": 1, "workers": 1}
            assert client.post("/api/tuning", json=body).status_code == 401
            assert client.post("/api/tuning/1/stop").status_code == 401
            assert client.post("/api/tuning/1/load-best").status_code == 401
            assert client.get("/api/tuning/spaces").status_code == 200  # reading stays open
            assert client.get("/api/tuning").json() == []
        app.state.tuning.close()
