"""The operator token: a console on the network refuses to start without one, and with one
every change needs it (REST API: 401; viser: the widget is put back, "view-only"), while
reading stays open. See console/access.py."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import types
from collections.abc import Iterator

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from conftest import SimRuntime, REPO_ROOT, free_port, port_is_free, wait_until

from console.access import (
    MIN_TOKEN_LENGTH,
    OPEN_WRITES,
    STATE_CHANGING_METHODS,
    VIEW_ONLY_MESSAGE,
    AccessError,
    ClientTokens,
    check_serve_access,
    is_loopback,
)
from console.app import create_app
from console.presets import PresetStore
from console.runtime import Runtime

TOKEN = "lab-token-0123456789abcdef"
BEARER = {"Authorization": f"Bearer {TOKEN}"}
HEADER = {"X-Softarm-Token": TOKEN}


@pytest.fixture
def runtime(tmp_path) -> Iterator[Runtime]:
    with SimRuntime("king-louie", controller="open-loop", warm_up=False, theta_dir=tmp_path / "theta") as rt:
        yield rt


@pytest.fixture
def app(runtime: Runtime, tmp_path):
    return create_app(runtime, None, token=TOKEN, presets=PresetStore(tmp_path / "presets"))


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


def _api_routes(routes, prefix: str = ""):
    """(path, APIRoute) of every API route, those of included routers too (FastAPI keeps an
    included router as one entry of ``app.routes`` that holds the router)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from _api_routes(inner.routes, prefix + getattr(getattr(route, "include_context", None), "prefix", ""))
        elif isinstance(route, APIRoute):
            yield prefix + route.path, route


def _routes(app, methods: set[str]) -> list[tuple[str, str]]:
    """(method, path with every {param} filled in) of the app's API routes with those methods."""
    out = []
    for path, route in _api_routes(app.routes):
        for param in route.param_convertors:
            path = path.replace("{" + param + "}", "fuzz-name")
        out += [(m, path) for m in sorted(route.methods & methods)]
    return out


# -- softarm serve ----------------------------------------------------------------------


def _serve(*args: str, env_token: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "SOFTARM_TOKEN"}
    if env_token is not None:
        env["SOFTARM_TOKEN"] = env_token
    return subprocess.run(
        [sys.executable, "-m", "console.cli", "serve", "--port", str(free_port()), *args],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60,
    )


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::", "lab-pc.local"])
def test_serve_on_the_network_with_no_token_refuses_to_start(host: str) -> None:
    viser_port = free_port()
    result = _serve("--host", host, "--no-token", "--viser-port", str(viser_port))
    assert result.returncode == 2, result.stderr
    assert "--no-token" in result.stderr and "loopback" in result.stderr
    assert host in result.stderr
    assert "Traceback" not in result.stderr
    assert port_is_free(viser_port)  # nothing was started


@pytest.mark.parametrize("where", ["flag", "env"])
def test_a_short_token_is_refused(where: str) -> None:
    short = "x" * (MIN_TOKEN_LENGTH - 1)
    if where == "flag":
        result = _serve("--host", "0.0.0.0", "--token", short)
    else:
        result = _serve("--host", "0.0.0.0", env_token=short)
    assert result.returncode == 2
    assert f"at least {MIN_TOKEN_LENGTH}" in result.stderr
    assert short not in result.stderr  # a token is never echoed


def test_loopback_and_wildcard_hosts() -> None:
    for host in ("127.0.0.1", "127.0.1.1", "::1", "[::1]", "localhost", "LOCALHOST"):
        assert is_loopback(host), host
        assert check_serve_access(host, None) is None
    for host in ("0.0.0.0", "::", "", "10.0.0.5", "lab-pc"):
        assert not is_loopback(host), host
        with pytest.raises(AccessError, match="--token"):
            check_serve_access(host, None)
    assert check_serve_access("0.0.0.0", TOKEN) == TOKEN
    with pytest.raises(AccessError, match="spaces"):
        check_serve_access("0.0.0.0", "a token with spaces in it")
    with pytest.raises(AccessError, match="ASCII"):
        check_serve_access("0.0.0.0", "jeton-op\u00e9rateur-123456")


