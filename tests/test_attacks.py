"""The attacks of issue 12 against a real `softarm serve`, started as `make serve` starts it.

Each test is what a stranger could do to a console on the operator's own computer: a web
page of another site, or one that rebinds its DNS name to 127.0.0.1, driving the REST API
or the 3D view's WebSocket; a tab that never got the token rewriting the GUI. Each asserts
that the arm (here the simulated Grub) is left as it was. They speak HTTP and viser's wire
protocol only, so they run unchanged against any version of the console.
"""

from __future__ import annotations

import asyncio
import http.client
import json
from collections.abc import Iterator

import pytest
import websockets
from viser import _messages as messages

from conftest import ServeProcess, call_json, get_json, run_serve, wait_until
from viser_wire import CAMERA, GuiLog, connect, wire

EVIL = "http://evil.example"


@pytest.fixture(scope="module")
def served() -> Iterator[ServeProcess]:
    with run_serve("--plant", "grub", "--controller", "open-loop", "--no-record") as process:
        process.wait_for_line(r"Press Ctrl-C")
        yield process


@pytest.fixture
def engaged(served: ServeProcess) -> Iterator[ServeProcess]:
    """The e-stop engaged (anyone may engage it), and released again after the test."""
    assert call_json("POST", f"{served.base_url}/api/estop", {"reason": "test"}, token=None)[0] == 200
    yield served
    call_json("POST", f"{served.base_url}/api/estop/clear")


def raw(port: int, method: str, path: str, headers: dict[str, str]) -> tuple[int, str]:
    """One request with exactly these headers (Host included, as a rebound page's browser sends)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for key, value in headers.items():
            conn.putheader(key, value)
        conn.endheaders()
        response = conn.getresponse()
        return response.status, response.read().decode("utf-8", "replace")
    finally:
        conn.close()


def viser_port(served: ServeProcess) -> int:
    return int(get_json(f"{served.base_url}/api/health")["viser_url"].rsplit(":", 1)[1])


def test_a_page_of_another_site_cannot_clear_the_estop_through_the_3d_view(engaged: ServeProcess) -> None:
    """Today: a page opens viser's WebSocket from its own origin, sends one camera message and a
    press of "Clear e-stop", and the arm is released."""
    port = viser_port(engaged)

    async def attack() -> int | None:
        try:
            async with connect(f"ws://127.0.0.1:{port}/", origin=EVIL) as page:
                gui = GuiLog()
                await gui.read_until(page, lambda g: "Clear e-stop" in g.uuids, "the Clear e-stop button")
                await page.send(wire(CAMERA))
                await page.send(wire(messages.GuiUpdateMessage(gui.uuids["Clear e-stop"], {"value": True})))
                await asyncio.sleep(2.0)  # time for the press to act, had it been taken
            return None
        except websockets.exceptions.InvalidStatus as refused:
            return refused.response.status_code

    status = asyncio.run(attack())
    assert get_json(f"{engaged.base_url}/api/estop")["engaged"], "another site's page released the e-stop"
    assert status == 403


@pytest.mark.parametrize("path, body", [("/api/estop/clear", None), ("/api/goal/demos/pick-and-place", None),
                                        ("/api/reset", None), ("/api/run/pause", None)])
def test_a_bodiless_cross_site_post_changes_nothing(engaged: ServeProcess, path: str, body) -> None:
    """What fetch(url, {method: "POST", mode: "no-cors"}) from another site sends: no body, no
    token, a foreign Origin. Today it answered 200 and released the e-stop or started the demo."""
    api = engaged.base_url
    before = get_json(f"{api}/api/state")
    status, text = raw(engaged.api_port, "POST", path, {"Host": f"127.0.0.1:{engaged.api_port}", "Origin": EVIL,
                                                        "Content-Length": "0"})
    assert status == 403, text
    assert "another site" in json.loads(text)["detail"]
    after = get_json(f"{api}/api/state")
    assert after["estop"] and not get_json(f"{api}/api/goal")["running"]
    assert after["t_s"] >= before["t_s"] and not get_json(f"{api}/api/run")["paused"]  # no reset, no pause


def test_a_rebound_host_name_gets_nothing(served: ServeProcess) -> None:
    """A DNS-rebinding page reaches 127.0.0.1 as evil.example: today it got the whole API, reads included."""
    port = viser_port(served)
    for target, path in ((served.api_port, "/api/state"), (served.api_port, "/api/recordings"),
                         (served.api_port, "/"), (port, "/")):
        status, text = raw(target, "GET", path, {"Host": f"evil.example:{target}"})
        assert status == 403, (target, path, text[:200])
    status, _ = raw(served.api_port, "GET", "/api/state", {"Host": f"localhost:{served.api_port}"})
    assert status == 200


def test_a_view_only_tab_cannot_disarm_the_gui(served: ServeProcess) -> None:
    """viser sets whatever attribute of an input's state a client names. A tab without the
    token (a script on this computer sends no Origin) empties the EMERGENCY STOP button's
    callbacks and marks the Controller dropdown removed: today the operator's next press of
    the e-stop in the 3D view did nothing, and the dropdown was dead for every tab."""
    port = viser_port(served)

    async def attack() -> None:
        async with connect(f"ws://127.0.0.1:{port}/") as tab:
            gui = GuiLog()
            await gui.read_until(tab, lambda g: {"EMERGENCY STOP", "Controller"} <= set(g.uuids), "the GUI")
            await tab.send(wire(CAMERA))
            await tab.send(wire(messages.GuiUpdateMessage(gui.uuids["EMERGENCY STOP"], {"update_cb": []})))
            await tab.send(wire(messages.GuiUpdateMessage(gui.uuids["Controller"], {"removed": True})))
            await asyncio.sleep(1.0)
        async with connect(f"ws://127.0.0.1:{port}/?token={served.token}") as operator:
            gui = GuiLog()
            await gui.read_until(operator, lambda g: {"EMERGENCY STOP", "Controller"} <= set(g.uuids), "the GUI")
            await operator.send(wire(CAMERA))
            await operator.send(wire(messages.GuiUpdateMessage(gui.uuids["Controller"], {"value": "ct-mpc"})))
            await operator.send(wire(messages.GuiUpdateMessage(gui.uuids["EMERGENCY STOP"], {"value": True})))
            await asyncio.sleep(2.0)  # time for both to act

    try:
        asyncio.run(attack())
        assert get_json(f"{served.base_url}/api/estop")["engaged"], "the e-stop button was disarmed"
        assert get_json(f"{served.base_url}/api/controller")["name"] == "ct-mpc", "the dropdown was disarmed"
    finally:
        call_json("POST", f"{served.base_url}/api/estop/clear")
        call_json("PUT", f"{served.base_url}/api/controller", {"name": "open-loop"})


def test_the_operator_token_is_needed_for_changes_and_printed_for_the_operator(served: ServeProcess) -> None:
    """`make serve` starts with a fresh token in the printed URL; a change without it is 401."""
    assert served.token is not None and len(served.token) >= 32
    status, body = call_json("PATCH", f"{served.base_url}/api/gains", {"alpha": 12}, token=None)
    assert status == 401 and "operator token" in body["detail"]
    assert call_json("POST", f"{served.base_url}/api/estop", None, token=None)[0] == 200  # stopping: never locked
    assert call_json("POST", f"{served.base_url}/api/estop/clear", token=None)[0] == 401
    assert call_json("POST", f"{served.base_url}/api/estop/clear")[0] == 200
