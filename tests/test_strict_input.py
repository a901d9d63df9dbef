"""Strict input everywhere (issue 12): no boolean or string is a number, sizes are bounded,
runs started from the API are bounded and keep their own folders, and a refused payload
states its limit exactly.

Every refusal is a 422 with ``{"detail": "<one string>"}`` naming the field (and the joint or
element) and leaves the console as it was. The experiment and tuning children are stand-ins
here (a few lines of Python that write what the real CLI writes), so that the folders and the
bounds are checked without simulating anything.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import HTTPException
from fastapi.testclient import TestClient

from conftest import SimRuntime, assert_refused, wait_until

import console.app
from console.api_experiments import ExperimentJobs
from console.api_tuning import TuningJobs
from console.app import create_app
from console.control import patch_adaptive_gains, patch_weights
from console.experiments.schema import ExperimentError, apply_overrides, load_experiment
from console.goal import build_sine, build_steps, parse_goal_text
from console.presets import PresetStore
from console.runtime import Runtime
from console.telemetry import parse_rate_hz
from controllers.adaptive import AdaptiveGains
from controllers.gains import PressureMPCWeights
from controllers.goals import GoalScriptError, parse_goal_script
from plant import LB_KG
from plant.model import validate_payload

JSON = {"content-type": "application/json"}
KL_JOINTS = ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")
GRUB_MAX_KG = 3 * LB_KG  # 1.36077711 kg, the thesis's 3 lb

# Stand-ins for `softarm experiment NAME --out DIR --set K=V ...` and `softarm tune SPACE ... --out DIR`:
# they write what the real ones write (metrics.json / tune.json), naming the overrides they ran with.
_FAKE_EXPERIMENT = """
import json, pathlib, sys
args = sys.argv[1:]
out = pathlib.Path(args[args.index("--out") + 1]); out.mkdir(parents=True, exist_ok=True)
sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
(out / "metrics.json").write_text(json.dumps({"experiment": args[0], "plant": "king-louie", "runs": [],
                                              "overrides": sets}))
print("CT-MPC  RMS 1.0")
"""
_FAKE_TUNE = """
import json, pathlib, sys
args = sys.argv[1:]
out = pathlib.Path(args[args.index("--out") + 1]); out.mkdir(parents=True, exist_ok=True)
(out / "tune.json").write_text(json.dumps({"experiment": args[0], "state": "done", "trials_total": 1,
                                           "trials_done": 1, "trials_failed": 0, "workers": 1}))