def test_serve_with_a_token_guards_changes_end_to_end(start_serve) -> None:
    """A real `softarm serve --token`: reading open, a change without the token 401, with it 200."""
    import json
    import urllib.error
    import urllib.request

    def request(method: str, path: str, body: dict | None, headers: dict) -> tuple[int, dict]:
        req = urllib.request.Request(f"{served.base_url}{path}", method=method, headers={
            "content-type": "application/json", **headers}, data=None if body is None else json.dumps(body).encode())
        try:
            with urllib.request.urlopen(req, timeout=10) as response:
                return response.status, json.load(response)
        except urllib.error.HTTPError as err:
            return err.code, json.load(err)

    with start_serve("--plant", "grub", "--controller", "open-loop", "--token", TOKEN) as served:
        served.wait_for_line(r"operator token required")
        assert request("GET", "/api/health", None, {})[0] == 200
        before = request("GET", "/api/gains", None, {})[1]
        status, body = request("PATCH", "/api/gains", {"gamma": 0}, {})
        assert status == 401 and "operator token" in body["detail"]
        assert before["gamma"] != [0.0] and request("GET", "/api/gains", None, {})[1] == before  # refused: unchanged
        status, body = request("PATCH", "/api/gains", {"gamma": 0}, BEARER)
        assert status == 200 and body["gamma"] == [0.0]
        assert request("GET", "/api/gains", None, {})[1]["gamma"] == [0.0]
        assert served.interrupt() == 0, served.output()
        assert TOKEN not in served.output()


# -- the REST API ---------------------------------------------------------------------------


def test_every_state_changing_route_needs_the_token(app, client: TestClient, runtime: Runtime, tmp_path) -> None:
    routes = [r for r in _routes(app, set(STATE_CHANGING_METHODS)) if r not in OPEN_WRITES]
    assert len(routes) >= 15  # every write of the API, presets included (new routes join automatically)
    assert ("PUT", "/api/presets/fuzz-name") in routes and ("POST", "/api/gains/reset") in routes
    client.patch("/api/gains", json={"gamma": 0}, headers=HEADER)
    before = (runtime.weights, runtime.controller, runtime.plant, runtime.sim_time_s())
    for method, path in routes:
        for headers, what in (({}, "no operator token"), ({"X-Softarm-Token": TOKEN[:-1] + "?"}, "wrong"),
                              ({"Authorization": "Bearer nope"}, "wrong"), ({"Authorization": TOKEN}, "no ")):
            response = client.request(method, path, json={}, headers=headers)
            assert response.status_code == 401, (method, path, headers, response.text)
            detail = response.json()["detail"]
            assert isinstance(detail, str) and "operator token" in detail and what in detail, detail
            assert response.headers["www-authenticate"] == "Bearer"
    # refused means untouched: no reset (sim time went on), no gains reset, no files written
    assert (runtime.weights, runtime.controller, runtime.plant) == before[:3]
    assert runtime.sim_time_s() >= before[3]
    assert not (tmp_path / "presets").exists() and not (tmp_path / "theta").exists()
    for method, path in routes:
        for headers in (BEARER, HEADER):  # with the token the request reaches its route
            response = client.request(method, path, json={}, headers=headers)
            assert response.status_code != 401, (method, path, response.text)
            assert response.status_code < 500, (method, path, response.text)


def test_the_token_lets_changes_through(client: TestClient, runtime: Runtime) -> None:
    before = runtime.weights
    assert client.patch("/api/gains", json={"gamma": 0}).status_code == 401
    assert runtime.weights == before and before.gamma != (0.0,) * 4  # refused: nothing changed
    for headers in (BEARER, HEADER, {"authorization": f"bearer {TOKEN}"}):
        response = client.patch("/api/gains", json={"alpha": 12}, headers=headers)
        assert response.status_code == 200, response.text
    assert runtime.weights.alpha == (12.0,) * 4
    assert client.put("/api/goal", json={"kind": "steps", "amplitude_deg": 10}, headers=HEADER).status_code == 200
    assert client.put("/api/presets/p1", headers=HEADER).status_code == 200
    assert client.post("/api/presets/p1/load", headers=BEARER).status_code == 200
    assert client.delete("/api/presets/p1", headers=BEARER).status_code == 200
    assert client.post("/api/gains/reset", headers=HEADER).status_code == 200
    assert client.post("/api/estop/clear", headers=HEADER).status_code == 200


def test_reading_stays_open(app, client: TestClient) -> None:
    for method, path in _routes(app, {"GET"}):
        response = client.request(method, path)
        assert response.status_code != 401, (path, response.text)
        assert response.status_code < 500, (path, response.text)
    for path in ("/", "/docs", "/openapi.json", "/web/app.js"):
        assert client.get(path).status_code == 200, path


def test_engaging_the_estop_needs_no_token_but_clearing_does(client: TestClient, runtime: Runtime) -> None:
    response = client.post("/api/estop", json={"reason": "seen from the corridor"})
    assert response.status_code == 200 and response.json()["engaged"] is True
    assert client.post("/api/estop/clear").status_code == 401
    assert runtime.estop_status().engaged
    assert client.post("/api/estop/clear", headers=HEADER).json()["engaged"] is False


