"""The guard in front of viser (console/viser_guard.py), proven over viser's own wire protocol.

Each test opens WebSockets to a real viewer as a browser tab, or another site's page, would
and checks what reached the runtime and the GUI. If a viser upgrade moved the internals the
guard wraps, these fail (or the guard refuses to start: the last test).
"""

from __future__ import annotations

import asyncio
import http.client
import logging
import threading
from collections.abc import Iterator

import pytest
import viser
import websockets
from viser import _messages as messages

from conftest import SimRuntime, free_port, wait_until
from viser_wire import CAMERA, connect, wait_for, wire

from console.access import AccessPolicy, ClientTokens
from console.presets import PresetStore
from console.runtime import Runtime
from console.viewer import Viewer
from console.viser_guard import VISER_VERSION, GuardError, ViserGuard

TOKEN = "lab-token-0123456789abcdef"


@pytest.fixture
def console(tmp_path) -> Iterator[tuple[Runtime, Viewer]]:
    with SimRuntime("grub", controller="open-loop", warm_up=False, theta_dir=tmp_path) as rt:
        viewer = Viewer(rt, port=free_port(), presets=PresetStore(tmp_path / "presets"),
                        policy=AccessPolicy.for_serve("127.0.0.1", TOKEN, ports=(free_port(),)))
        viewer.start()
        try:
            yield rt, viewer
        finally:
            viewer.stop()


def handle(viewer: Viewer, label: str):
    found = [h for h in viewer._server.gui._gui_input_handle_from_uuid.values()  # noqa: SLF001
             if getattr(h, "label", None) == label]
    assert len(found) == 1, label
    return found[0]


def uuid(h) -> str:
    return h._impl.uuid  # noqa: SLF001


def url(viewer: Viewer, query: str = "") -> str:
    return f"ws://127.0.0.1:{viewer.port}/{query}"