"""
FAKE_EXPERIMENT = [sys.executable, "-c", _FAKE_EXPERIMENT]
FAKE_TUNE = [sys.executable, "-c", _FAKE_TUNE]


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[tuple[Runtime, TestClient, Path]]:
    """King Louie in open loop, its experiments and tuning studies run by the stand-ins."""
    tmp = tmp_path_factory.mktemp("strict")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(console.app, "ExperimentJobs", functools.partial(ExperimentJobs, command=FAKE_EXPERIMENT))
        mp.setattr(console.app, "TuningJobs", functools.partial(TuningJobs, command=FAKE_TUNE))
        with SimRuntime("king-louie", controller="open-loop", warm_up=False, recordings_dir=tmp,
                     theta_dir=tmp / "theta") as rt:
            app = create_app(rt, None, presets=PresetStore(tmp / "presets"))
            with TestClient(app) as client:
                yield rt, client, tmp
            app.state.experiments.close()
            app.state.tuning.close()


def _unchanged(rt: Runtime, client: TestClient):
    """What a refused request must leave as it was."""
    return (client.get("/api/gains").json(), client.get("/api/adaptive/gains").json(),
            client.get("/api/goal").json()["kind"], rt.snapshot().payload_kg, client.get("/api/state").json()["u"],
            client.get("/api/experiments/jobs").json(), client.get("/api/tuning").json())


# -- 1. no boolean or string is taken as a number -----------------------------------------------------

NOT_NUMBERS = [
    ("PUT", "/api/payload", {"kg": True}, ["kg", "true", "number"]),
    ("PUT", "/api/payload", {"kg": "1"}, ["kg", '"1"', "number"]),
    ("PUT", "/api/payload", {"lb": False}, ["lb", "false", "number"]),
    ("PATCH", "/api/gains", {"alpha": False}, ["alpha", "false"]),
    ("PATCH", "/api/gains", {"alpha": [True, 10, 10, 10]}, ["alpha[0]", "kl_shoulder_abduction", "true", "number"]),
    ("PATCH", "/api/gains", {"beta": [0.7, 0.7, "0.7", 0.7]}, ["beta[2]", "kl_elbow", "number"]),
    ("PATCH", "/api/gains", {"gamma": "0"}, ["gamma"]),
    ("PATCH", "/api/adaptive/gains", {"alpha_ref": [True, 2, 2, 2]}, ["alpha_ref[0]", "link 1", "true", "number"]),
    ("PATCH", "/api/adaptive/gains", {"sigma": [0.1, [False, 0.1], 0.1, 0.1]},
     ["sigma[1][0]", "link 2", "kl_shoulder_flexion", "false", "number"]),
    ("PATCH", "/api/adaptive/gains", {"forgetting": "0.99"}, ["forgetting", "number"]),
    ("PUT", "/api/command", {"u": [35, 35, 35, 35, 35, 35, 35, True]}, ["u[7]", "true", "number"]),
    ("PUT", "/api/goal", {"kind": "steps", "amplitude_deg": True}, ["amplitude_deg", "true", "number"]),
    ("PUT", "/api/goal", {"kind": "steps", "hold_s": "4"}, ["hold_s", "number"]),
    ("PUT", "/api/goal", {"kind": "sine", "offset_deg": [0, True, 0, 0]}, ["offset_deg[1]", "true", "number"]),
    ("PUT", "/api/goal", {"kind": "steps", "joints": [True]}, ["joints[0]", "true"]),
    ("PUT", "/api/goal", {"kind": "steps", "repeat": 1}, ["repeat", "true or false"]),
    ("PUT", "/api/goal", {"kind": "steps", "repeat": "yes"}, ["repeat", "true or false"]),
    ("POST", "/api/goal/demos/pick-and-place", {"repeat": 0}, ["repeat", "true or false"]),
    ("POST", "/api/tuning", {"space": "king-louie-steps", "trials": True}, ["trials", "true", "integer"]),
    ("POST", "/api/tuning", {"space": "king-louie-steps", "trials": 3.0}, ["trials", "integer"]),
    ("POST", "/api/tuning", {"space": "king-louie-steps", "workers": "1"}, ["workers", "integer"]),
    ("POST", "/api/experiments/king-louie-steps", {"set": ["duration_s=true"]}, ["duration_s", "number"]),
    ("POST", "/api/experiments/king-louie-steps", {"set": ["seed=false"]}, ["seed", "integer"]),
    ("GET", "/api/loop?histograms=1", None, ["histograms", "true or false"]),
]


@pytest.mark.parametrize(("method", "path", "body", "words"), NOT_NUMBERS,
                         ids=[f"{m} {p} {json.dumps(b)}" for m, p, b, _w in NOT_NUMBERS])
def test_no_boolean_or_string_is_taken_as_a_number(served, method, path, body, words) -> None:
    rt, client, _tmp = served
    before = _unchanged(rt, client)
    response = client.request(method, path, json=body) if body is not None else client.request(method, path)
    assert_refused(response, *words)
    assert _unchanged(rt, client) == before


def test_numbers_in_every_json_form_are_still_accepted(served) -> None:
    _rt, client, _tmp = served
    try:
        assert client.patch("/api/gains", json={"alpha": [10, 12.5, 10, 1e1]}).json()["alpha"] == [10, 12.5, 10, 10]
        assert client.put("/api/payload", json={"lb": 1}).json()["payload_kg"] == pytest.approx(LB_KG)
        assert client.patch("/api/adaptive/gains", json={"alpha_ref": 3}).json()["alpha_ref"] == [3.0] * 4
        goal = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 5, "hold_s": 2,
                                             "joints": [1, "kl_elbow"], "repeat": False})
        assert goal.status_code == 200 and goal.json()["repeat"] is False, goal.text
        assert client.get("/api/loop?histograms=true").status_code == 200
    finally:
        client.post("/api/gains/reset")
        client.put("/api/payload", json={"kg": 0})
        client.delete("/api/goal")


def test_the_gain_schemas_refuse_booleans_and_strings_for_every_caller() -> None:
    """The viser sliders and presets go through the same functions as the API."""
    weights = PressureMPCWeights(alpha=(10,) * 4, beta=(0.7,) * 4, gamma=(5e-5,) * 4, p_target_kpa=(35,) * 4)
    with pytest.raises(ValueError, match=r"alpha\[1\] \(J2 kl_shoulder_flexion\) = true: must be a number"):
        patch_weights(weights, {"alpha": [10, True, 10, 10]}, KL_JOINTS)
    with pytest.raises(ValueError, match=r"p_target_kpa\[0\] \(J1 kl_shoulder_abduction\) = \"35\": must be a number"):
        patch_weights(weights, {"p_target_kpa": ["35", 35, 35, 35]}, KL_JOINTS)
    with pytest.raises(ValueError, match="beta"):
        patch_weights(weights, {"beta": False}, KL_JOINTS)
    with pytest.raises(ValueError):
        PressureMPCWeights(alpha=(True,), beta=(0.7,), gamma=(0.0,), p_target_kpa=(35.0,))
    layout = (("a",), ("b", "c"))
    gains = AdaptiveGains(alpha_ref=(2, 2), gamma=((1,), (1, 1)), sigma=((0.1,), (0.1, 0.1)))
    with pytest.raises(ValueError, match=r"gamma\[1\]\[1\] \(link 2 j2, element c\) = true: must be a number"):
        patch_adaptive_gains(gains, {"gamma": [1, [1, True]]}, ("j1", "j2"), layout)
    with pytest.raises(ValueError, match="deadband_deg"):
        patch_adaptive_gains(gains, {"deadband_deg": True}, ("j1", "j2"), layout)
    with pytest.raises(ValueError):
        AdaptiveGains(alpha_ref=(True, 2.0), gamma=((1.0,), (1.0, 1.0)), sigma=((0.1,), (0.1, 0.1)))


def test_experiment_files_and_overrides_refuse_booleans_and_strings_for_numbers() -> None:
    for override, key in [("duration_s=true", "duration_s"), ("rate_hz=\"300\"", "rate_hz"),
                          ("seed=true", "seed"), ("goal.n_steps=2.0", "goal.n_steps")]:
        with pytest.raises(ExperimentError, match=key):
            load_experiment("king-louie-steps", [override])
    assert load_experiment("king-louie-steps", ["duration_s=8", "goal.hold_s=2"]).duration_s == 8.0


@pytest.mark.parametrize("text", ["true", "1_0", "\u0663\u0660", " 30", "0x1e", "30hz", "nan", "inf"])
def test_a_telemetry_rate_must_be_a_plain_decimal_number(text: str) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        parse_rate_hz(text)
    assert parse_rate_hz("30") == 30.0 and parse_rate_hz("12.5") == 12.5 and parse_rate_hz(None) == 30.0


# -- 3. size limits --------------------------------------------------------------------------------------


def test_a_body_over_the_size_limit_is_refused_with_413_before_it_is_read(served) -> None:
    rt, client, _tmp = served
    before = _unchanged(rt, client)
    big = json.dumps({"text": "# " + "x" * 70_000})
    response = client.put("/api/goal", content=big, headers=JSON)
    assert response.status_code == 413, response.text
    assert set(response.json()) == {"detail"} and "65536 bytes" in response.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: the streamed body is counted
        yield b'{"text": "#'
        for _ in range(70):
            yield b"x" * 1000
        yield b'"}'

    streamed = client.put("/api/goal", content=chunks(), headers=JSON)
    assert streamed.status_code == 413, streamed.text
    assert "65536 bytes" in streamed.json()["detail"]
    small = client.put("/api/goal", content=b'{"kind": "steps", "hold_s": 0.001}', headers=JSON)
    assert small.status_code == 422  # under the limit: read and validated as usual
    assert _unchanged(rt, client) == before


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("step t=0s q=0,0,0,0\nstep t=0.001s q=0,1,0,0 deg\nend t=0.002s", ["0.5 s"]),
        ("step t=0s q=0,0,0,0\nstep t=0.001s q=0,1,0,0 deg", ["0.5 s"]),
        ("sine joints=2 amplitude=5deg period=0.001s\nend t=10s", ["line 1", "period", "0.5 s"]),
        ("# a note\n" * 1001 + "step t=0 q=0,0,0,0\nend t=1", ["1000 lines"]),
        ("# " + "x" * 33_000 + "\nstep t=0 q=0,0,0,0\nend t=1", ["32768 characters"]),
        ("step t=0 q=0,0,0,0\n" + "".join(f"grasp t={k / 10}s payload=1lb\nrelease t={k / 10 + 0.05}s\n"
                                           for k in range(11)) + "end t=2", ["line 22", "20 grasp and release"]),
    ],
)
def test_a_goal_script_cannot_flood_the_control_loop(served, text: str, words: list[str]) -> None:
    rt, client, _tmp = served
    with pytest.raises(GoalScriptError) as err:
        parse_goal_script(text, KL_JOINTS)
    for word in words:
        assert word in str(err.value)
    before = _unchanged(rt, client)
    assert_refused(client.put("/api/goal", json={"text": text, "repeat": True}), *words)
    assert _unchanged(rt, client) == before


def test_steps_and_sines_from_a_few_numbers_cannot_be_tiny(served) -> None:
    rt, client, _tmp = served
    info = rt.info
    with pytest.raises(ValueError, match=r"hold_s.*0\.25 s"):
        build_steps(info, 10.0, 0.001, (0,))
    with pytest.raises(ValueError, match=r"period_s.*0\.5 s"):
        build_sine(info, 10.0, 0.001, (0,))
    assert build_steps(info, 10.0, 0.25, (0,)).duration_s == 0.5  # the shortest cycle is allowed
    assert_refused(client.put("/api/goal", json={"kind": "steps", "hold_s": 0.001}), "hold_s", "0.25 s")
    assert_refused(client.put("/api/goal", json={"kind": "sine", "period_s": 1e-3}), "period_s", "0.5 s")
    assert client.get("/api/goal").json()["kind"] == "hold"


def test_experiment_overrides_are_limited_in_number_and_length(served) -> None:
    _rt, client, _tmp = served
    with pytest.raises(ExperimentError, match="at most 20"):
        apply_overrides({}, ["seed=1"] * 21)
    with pytest.raises(ExperimentError, match="200 characters"):
        apply_overrides({}, ["description=" + "x" * 300])
    assert_refused(client.post("/api/experiments/king-louie-steps", json={"set": ["seed=1"] * 21}), "set", "20")
    assert_refused(client.post("/api/experiments/king-louie-steps", json={"set": ["description=" + "x" * 300]}),
                   "set[0]", "200 characters")
    assert client.get("/api/experiments/jobs").json() == []


# -- 4. runs started from the API: bounded, and each in its own folder ---------------------------------------


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("duration_s=1e9", ["duration_s", "600 s"]),
        ("rate_hz=1e6", ["rate_hz", "1000 Hz"]),
        ("controllers.0.rate_hz=1e6", ["controllers.0.rate_hz", "1000 Hz"]),
        ("adaptation.warmup_s=1e9", ["adaptation.warmup_s", "600 s"]),
        ("tuning.duration_s=1e9", ["tuning.duration_s", "600 s"]),
        ("adaptation.theta_file=/etc/passwd", ["adaptation.theta_file", "no file"]),
    ],
)
def test_an_unbounded_experiment_from_the_api_is_refused_before_any_process_starts(served, override, words) -> None:
    _rt, client, _tmp = served
    jobs_before = client.get("/api/experiments/jobs").json()
    assert_refused(client.post("/api/experiments/king-louie-steps", json={"set": [override]}), *words)
    assert client.get("/api/experiments/jobs").json() == jobs_before
    load_experiment("king-louie-steps", [override])  # the command line stays unbounded


def _job_done(client: TestClient, job_id: int) -> dict:
    return wait_until(lambda: (j := client.get(f"/api/experiments/jobs/{job_id}").json())["state"] != "running" and j,
                      "the experiment job to finish", timeout_s=60)


def test_each_experiment_job_writes_and_reads_its_own_folder(served) -> None:
    _rt, client, tmp = served
    first = client.post("/api/experiments/king-louie-steps", json={"set": ["duration_s=1"]})
    assert first.status_code == 202, first.text
    first_done = _job_done(client, first.json()["id"])
    second = client.post("/api/experiments/king-louie-steps", json={"set": ["duration_s=2"]})
    assert second.status_code == 202, second.text
    second_done = _job_done(client, second.json()["id"])
    assert first_done["state"] == second_done["state"] == "done", (first_done, second_done)
    out_1, out_2 = Path(first_done["out_dir"]), Path(second_done["out_dir"])
    assert out_1 != out_2
    assert out_1.parent == out_2.parent == tmp / "experiments" / "king-louie-steps"
    # the older job still reports its own metrics, not the newer run's
    again = client.get(f"/api/experiments/jobs/{first.json()['id']}").json()
    assert again["metrics"]["overrides"] == ["duration_s=1"]
    assert second_done["metrics"]["overrides"] == ["duration_s=2"]
    assert json.loads((out_1 / "metrics.json").read_text())["overrides"] == ["duration_s=1"]


def test_a_tuning_study_never_lands_in_a_folder_an_earlier_study_left(served) -> None:
    """A study cut off before its first tune.json leaves a numbered folder with a study.db;
    ``softarm tune`` would resume that study in it, so a new one must go elsewhere."""
    _rt, client, tmp = served
    left = tmp / "tuning" / "1"
    left.mkdir(parents=True)
    (left / "study.db").write_bytes(b"an earlier study")
    started = client.post("/api/tuning", json={"space": "king-louie-steps", "trials": 1, "workers": 1})
    assert started.status_code == 202, started.text
    out = Path(started.json()["out_dir"])
    assert out != left and out.parent == tmp / "tuning"
    assert (left / "study.db").read_bytes() == b"an earlier study"
    wait_until(lambda: client.get(f"/api/tuning/{started.json()['id']}").json()["state"] == "done",
               "the stand-in study to finish", timeout_s=60)


# -- 5. a refused payload states its limit exactly ------------------------------------------------------------


@pytest.fixture
def grub() -> Iterator[tuple[Runtime, TestClient]]:
    with SimRuntime("grub", controller="open-loop", warm_up=False) as rt, TestClient(create_app(rt, None)) as client:
        yield rt, client


def test_the_thesis_figure_for_three_pounds_is_accepted_and_a_refusal_states_the_exact_limit(grub) -> None:
    rt, client = grub
    accepted = client.put("/api/payload", json={"kg": 1.361})
    assert accepted.status_code == 200, accepted.text
    assert accepted.json()["payload_kg"] == pytest.approx(GRUB_MAX_KG, abs=1e-12)  # clipped to 3 lb
    assert client.put("/api/payload", json={"lb": 3.001}).status_code == 200
    detail = assert_refused(client.put("/api/payload", json={"kg": 1.362}), "1.362", "1.36078 kg")
    assert "1.361 kg" not in detail
    assert_refused(client.put("/api/payload", json={"lb": 3.01}), "3.01 lb", "1.36078 kg")
    assert rt.snapshot().payload_kg == pytest.approx(GRUB_MAX_KG, abs=1e-12)  # kept
    # a goal script's grasp: the same tolerance and the same words
    assert parse_goal_text("step t=0 q=0\ngrasp t=1s payload=1.361kg\nend t=2", rt.info).events[0].payload_kg == 1.361
    with pytest.raises(ValueError, match=r"1\.36078 kg"):
        parse_goal_text("step t=0 q=0\ngrasp t=1s payload=1.362kg\nend t=2", rt.info)


def test_validate_payload_refuses_booleans_and_strings_and_clips_within_half_a_gram() -> None:
    for bad in (True, "1.0", None, [1.0]):
        with pytest.raises(ValueError, match="payload_kg"):
            validate_payload(bad, GRUB_MAX_KG, "grub")
    assert validate_payload(1.361, GRUB_MAX_KG, "grub") == GRUB_MAX_KG
    assert validate_payload(1, GRUB_MAX_KG, "grub") == 1.0
    with pytest.raises(ValueError, match=r"1\.36078 kg \(3\.00 lb\)"):
        validate_payload(GRUB_MAX_KG + 0.0006, GRUB_MAX_KG, "grub")
    assert math.isclose(validate_payload(GRUB_MAX_KG + 0.0004, GRUB_MAX_KG, "grub"), GRUB_MAX_KG)


# -- 2. error bodies: what the console itself cannot read is answered in one line too ------------------------


def test_a_corrupt_study_file_a_pydantic_error_a_list_detail_and_a_bug_all_answer_one_detail_string(tmp_path) -> None:
    left = tmp_path / "tuning" / "7"
    left.mkdir(parents=True)
    (left / "tune.json").write_text(json.dumps({
        "experiment": "king-louie-steps.toml", "trials_total": 3, "controller": 5, "objective": ["rms"],
        "best": {"trial": 1, "value": 0.5, "params": {}, "feasible": "maybe"},
    }))
    with SimRuntime("king-louie", controller="open-loop", warm_up=False, recordings_dir=tmp_path) as rt:
        app = create_app(rt, None)

        @app.get("/test/pydantic-error-inside-a-route")
        def broken() -> dict:
            AdaptiveGains(alpha_ref=(2.0,), gamma=(("lots",),), sigma=((0.1,),))
            return {}

        @app.get("/test/a-list-as-detail")
        def listed() -> dict:
            raise HTTPException(409, detail=["first", "second"])

        @app.get("/test/a-bug")
        def bug() -> dict:
            return {"x": 1 / 0}

        with TestClient(app, raise_server_exceptions=False) as client:
            for url, status in [("/test/a-list-as-detail", 409), ("/test/a-bug", 500)]:
                answer = client.get(url)
                assert answer.status_code == status and set(answer.json()) == {"detail"}, answer.text
                assert isinstance(answer.json()["detail"], str) and answer.json()["detail"], answer.text
            assert "first" in client.get("/test/a-list-as-detail").json()["detail"]
            listing = client.get("/api/tuning")
            assert listing.status_code == 200, listing.text
            assert [s["id"] for s in listing.json()] == [7]
            study = client.get("/api/tuning/7").json()
            assert study["best"]["feasible"] is None and study["controller"] is None and study["objective"] is None
            answer = client.get("/test/pydantic-error-inside-a-route")
            assert answer.status_code == 422
            assert set(answer.json()) == {"detail"}
            detail = answer.json()["detail"]
            assert "\n" not in detail and "gamma[0][0]" in detail and "number" in detail, detail
        app.state.tuning.close()