def test_the_openapi_document_declares_the_token(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    schemes = doc["components"]["securitySchemes"]
    assert schemes["operatorBearer"] == {**schemes["operatorBearer"], "type": "http", "scheme": "bearer"}
    assert schemes["operatorHeader"]["name"] == "X-Softarm-Token"
    assert doc["paths"]["/api/gains"]["patch"]["security"]
    assert "401" in doc["paths"]["/api/gains"]["patch"]["responses"]
    assert "security" not in doc["paths"]["/api/gains"]["get"]
    assert "security" not in doc["paths"]["/api/estop"]["post"]


def test_without_a_token_nothing_is_guarded(runtime: Runtime, tmp_path) -> None:
    with TestClient(create_app(runtime, None, presets=PresetStore(tmp_path))) as c:
        assert c.patch("/api/gains", json={"gamma": 0}).status_code == 200
        assert "securitySchemes" not in c.get("/openapi.json").json().get("components", {})


# -- viser ------------------------------------------------------------------------------------


def test_client_tokens() -> None:
    tokens = ClientTokens(TOKEN)
    assert tokens.required
    assert not tokens.allowed(1) and not tokens.allowed(None)
    assert not tokens.enter(1, TOKEN[:-1])
    assert tokens.enter(1, f" {TOKEN} ") and tokens.allowed(1)
    assert not tokens.allowed(2)  # one client's token is its own
    assert not tokens.enter(1, "") and not tokens.allowed(1)  # clearing the field makes it view-only again
    tokens.enter(1, TOKEN)
    tokens.forget(1)
    assert not tokens.allowed(1)
    open_ = ClientTokens(None)
    assert not open_.required and open_.allowed(7) and open_.allowed(None)


class _FakeClient:
    """What the viewer's callbacks use of a viser client: notifications."""

    def __init__(self) -> None:
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_kwargs) -> None:
        self.notes.append((title, body))


def _state(runtime: Runtime, presets: PresetStore) -> dict:
    snap = runtime.snapshot()
    goal = runtime.goal
    return {
        "plant": runtime.plant, "controller": runtime.controller, "law": runtime.law,
        "weights": runtime.weights, "adaptive": runtime.adaptive_gains, "u": snap.u.tolist(),
        "payload": snap.payload_kg, "goal": (goal.kind, goal.t_start_s), "estop": snap.estop,
        "theta_files": [f.name for f in runtime.theta_files()], "presets": presets.names(),
        "serial": snap.plant_serial,
    }


def test_a_view_only_viser_client_changes_nothing(runtime: Runtime, tmp_path) -> None:
    """Every callback of the real viewer GUI, fired by a client without the token, with every
    widget moved to another value first: the runtime is left as it was, the widgets are put
    back, and the client is told it is view-only. Then, with the token, a gain slider works."""
    import viser

    from console.viewer import Viewer

    presets = PresetStore(tmp_path / "presets")
    viewer = Viewer(runtime, port=free_port(), token=TOKEN, presets=presets)
    viewer.start()
    try:
        time.sleep(0.3)
        before = _state(runtime, presets)
        t_before = runtime.sim_time_s()
        handles = list(viewer._server.gui._gui_input_handle_from_uuid.values())  # noqa: SLF001
        client = _FakeClient()
        fired = 0
        for handle in handles:
            impl = handle._impl  # noqa: SLF001 - move the widget as a browser would, without callbacks
            if getattr(handle, "label", "") == "EMERGENCY STOP":
                continue  # engaging the e-stop is open to everyone (tested over HTTP above)
            if isinstance(handle, viser.GuiSliderHandle):
                impl.value = handle.max if handle.value != handle.max else handle.min
            elif hasattr(handle, "options") and handle.options:
                impl.value = next((o for o in reversed(handle.options) if o != handle.value), handle.value)
            event = viser.GuiEvent(client=client, client_id=4242, target=handle)
            for cb in list(impl.update_cb):
                cb(event)
                fired += 1
        time.sleep(1.0)  # the viewer applies let-go sliders after 0.3 s: none may be waiting
        assert fired > 40
        assert _state(runtime, presets) == before
        assert runtime.sim_time_s() >= t_before  # no reset
        assert any(VIEW_ONLY_MESSAGE in body for _title, body in client.notes)
        gains = viewer._view.gain_sliders  # noqa: SLF001
        alpha = gains[("alpha", 0)]
        assert alpha.value == pytest.approx(runtime.weights.alpha[0])  # put back

        viewer._access.enter(4242, TOKEN)  # noqa: SLF001 - the client typed the token
        alpha._impl.value = 33.0  # noqa: SLF001
        for cb in alpha._impl.update_cb:  # noqa: SLF001
            cb(viser.GuiEvent(client=client, client_id=4242, target=alpha))
        # a gain slider applies once let go (the viewer's thread, within a second)
        wait_until(lambda: runtime.weights.alpha[0] == 33.0, "the authorized gain change", 10.0)
        assert runtime.weights.alpha[1:] == before["weights"].alpha[1:]
    finally:
        viewer.stop()