def raw_request(port: int, headers: dict[str, str]) -> int:
    """The status viser answers a GET of ``/`` with exactly these headers (Host included)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.putrequest("GET", "/", skip_host=True, skip_accept_encoding=True)
        for key, value in headers.items():
            conn.putheader(key, value)
        conn.endheaders()
        return conn.getresponse().status
    finally:
        conn.close()


def test_another_sites_page_cannot_open_the_3d_view(console) -> None:
    """The handshake of a page from another origin, or under a rebound host name, gets 403:
    it never becomes a client, so it can press nothing (today: any page could clear the e-stop)."""
    rt, viewer = console

    async def attack() -> None:
        for origin in ("http://evil.example", "null", "http://127.0.0.1:1"):
            with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
                async with connect(url(viewer, f"?token={TOKEN}"), origin=origin):
                    pass
            assert refused.value.response.status_code == 403, origin

    asyncio.run(attack())
    assert viewer._server.get_clients() == {}  # noqa: SLF001
    upgrade = {"Connection": "Upgrade", "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
               "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}"}
    assert raw_request(viewer.port, {"Host": "evil.example", **upgrade}) == 403
    assert raw_request(viewer.port, {"Host": "evil.example"}) == 403  # the client files too (DNS rebinding)
    assert raw_request(viewer.port, {"Host": f"127.0.0.1:{viewer.port}"}) == 200


def test_only_an_operator_tab_clears_the_estop(console) -> None:
    """A tab without the token (a local script, a page that sends no Origin) presses "Clear
    e-stop": nothing happens and it is told why; the operator's tab (its handshake carried the
    token, as the operator page passes it) clears it."""
    rt, viewer = console
    rt.engage_estop("test")
    clear = handle(viewer, "Clear e-stop")
    wait_until(lambda: not clear.disabled, "the Clear button to be enabled")

    async def tabs() -> None:
        async with connect(url(viewer)) as stranger, connect(url(viewer, f"?token={TOKEN}")) as operator:
            await stranger.send(wire(CAMERA))
            await operator.send(wire(CAMERA))
            await wait_for(lambda: len(viewer._server.get_clients()) == 2, "both tabs")  # noqa: SLF001
            await stranger.send(wire(messages.GuiUpdateMessage(uuid(clear), {"value": True})))
            await asyncio.sleep(0.5)
            assert rt.estop_status().engaged
            await operator.send(wire(messages.GuiUpdateMessage(uuid(clear), {"value": True})))
            await wait_for(lambda: not rt.estop_status().engaged, "the operator's clear")

    asyncio.run(tabs())


def test_no_client_sets_any_property_but_a_value(console, caplog) -> None:
    """viser applies every property a client sends; the guard passes only ``value``. A tab
    re-enabling a disabled button, relabelling it or replacing a dropdown's options changes
    nothing, operator or not, and the attempt is logged."""
    rt, viewer = console
    clear, controller = handle(viewer, "Clear e-stop"), handle(viewer, "Controller")
    options = tuple(controller.options)
    caplog.set_level(logging.WARNING, logger="console.viser_guard")

    async def tabs() -> None:
        async with connect(url(viewer)) as stranger, connect(url(viewer, f"?token={TOKEN}")) as operator:
            for tab in (stranger, operator):
                await tab.send(wire(CAMERA))
                await tab.send(wire(messages.GuiUpdateMessage(uuid(clear), {"disabled": False, "label": "pwned"})))
                await tab.send(wire(messages.GuiUpdateMessage(uuid(controller), {"options": ["evil"]})))
            await wait_for(lambda: sum("tried to set" in r.getMessage() for r in caplog.records) >= 4, "the log")

    assert clear.disabled  # no e-stop engaged: nothing to clear
    asyncio.run(tabs())
    assert clear.disabled and clear.label == "Clear e-stop"
    assert tuple(controller.options) == options


def test_a_value_must_be_one_the_input_can_hold(console) -> None:
    """An operator's tab too: a dropdown value outside its options, a slider past its range, a
    boolean or NaN for a number, a huge text: refused, the runtime untouched."""
    rt, viewer = console
    controller = handle(viewer, "Controller")
    alpha = viewer._view.gain_sliders[("alpha", 0)]  # noqa: SLF001
    name = handle(viewer, "Preset name")
    before = (rt.controller, rt.weights.alpha)

    async def tab() -> None:
        async with connect(url(viewer, f"?token={TOKEN}")) as operator:
            await operator.send(wire(CAMERA))
            await wait_for(lambda: len(viewer._server.get_clients()) == 1, "the tab")  # noqa: SLF001
            for update in ((controller, "not-a-controller"), (controller, 3), (alpha, alpha.max * 10),
                           (alpha, True), (alpha, float("nan")), (alpha, "12"), (name, "x" * 20_000)):
                await operator.send(wire(messages.GuiUpdateMessage(uuid(update[0]), {"value": update[1]})))
            await asyncio.sleep(1.0)  # a gain applies 0.3 s after its slider stops: none may be waiting
            assert (rt.controller, rt.weights.alpha) == before
            assert name.value == ""
            await operator.send(wire(messages.GuiUpdateMessage(uuid(controller), {"value": "ct-mpc"})))
            await wait_for(lambda: rt.controller == "ct-mpc", "a valid choice to go through")

    asyncio.run(tab())


def test_messages_the_console_does_not_take_are_dropped(console, caplog) -> None:
    """A share-URL request (viser would open a public tunnel), a form submit, a file upload: ignored."""
    rt, viewer = console
    caplog.set_level(logging.WARNING, logger="console.viser_guard")
    requested = []
    viewer._server.request_share_url = lambda *a, **k: requested.append(a)  # noqa: SLF001

    async def tab() -> None:
        async with connect(url(viewer, f"?token={TOKEN}")) as operator:
            await operator.send(wire(CAMERA))
            await operator.send(wire(messages.ShareUrlRequest()))
            await operator.send(wire(messages.GuiFormSubmitMessage(uuid="x")))
            await wait_for(lambda: sum("ignored" in r.getMessage() for r in caplog.records) >= 2, "the log")

    asyncio.run(tab())
    assert requested == []


def test_the_estop_press_acts_on_the_event_loop_while_the_thread_pool_is_busy(console) -> None:
    """Any tab, token or not, engages the e-stop, and it does not wait for viser's callback
    threads: here every one of them is busy and the stop still happens."""
    rt, viewer = console
    estop = handle(viewer, "EMERGENCY STOP")
    pool = viewer._server.gui._thread_executor  # noqa: SLF001
    release = threading.Event()
    busy = [pool.submit(release.wait, 60) for _ in range(pool._max_workers + 4)]  # noqa: SLF001

    async def tab() -> None:
        async with connect(url(viewer)) as stranger:
            await stranger.send(wire(CAMERA))
            await stranger.send(wire(messages.GuiUpdateMessage(uuid(estop), {"value": True})))
            await wait_for(lambda: rt.estop_status().engaged, "the e-stop", timeout_s=20.0)

    try:
        asyncio.run(tab())
        assert not all(f.done() for f in busy)  # it happened while the pool was still blocked
        assert rt.estop_status().reason == "viser"
    finally:
        release.set()


def test_the_guard_refuses_another_viser_release(monkeypatch) -> None:
    monkeypatch.setattr(viser, "__version__", "1.2.0")
    with pytest.raises(GuardError, match=VISER_VERSION):
        ViserGuard(None, AccessPolicy(), ClientTokens(None))  # type: ignore[arg-type]


def test_viser_is_pinned_to_the_release_the_guard_was_written_for() -> None:
    from importlib.metadata import requires

    pins = [r for r in requires("softarm") or [] if r.startswith("viser")]
    assert pins == [f"viser=={VISER_VERSION}"]
    assert viser.__version__ == VISER_VERSION



def test_a_dead_weak_proxy_among_the_live_objects_does_not_stop_the_guard(tmp_path) -> None:
    """The guard finds viser's server among the live objects; a weak proxy whose object is gone
    (isinstance() on it raises ReferenceError) is one of them now and then (CI met one)."""
    import gc
    import weakref

    class Thing:
        pass

    with SimRuntime("grub", controller="open-loop", warm_up=False, theta_dir=tmp_path) as rt:
        viewer = Viewer(rt, port=free_port(), presets=PresetStore(tmp_path / "presets"))
        thing = Thing()
        dead = [weakref.proxy(thing)]  # young, as viser's server will be: listed before it
        del thing
        assert any(type(o) is weakref.ProxyType for o in gc.get_objects())
        viewer.start()
        viewer.stop()
    assert dead
