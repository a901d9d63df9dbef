"""WS /api/telemetry (console.telemetry): rates, fields, nulls, refusals, fan-out, slow clients.

Rates are checked with generous tolerances (the machine is shared); the producer's
design (one snapshot per frame whatever the number of clients, a stuck client blocking
only itself) is checked by counting, not by timing.
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import json
import math
import os
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from conftest import wait_until

from console.app import create_app
from console.runtime import Runtime
from console.serve import bind_socket
from console.telemetry import QUEUE_FRAMES, TelemetryHub, telemetry_frame
from plant.interface import Measurement

LOOP_KEYS = {
    "loop_rate_hz", "real_time_factor", "rate_hz", "control_rate_hz", "ticks", "deadline_misses",
    "skipped_ticks", "deadlines_met", "jitter_p99_us", "latency_p99_us", "start_latency_p99_us",
    "step_time_us", "median_step_time_us",
}


@pytest.fixture(scope="module")
def kl() -> Iterator[tuple[Runtime, TestClient]]:
    """King Louie under CT-MPC behind the app (one for the module: the frames only read)."""
    with Runtime("king-louie") as rt, TestClient(create_app(rt, None)) as client:
        yield rt, client


def _frames_for(ws, seconds: float) -> list[dict]:
    frames, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        frames.append(ws.receive_json())
    return frames


# -- rate and fields ----------------------------------------------------------------------


@pytest.mark.parametrize("rate_hz", [5.0, 20.0])
def test_frames_arrive_at_about_the_asked_rate(kl, rate_hz: float) -> None:
    _rt, client = kl
    with client.websocket_connect(f"/api/telemetry?rate_hz={rate_hz:g}") as ws:
        ws.receive_json()  # the first goes out at once
        frames = _frames_for(ws, 2.0)
    measured = len(frames) / 2.0
    assert 0.5 * rate_hz <= measured <= 1.5 * rate_hz, f"asked {rate_hz} Hz, got {measured:.1f} Hz"
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    t = [f["t_s"] for f in frames]
    assert t == sorted(t)  # sim time goes on


def test_the_default_rate_is_30_hz(kl) -> None:
    _rt, client = kl
    with client.websocket_connect("/api/telemetry") as ws:
        ws.receive_json()
        frames = _frames_for(ws, 2.0)
    assert 15.0 <= len(frames) / 2.0 <= 45.0


def test_a_frame_has_every_field_with_the_plants_shapes(kl) -> None:
    rt, client = kl
    info = rt.info
    wait_until(lambda: rt.snapshot().control.ticks > 30, "control ticks")
    with client.websocket_connect("/api/telemetry?rate_hz=30") as ws:
        frame = _frames_for(ws, 0.3)[-1]
    n = info.n_joints
    assert frame["plant"] == "king-louie" and frame["controller"] == "ct-mpc"
    for key in ("q_rad", "qd_rad_s", "q_goal_rad", "q_ref_rad", "p_plus_kpa", "p_minus_kpa"):
        assert len(frame[key]) == n, key
        assert all(isinstance(v, float) for v in frame[key]), key
    assert len(frame["u"]) == info.n_inputs == 2 * n
    assert frame["q_ref_rad"] == frame["q_goal_rad"]  # no reference model under CT-MPC
    assert frame["theta"] is None and frame["adaptive_law"] is None
    assert frame["estop"] is False and frame["paused"] is False
    assert isinstance(frame["faults"], list) and all(isinstance(f, str) for f in frame["faults"])
    assert set(frame["loop"]) == LOOP_KEYS
    loop = frame["loop"]
    assert loop["rate_hz"] == 300.0 and loop["ticks"] > 30
    assert loop["step_time_us"] > 0 and loop["jitter_p99_us"] is not None and loop["latency_p99_us"] > 0
    assert 0.0 <= loop["deadlines_met"] <= 1.0


def test_an_adaptive_mode_sends_theta_per_link_and_q_ref() -> None:
    with Runtime("king-louie", controller="mrac-mpc") as rt, TestClient(create_app(rt, None)) as client:
        layout = rt.adaptive_parameter_layout()
        with client.websocket_connect("/api/telemetry?rate_hz=30") as ws:
            frame = wait_until(lambda: (f := ws.receive_json())["theta"] is not None and f, "a frame with theta")
    assert frame["adaptive_law"] == "mrac-mpc" and frame["controller"] == "mrac-mpc"
    assert [len(link) for link in frame["theta"]] == [len(link) for link in layout]
    assert len(frame["q_ref_rad"]) == 4


def test_the_estop_shows_in_the_frames(kl) -> None:
    rt, client = kl
    rt.engage_estop("test")
    try:
        with client.websocket_connect("/api/telemetry?rate_hz=30") as ws:
            frame = _frames_for(ws, 0.2)[-1]
        assert frame["estop"] is True
        assert frame["u"] == [0.0] * 8  # every chamber vented
    finally:
        rt.clear_estop()


def test_non_finite_numbers_are_sent_as_null(kl) -> None:
    rt, _client = kl
    snap = rt.snapshot()
    m = snap.measurement
    q = np.array(m.q_rad, dtype=float)
    q[1] = np.nan
    qd = np.array(m.qd_rad_s, dtype=float)
    qd[0] = np.inf
    diverged = dataclasses.replace(
        snap, measurement=Measurement(m.t_s, q, qd, m.p_plus_kpa, m.p_minus_kpa, m.faults),
        u=np.full_like(snap.u, -np.inf),
    )
    frame = telemetry_frame(diverged, seq=7)
    assert frame["q_rad"][1] is None and frame["q_rad"][0] is not None
    assert frame["qd_rad_s"][0] is None
    assert frame["u"] == [None] * len(snap.u)
    text = json.dumps(frame, allow_nan=False)  # strict JSON: what a browser's JSON.parse takes
    assert "NaN" not in text and "Infinity" not in text and json.loads(text)["seq"] == 7


# -- refusals ------------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", ["0", "0.5", "61", "1000", "-5", "abc", "nan", "inf"])
def test_a_bad_rate_is_refused_with_the_reason(kl, rate: str) -> None:
    _rt, client = kl
    with pytest.raises(WebSocketDisconnect) as err:
        with client.websocket_connect(f"/api/telemetry?rate_hz={rate}") as ws:
            ws.receive_json()
    assert err.value.code == 1008
    assert "rate_hz" in err.value.reason and ("1" in err.value.reason or "number" in err.value.reason)


# -- fan-out ---------------------------------------------------------------------------------------


def test_two_clients_both_receive_and_cost_one_snapshot_per_frame(kl, monkeypatch) -> None:
    rt, client = kl
    calls = [0]
    snapshot = rt.snapshot

    def counting():
        calls[0] += 1
        return snapshot()

    with client.websocket_connect("/api/telemetry?rate_hz=20") as a, \
            client.websocket_connect("/api/telemetry?rate_hz=20") as b:
        a.receive_json(), b.receive_json()
        monkeypatch.setattr(rt, "snapshot", counting)
        got_a = got_b = 0
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            a.receive_json()
            b.receive_json()
            got_a, got_b = got_a + 1, got_b + 1
        made = calls[0]
        monkeypatch.setattr(rt, "snapshot", snapshot)
        clients = client.get("/api/loop").json()["telemetry_clients"]
    assert got_a >= 10 and got_b >= 10
    assert made <= got_a + 4, f"{made} snapshots for {got_a} frames to each of two clients"
    assert len(clients) == 2 and all(c["rate_hz"] == 20.0 for c in clients)


def test_clients_at_different_rates_share_one_producer(kl) -> None:
    _rt, client = kl
    with client.websocket_connect("/api/telemetry?rate_hz=30") as fast, \
            client.websocket_connect("/api/telemetry?rate_hz=10") as slow:
        fast.receive_json(), slow.receive_json()
        n_fast = n_slow = 0
        seq_slow: list[int] = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            n_fast += 1
            fast.receive_json()
            if n_fast % 3 == 0:
                seq_slow.append(slow.receive_json()["seq"])
                n_slow += 1
    assert n_fast >= 2 * n_slow  # about three times as many
    assert all(b > a for a, b in zip(seq_slow, seq_slow[1:]))  # frames of the same producer, in order


# -- slow and vanished clients ---------------------------------------------------------------------


class _FakeSocket:
    """A WebSocket stand-in: ``stuck`` ones never finish a send (a client that stopped reading
    with full buffers); ``leave`` makes ``receive`` report the disconnect."""

    def __init__(self, stuck: bool = False) -> None:
        self.stuck = stuck
        self.sent: list[str] = []
        self.leave = asyncio.Event()

    async def send_text(self, text: str) -> None:
        if self.stuck:
            await asyncio.Event().wait()  # forever
        self.sent.append(text)

    async def receive(self) -> dict:
        await self.leave.wait()
        return {"type": "websocket.disconnect"}


def test_a_stuck_client_drops_its_old_frames_and_stalls_nobody() -> None:
    samples = [0]

    def sample(seq: int) -> dict:
        samples[0] += 1
        return {"seq": seq}

    async def scenario() -> tuple[TelemetryHub, _FakeSocket, _FakeSocket, list]:
        hub = TelemetryHub(sample)
        good, stuck = _FakeSocket(), _FakeSocket(stuck=True)
        tasks = [asyncio.ensure_future(hub.serve(good, 30.0)), asyncio.ensure_future(hub.serve(stuck, 30.0))]
        await asyncio.sleep(1.0)
        status = hub.status()
        good.leave.set()
        stuck.leave.set()  # the stuck one leaves too: its blocked send is cancelled
        await asyncio.wait_for(asyncio.gather(*tasks), timeout=2.0)
        await asyncio.sleep(0.1)
        return hub, good, stuck, status

    hub, good, stuck, status = asyncio.run(scenario())
    assert len(good.sent) >= 15  # about 30 in the second
    assert [json.loads(t)["seq"] for t in good.sent] == list(range(len(good.sent)))  # none lost, in order
    stuck_status = next(s for s in status if s.sent == 0)
    assert stuck_status.queued <= QUEUE_FRAMES and stuck_status.dropped >= len(good.sent) - QUEUE_FRAMES - 2
    assert samples[0] <= len(good.sent) + 2  # one sample per frame, shared by both clients
    assert hub.status() == [] and not hub.producing  # both gone: the producer stopped


def _raw_websocket(port: int, path: str) -> socket.socket:
    """A WebSocket handshake on a raw socket that then never reads (and a tiny receive buffer)."""
    raw = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    raw.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    raw.sendall(
        f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    assert raw.recv(12).startswith(b"HTTP/1.1 101")
    return raw


def test_through_a_real_server_a_client_that_stops_reading_stalls_neither_the_others_nor_the_loop() -> None:
    """uvicorn's own WebSocket stack (the TestClient has none): one client never reads, two read
    at 30 and 10 Hz; both keep their rates, the control loop keeps ticking, and when the
    silent one vanishes the server forgets it."""
    from websockets.sync.client import connect

    with Runtime("king-louie") as rt:
        sock = bind_socket("127.0.0.1", 0)
        port = sock.getsockname()[1]
        server = uvicorn.Server(uvicorn.Config(create_app(rt, None), log_level="warning", lifespan="off",
                                               ws_per_message_deflate=False))
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
        thread.start()
        try:
            wait_until(lambda: server.started, "the server")
            silent = _raw_websocket(port, "/api/telemetry?rate_hz=60")
            ticks0 = rt.snapshot().control.ticks
            counts = {}
            with connect(f"ws://127.0.0.1:{port}/api/telemetry?rate_hz=30") as fast, \
                    connect(f"ws://127.0.0.1:{port}/api/telemetry?rate_hz=10") as slow:
                def read(name, ws) -> None:
                    n, end = 0, time.monotonic() + 2.5
                    while time.monotonic() < end:
                        json.loads(ws.recv(timeout=2.0))
                        n += 1
                    counts[name] = n

                readers = [threading.Thread(target=read, args=a) for a in (("fast", fast), ("slow", slow))]
                for r in readers:
                    r.start()
                for r in readers:
                    r.join(timeout=10.0)
            ticks = rt.snapshot().control.ticks - ticks0
            assert 0.5 * 30 * 2.5 <= counts["fast"] <= 1.5 * 30 * 2.5 + 2, counts
            assert 0.5 * 10 * 2.5 <= counts["slow"] <= 1.5 * 10 * 2.5 + 2, counts
            assert ticks > 0.3 * 300 * 2.5  # the loop ticked on (generously: a shared machine)
            silent.close()
            import httpx

            wait_until(lambda: httpx.get(f"http://127.0.0.1:{port}/api/loop").json()["telemetry_clients"] == [],
                       "the vanished client forgotten", timeout_s=20.0)
        finally:
            server.should_exit = True
            thread.join(timeout=10.0)


def test_the_api_socket_disables_nagle_so_keep_alive_requests_are_not_delayed() -> None:
    """bind_socket's listener says TCP, so asyncio turns TCP_NODELAY on for each accepted
    connection; without it every keep-alive API request waited ~40 ms for a delayed ACK."""
    sock = bind_socket("127.0.0.1", 0)
    try:
        assert sock.proto == socket.IPPROTO_TCP

        async def accepted_nodelay() -> int:
            result: asyncio.Future = asyncio.get_running_loop().create_future()

            class Probe(asyncio.Protocol):
                def connection_made(self, transport) -> None:
                    s = transport.get_extra_info("socket")
                    result.set_result(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
                    transport.close()

            sock.listen()
            server = await asyncio.get_running_loop().create_server(Probe, sock=sock)
            async with server:
                _r, w = await asyncio.open_connection("127.0.0.1", sock.getsockname()[1])
                value = await asyncio.wait_for(result, 5.0)
                w.close()
            return value

        assert asyncio.run(accepted_nodelay()) != 0
    finally:
        sock.close()


def test_frames_are_strict_json_with_finite_loop_numbers(kl) -> None:
    _rt, client = kl
    with client.websocket_connect("/api/telemetry?rate_hz=30") as ws:
        text = ws.receive_text()
    frame = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    numbers = [v for v in frame["loop"].values() if v is not None]
    assert numbers and all(math.isfinite(v) for v in numbers)