def test_guard_reverts_to_the_runtime_value_and_notifies(runtime: Runtime) -> None:
    from console.viewer import Viewer

    viewer = Viewer(runtime, token=TOKEN)
    client = _FakeClient()
    target = types.SimpleNamespace(value="fs-mpc")
    event = types.SimpleNamespace(client=client, client_id=9, target=target)
    assert viewer._guard(event, lambda: runtime.controller) is False  # noqa: SLF001
    assert target.value == "open-loop"
    assert client.notes and VIEW_ONLY_MESSAGE in client.notes[0][1]
    viewer._access.enter(9, TOKEN)  # noqa: SLF001
    target.value = "fs-mpc"
    assert viewer._guard(event, lambda: runtime.controller) is True  # noqa: SLF001
    assert target.value == "fs-mpc" and len(client.notes) == 1


def test_viser_tabs_over_the_websocket_each_need_the_token(tmp_path) -> None:
    """Two browser tabs, spoken to in viser's own wire protocol: each gets a token field of its
    own; a slider moved in a tab without the token is put back, the runtime untouched; once one
    tab has typed the token its moves apply, and the other tab stays view-only."""
    import asyncio

    import msgspec
    import viser
    import websockets
    from viser import _messages as messages

    from console.viewer import Viewer

    def wire(message) -> bytes:
        return msgspec.msgpack.encode(message.as_serializable_dict())

    camera = messages.ViewerCameraMessage(  # a tab counts as connected from its first camera message
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.0, 1.0, 1.0), fov=1.0, near=0.01, far=100.0, image_height=480,
        image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))

    async def wait_for(predicate, what: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            await asyncio.sleep(0.05)

    with SimRuntime("grub", controller="open-loop", warm_up=False, theta_dir=tmp_path) as rt:
        port = free_port()
        viewer = Viewer(rt, port=port, token=TOKEN, presets=PresetStore(tmp_path / "presets"))
        viewer.start()
        server = viewer._server  # noqa: SLF001
        alpha = viewer._view.gain_sliders[("alpha", 0)]  # noqa: SLF001
        started = rt.weights.alpha

        def token_field(client) -> object:
            fields = [h for h in client.gui._gui_input_handle_from_uuid.values()  # noqa: SLF001
                      if getattr(h, "label", "") == "Operator token"]
            assert len(fields) == 1
            return fields[0]

        async def tabs() -> None:
            url, protocol = f"ws://127.0.0.1:{port}", [f"viser-v{viser.__version__}"]
            async with websockets.connect(url, subprotocols=protocol, max_size=None, close_timeout=0.5) as tab_a, \
                    websockets.connect(url, subprotocols=protocol, max_size=None, close_timeout=0.5) as tab_b:
                await tab_a.send(wire(camera))
                await tab_b.send(wire(camera))
                await wait_for(lambda: len(server.get_clients()) == 2, "both tabs")
                (id_a, client_a), (id_b, client_b) = sorted(server.get_clients().items())
                await wait_for(lambda: all(
                    any(getattr(h, "label", "") == "Operator token"
                        for h in c.gui._gui_input_handle_from_uuid.values())  # noqa: SLF001
                    for c in (client_a, client_b)), "the token fields")
                field_a, field_b = token_field(client_a), token_field(client_b)
                assert field_a._impl.uuid != field_b._impl.uuid  # noqa: SLF001 - one field per tab

                await tab_b.send(wire(messages.GuiUpdateMessage(alpha._impl.uuid, {"value": 33.0})))  # noqa: SLF001
                await asyncio.sleep(1.0)
                assert rt.weights.alpha == started and alpha.value == started[0]  # refused and put back

                await tab_a.send(wire(messages.GuiUpdateMessage(field_a._impl.uuid, {"value": TOKEN})))  # noqa: SLF001
                await wait_for(lambda: viewer._access.allowed(id_a), "tab A's token")  # noqa: SLF001
                assert field_b.value == "" and not viewer._access.allowed(id_b)  # noqa: SLF001 - B saw nothing
                await tab_a.send(wire(messages.GuiUpdateMessage(alpha._impl.uuid, {"value": 34.0})))  # noqa: SLF001
                await wait_for(lambda: rt.weights.alpha == (34.0,), "tab A's gain change")
                await tab_b.send(wire(messages.GuiUpdateMessage(alpha._impl.uuid, {"value": 12.0})))  # noqa: SLF001
                await asyncio.sleep(1.0)
                assert rt.weights.alpha == (34.0,) and alpha.value == 34.0

        try:
            asyncio.run(tabs())
        finally:
            viewer.stop()
