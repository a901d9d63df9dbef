"""Arbitrary input on the REST API: never a 5xx, always a readable 4xx, and the loop goes on.

hypothesis throws JSON of every shape at ``PATCH /api/gains`` and ``PUT /api/goal``
(nested dicts and lists, NaN, infinities, huge numbers, strings, wrong types) and
generated goal scripts (``text``, from the script grammar's words and from plain
noise). Every answer must be 2xx or 4xx with a JSON ``detail`` string, an accepted
goal must stay inside the joint limits, and afterwards the runtime must still run
in real time under its controller, with commands inside the actuator limits and
finite gains. A last test sends bad input of every kind while measuring the physics
loop's step rate (loosely: this machine is shared).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import wait_until

from console.app import create_app
from console.presets import PresetStore
from console.runtime import Runtime

EXAMPLES = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                    database=None)
KL_JOINTS = ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")

# -- strategies -----------------------------------------------------------------------------

_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.sampled_from([10**400, -(10**400), 1e308, -1e308, 5e-324, 0, -0.0, 1e-300]),
)
_leaves = st.one_of(st.none(), st.booleans(), _numbers, st.text(max_size=12))
JSON_VALUES = st.recursive(
    _leaves,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=24,
)
# per-joint lists of the right length, so that the values reach the schema's checks
_per_joint = st.lists(_numbers, min_size=4, max_size=4)
_gain_names = st.sampled_from(["alpha", "beta", "gamma", "p_target_kpa", "kappa", "", "ALPHA"]) | st.text(max_size=6)
GAIN_BODIES = st.one_of(
    st.dictionaries(_gain_names, _per_joint | _numbers | JSON_VALUES, max_size=4),
    JSON_VALUES,
)

# goal scripts: lines of the text format's words with arbitrary numbers and units, or noise
_script_number = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**6, max_value=10**6).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e999", "", "--1", "0x10", "1_0", "+", "."]),
)
_script_unit = st.sampled_from(["", "deg", "rad", "s", "lb", "kg", "DEG", "ms", "%"])
_script_value = st.builds(lambda n, u: n + u, _script_number, _script_unit)
_script_key = st.sampled_from(["t", "q", "q1", "q2", "q5", "0", "1", "4", "9", *KL_JOINTS, "kl_ankle", "joints",
                               "amplitude", "period", "offset", "phase", "payload"])
_script_field = st.builds(lambda k, vs, sep: f"{k}{sep}{','.join(vs)}", _script_key,
                          st.lists(_script_value, min_size=1, max_size=5), st.sampled_from(["=", " = ", "==", ""]))
_script_line = st.builds(
    lambda kw, fields, tail: " ".join([kw, *fields, tail]).strip(),
    st.sampled_from(["step", "sine", "end", "initial", "grasp", "release", "STEP", "#", "bogus", ""]),
    st.lists(_script_field, max_size=4),
    st.sampled_from(["", "deg", "rad", "# note"]),
)
# well-formed scripts with arbitrary numbers: they reach the time, range and payload checks (and pass some)
_moderate = st.floats(-60, 60).map(lambda v: f"{v:.3f}")
_angle = st.one_of(_moderate, _moderate, _moderate, st.floats(-400, 400).map(lambda v: f"{v:.3f}"), _script_number)
_steps_script = st.builds(
    lambda t, qs, joint, x, end, grasp: (
        f"step t={t:.3f}s q={','.join(qs)} deg\nstep t={t + 1.5:.3f}s {joint}={x}deg\n"
        + (f"grasp t={t + 0.5:.3f}s payload={grasp}lb\n" if grasp is not None else "") + f"end t={end}s"),
    st.floats(0, 5),
    st.lists(_angle, min_size=4, max_size=4) | st.lists(_angle, max_size=6),
    st.sampled_from(KL_JOINTS) | _script_key,
    _angle,
    st.floats(7, 20).map(lambda v: f"{v:.3f}") | _script_number,
    st.none() | st.floats(-1, 10).map(lambda v: f"{v:.2f}"),
)
_sine_script = st.builds(
    lambda joints, amplitude, period, offset: f"sine joints={joints} amplitude={amplitude}deg period={period}s "
                                              f"offset={offset}deg",
    st.sampled_from(["1", "2,3", "kl_elbow", "5", "", "1,1"]),
    _angle,
    st.floats(0.5, 30).map(lambda v: f"{v:.3f}") | _script_number,
    _angle,
)
SCRIPTS = st.one_of(st.lists(_script_line, max_size=8).map("\n".join), st.text(max_size=200), _steps_script,
                    _sine_script)

_goal_keys = st.sampled_from(["kind", "text", "amplitude_deg", "hold_s", "period_s", "joints", "offset_deg",
                              "repeat", "extra"])
_goal_values = st.one_of(
    st.sampled_from(["steps", "sine", "text", "hold", None]),
    _numbers,
    st.lists(st.one_of(st.integers(-3, 9), st.sampled_from([*KL_JOINTS, "kl_ankle", ""])), max_size=5),
    SCRIPTS,
    JSON_VALUES,
)
GOAL_BODIES = st.one_of(
    st.fixed_dictionaries({"kind": st.sampled_from(["steps", "sine"])},
                          optional={"amplitude_deg": _numbers, "hold_s": _numbers, "period_s": _numbers,
                                    "joints": _goal_values, "offset_deg": _numbers | _per_joint,
                                    "repeat": _leaves}),
    st.fixed_dictionaries({"text": SCRIPTS}, optional={"repeat": st.booleans()}),
    st.dictionaries(_goal_keys, _goal_values, max_size=5),
    JSON_VALUES,
)

# -- fixtures and checks -------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[tuple[Runtime, TestClient]]:
    """King Louie under CT-MPC (so that accepted gains and goals drive a real controller)."""
    tmp = tmp_path_factory.mktemp("fuzz")
    with Runtime("king-louie", controller="ct-mpc", theta_dir=tmp / "theta") as rt, \
            TestClient(create_app(rt, None, presets=PresetStore(tmp / "presets"))) as client:
        wait_until(lambda: rt.snapshot().control.ticks > 10, "the controller to tick", 60.0)
        yield rt, client


def _send(client: TestClient, method: str, path: str, body: object):
    """``body`` as JSON the way a careless client writes it (NaN, Infinity, 400-digit integers)."""
    return client.request(method, path, content=json.dumps(body, allow_nan=True),
                          headers={"content-type": "application/json"})


def _answered_properly(response) -> None:
    assert response.status_code < 500, response.text
    assert response.status_code < 300 or 400 <= response.status_code < 500, response.status_code
    if response.status_code >= 400:
        detail = response.json()["detail"]
        assert isinstance(detail, str) and detail.strip(), response.text


def _still_runs(rt: Runtime, client: TestClient) -> None:
    """The loop runs in real time under its controller; commands within limits; gains finite."""
    info = rt.info
    t0, ticks0 = rt.sim_time_s(), rt.snapshot().control.ticks
    wait_until(lambda: rt.sim_time_s() > t0 + 0.3 and rt.snapshot().control.ticks > ticks0 + 10,
               "the loop and the controller to go on", 30.0)
    snap = rt.snapshot()
    assert snap.stats.running and client.get("/api/health").json()["status"] == "ok"
    assert np.all(np.isfinite(snap.u))
    assert np.all(snap.u >= info.u_min - 1e-9) and np.all(snap.u <= info.u_max + 1e-9), snap.u
    for name, values in client.get("/api/gains").json().items():
        assert all(isinstance(v, float) and math.isfinite(v) and v >= 0 for v in values), (name, values)
    assert np.all(np.isfinite(snap.measurement.q_rad))


# -- fuzz ---------------------------------------------------------------------------------------


def test_patch_gains_with_arbitrary_json(served) -> None:
    rt, client = served

    @EXAMPLES
    @given(body=GAIN_BODIES)
    def patch(body: object) -> None:
        response = _send(client, "PATCH", "/api/gains", body)
        _answered_properly(response)
        if response.status_code == 200:
            answer = response.json()
            assert all(math.isfinite(v) and v >= 0 for values in answer.values() for v in values), answer
            assert answer == client.get("/api/gains").json()

    patch()
    _still_runs(rt, client)
    assert client.post("/api/gains/reset").status_code == 200


def test_put_goal_with_arbitrary_json(served) -> None:
    rt, client = served
    q_min, q_max = rt.info.q_min_rad, rt.info.q_max_rad

    @EXAMPLES
    @given(body=GOAL_BODIES)
    def put(body: object) -> None:
        response = _send(client, "PUT", "/api/goal", body)
        _answered_properly(response)
        if response.status_code == 200:
            q_goal = np.asarray(response.json()["q_goal_rad"])
            assert np.all(q_goal >= q_min - 1e-9) and np.all(q_goal <= q_max + 1e-9), (body, q_goal)

    put()
    _still_runs(rt, client)
    assert client.delete("/api/goal").status_code == 200


def test_put_goal_with_arbitrary_scripts(served) -> None:
    rt, client = served
    q_min, q_max = rt.info.q_min_rad, rt.info.q_max_rad
    accepted = []

    @EXAMPLES
    @given(text=SCRIPTS, repeat=st.booleans() | st.none())
    def put(text: str, repeat: bool | None) -> None:
        response = client.put("/api/goal", json={"text": text, **({} if repeat is None else {"repeat": repeat})})
        _answered_properly(response)
        if response.status_code == 200:
            accepted.append(text)
            q_goal = np.asarray(response.json()["q_goal_rad"])
            assert np.all(q_goal >= q_min - 1e-9) and np.all(q_goal <= q_max + 1e-9), (text, q_goal)
        else:
            assert response.status_code == 422 or response.status_code == 409, response.text

    put()
    _still_runs(rt, client)
    # a script that works, for contrast: the strategy's words do make valid scripts
    ok = client.put("/api/goal", json={"text": "step t=0s q=0,20,0,0 deg\nstep t=1s kl_elbow=10deg\nend t=2s"})
    assert ok.status_code == 200, ok.text
    assert client.delete("/api/goal").status_code == 200


# -- bad input while the loop runs ------------------------------------------------------------------


def _name_routes(client: TestClient) -> list[tuple[str, str]]:
    """(method, path template) of every route that takes a {name} (presets, recordings, ...)."""
    def walk(routes, prefix=""):
        for route in routes:
            inner = getattr(route, "original_router", None)
            if inner is not None:
                yield from walk(inner.routes, prefix + getattr(getattr(route, "include_context", None), "prefix", ""))
            elif isinstance(route, APIRoute) and "{name}" in route.path:
                yield from ((m, prefix + route.path) for m in sorted(route.methods))
    return list(walk(client.app.routes))


def _bad_requests(client: TestClient, rt: Runtime) -> list[tuple[str, str, object]]:
    nan_patch = '{"alpha": [10, NaN, 10, 10]}'
    bad = [
        ("PATCH", "/api/gains", nan_patch),
        ("PATCH", "/api/gains", '{"beta": Infinity}'),
        ("PATCH", "/api/gains", {"gamma": [-1, 0, 0, 0]}),
        ("PATCH", "/api/gains", {"alpha": [1, 2]}),
        ("PATCH", "/api/gains", {"kappa": 1}),
        ("PATCH", "/api/gains", {"alpha": 10**400}),
        ("PATCH", "/api/gains", [1, 2, 3]),
        ("PATCH", "/api/adaptive/gains", {"sigma": "lots"}),
        ("PUT", "/api/goal", {"text": "step t=0s q=0,20,0 deg\nend t=1s"}),
        ("PUT", "/api/goal", {"text": "step t=5s q=0,0,0,0\nstep t=1s q=0,0,0,0\nend t=9s"}),
        ("PUT", "/api/goal", {"text": "sine joints=9 amplitude=10deg period=1s"}),
        ("PUT", "/api/goal", {"text": "step t=0s kl_ankle=10deg\nend t=1s"}),
        ("PUT", "/api/goal", {"kind": "steps", "amplitude_deg": 500}),
        ("PUT", "/api/goal", {"kind": "sine", "amplitude_deg": 120, "joints": [3]}),
        ("PUT", "/api/goal", {"kind": "sine", "period_s": 0}),
        ("PUT", "/api/goal", {"kind": "steps", "text": "end t=1s"}),
        ("PUT", "/api/payload", {"kg": 100}),
        ("PUT", "/api/payload", {"lb": -1}),
        ("PUT", "/api/payload", '{"kg": NaN}'),
        ("PUT", "/api/command", {"u": [500] * 8}),
        ("PUT", "/api/controller", {"name": "pid"}),
        ("PUT", "/api/plant", {"name": "pr2"}),
        ("PUT", "/api/adaptive/law", {"law": "magic"}),
        ("POST", "/api/theta/load", {"name": "../../etc/passwd"}),
        ("POST", "/api/theta/save", {"name": "a/b"}),
        ("POST", "/api/theta/load", {"name": "x\x00y"}),
    ]
    names = ["..%2f..%2fetc%2fpasswd", ".hidden", "x" * 300, "a%00b", "semi;colon", "%2e%2e"]
    for method, template in _name_routes(client):
        for name in names:
            bad.append((method, template.replace("{name}", name), None))
    return bad


def test_bad_input_of_every_kind_is_refused_while_the_loop_keeps_its_rate(served) -> None:
    rt, client = served
    assert ("PUT", "/api/presets/{name}") in _name_routes(client)
    before = (rt.weights, rt.controller, rt.plant, rt.snapshot().payload_kg)

    def steps_per_s(duration_s: float, during=None) -> float:
        s0, w0 = rt.snapshot().stats.steps, time.monotonic()
        while time.monotonic() - w0 < duration_s:
            if during is None:
                time.sleep(0.01)
            else:
                during()
        return (rt.snapshot().stats.steps - s0) / (time.monotonic() - w0)

    baseline = steps_per_s(1.0)
    bad = _bad_requests(client, rt)
    answered: list[int] = []

    def barrage() -> None:
        method, path, body = bad[len(answered) % len(bad)]
        if isinstance(body, str):
            response = client.request(method, path, content=body, headers={"content-type": "application/json"})
        elif body is None:
            response = client.request(method, path)
        else:
            response = client.request(method, path, json=body)
        assert 400 <= response.status_code < 500, (method, path, body, response.text)
        detail = response.json()["detail"]
        assert isinstance(detail, str) and detail, (method, path, response.text)
        answered.append(response.status_code)

    under_fire = steps_per_s(3.0, barrage)
    assert len(answered) >= len(bad)  # every kind was sent at least once
    assert answered.count(422) > len(bad) // 2  # most are refused by validation, with the reason
    assert under_fire > 0.3 * baseline, (under_fire, baseline)  # generous: the machine is shared
    assert rt.snapshot().stats.running
    assert (rt.weights, rt.controller, rt.plant, rt.snapshot().payload_kg) == before  # nothing was taken
    _still_runs(rt, client)


def test_the_fuzz_strategies_reach_valid_requests(served) -> None:
    """A sanity check of the strategies: examples of them are accepted too (else the fuzz
    would only ever exercise the refusals)."""
    _rt, client = served
    assert _send(client, "PATCH", "/api/gains", {"alpha": [10, 10, 10, 10]}).status_code == 200
    assert _send(client, "PUT", "/api/goal", {"kind": "sine", "amplitude_deg": 5.0, "joints": [2]}).status_code == 200
    assert client.delete("/api/goal").status_code == 200
    found = []

    @settings(max_examples=100, deadline=None, database=None)
    @given(body=GOAL_BODIES)
    def try_goal(body: object) -> None:
        if _send(client, "PUT", "/api/goal", body).status_code == 200:
            found.append(body)

    try_goal()
    assert found, "the goal strategy never produced a valid goal"
    assert client.delete("/api/goal").status_code == 200


# -- the error contract: every refusal is {"detail": str}, declared in the OpenAPI document ------------------

# Bodies no route takes, with the status and a word the answer must carry: not JSON, not UTF-8,
# JSON that is no object, JSON sent as another content type, and one over the size limit.
MALFORMED_BODIES = [
    (b'{"kg": 1', "application/json", 422, "not valid JSON"),
    (b"\xff\xfe{}", "application/json", 422, "not valid JSON"),
    (b"[1, 2, 3]", "application/json", 422, "JSON object"),
    (b'"text"', "application/json", 422, "JSON object"),
    (b"1", "application/json", 422, "JSON object"),
    (b"true", "application/json", 422, "JSON object"),
    (b'{"name": "x"}', "text/plain", 422, "application/json"),
    (b"name=x", "application/x-www-form-urlencoded", 422, "application/json"),
    (b'{"name": "' + b"x" * 70_000 + b'"}', "application/json", 413, "65536 bytes"),
]
_ERROR_SCHEMA = {"$ref": "#/components/schemas/ErrorResponse"}


def _operations(client: TestClient) -> list[tuple[str, str, dict]]:
    """(method, path template, operation) of every operation in the OpenAPI document."""
    paths = client.get("/openapi.json").json()["paths"]
    return [(method.upper(), path, op) for path, ops in paths.items() for method, op in ops.items()]


def _concrete(path: str, operation: dict) -> str:
    """The path with its parameters filled in: 1 for an integer, else a plain name."""
    for param in operation.get("parameters", []):
        if param["in"] == "path":
            value = "1" if param["schema"].get("type") == "integer" else "x"
            path = path.replace("{" + param["name"] + "}", value)
    return path


def _assert_error_body(response, declared: dict, what: object) -> None:
    """A 4xx the operation declares, with the error schema, and the body that schema says."""
    assert 400 <= response.status_code < 500, (what, response.status_code, response.text)
    assert str(response.status_code) in declared, (what, response.status_code, sorted(declared))
    schema = declared[str(response.status_code)].get("content", {}).get("application/json", {}).get("schema")
    assert schema == _ERROR_SCHEMA, (what, response.status_code, schema)
    body = response.json()
    assert set(body) == {"detail"} and isinstance(body["detail"], str) and body["detail"].strip(), (what, body)


def test_every_operation_declares_its_errors_with_the_error_schema(served) -> None:
    _rt, client = served
    operations = _operations(client)
    assert len(operations) > 40
    document = client.get("/openapi.json").text
    assert "HTTPValidationError" not in document  # FastAPI's list-of-errors body is never answered
    for method, path, op in operations:
        responses = op["responses"]
        assert "422" in responses, (method, path)
        for code, response in responses.items():
            if code.startswith(("4", "5")):
                schema = response.get("content", {}).get("application/json", {}).get("schema")
                assert schema == _ERROR_SCHEMA, (method, path, code, response)


def test_malformed_bodies_get_a_declared_4xx_with_a_detail_string_on_every_route(served) -> None:
    rt, client = served
    before = (rt.weights, rt.controller, rt.plant, rt.snapshot().payload_kg, rt.estop_status().engaged)
    with_body = [(m, p, op) for m, p, op in _operations(client) if "requestBody" in op]
    assert {("PUT", "/api/payload"), ("POST", "/api/estop"), ("POST", "/api/tuning"),
            ("POST", "/api/experiments/{name}")} <= {(m, p) for m, p, _op in with_body}
    for method, path, op in with_body:
        url = _concrete(path, op)
        for content, content_type, status, word in MALFORMED_BODIES:
            response = client.request(method, url, content=content, headers={"content-type": content_type})
            what = (method, url, content[:40], content_type)
            assert response.status_code == status, (what, response.text)
            _assert_error_body(response, op["responses"], what)
            assert word in response.json()["detail"], (what, response.text)
    assert (rt.weights, rt.controller, rt.plant, rt.snapshot().payload_kg, rt.estop_status().engaged) == before
    assert client.get("/api/experiments/jobs").json() == [] and client.get("/api/tuning").json() == []


def test_bad_parameters_and_framework_errors_answer_a_detail_string(served) -> None:
    _rt, client = served
    operations = {(m, p): op for m, p, op in _operations(client)}
    for method, url, template in [("GET", "/api/experiments/jobs/abc", "/api/experiments/jobs/{job_id}"),
                                  ("DELETE", "/api/experiments/jobs/1.5", "/api/experiments/jobs/{job_id}"),
                                  ("GET", "/api/tuning/x", "/api/tuning/{study_id}"),
                                  ("GET", "/api/loop?histograms=maybe", "/api/loop")]:
        response = client.request(method, url)
        assert response.status_code == 422, (url, response.text)
        _assert_error_body(response, operations[(method, template)]["responses"], url)
    for method, url, status in [("GET", "/api/no-such-thing", 404), ("DELETE", "/api/payload", 405),
                                ("POST", "/api/state", 405), ("GET", "/docs-static/no-such.js", 404),
                                ("GET", "/web/no-such.js", 404)]:
        response = client.request(method, url)
        assert response.status_code == status, (url, response.text)
        assert set(response.json()) == {"detail"} and isinstance(response.json()["detail"], str), response.text
