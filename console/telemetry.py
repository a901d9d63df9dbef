"""Live telemetry and the control loop's timing: :func:`telemetry_router`.

``WS /api/telemetry?rate_hz=30`` streams JSON frames (text messages) of the running
plant: sim time, q, qd, q_goal, q_ref, chamber pressures, the command u, theta
(adaptive modes), the e-stop and pause state, faults and the loop's timing (rates,
deadline misses, jitter, latencies, step time); see :func:`telemetry_frame`.
``rate_hz`` (default 30, between 1 and 60) is the frames per second asked for; a bad
one is accepted and then closed with code 1008 and the reason (a browser sees the
reason, which it would not in a refused handshake). Non-finite numbers (a diverged
state) are sent as null. Messages from the client are read and ignored.

One producer per server (per event loop): while at least one client is connected, an
asyncio task samples :meth:`Runtime.snapshot` once per frame period (the highest rate
any client asks for), encodes it once, and offers the same text to every client due
a frame (clients asking less get every n-th frame, with a credit so the average rate
is the one asked). Each client has a bounded queue (:data:`QUEUE_FRAMES`) and its own
sender task: a client that reads slowly, or not at all, has its oldest frames dropped
(counted) and blocks only its own sender, never the producer, the other clients or the
control loop. N clients therefore cost one snapshot and one encoding per frame.

``GET /api/loop`` reports the control loop's deadline accounting
(:mod:`console.deadline`): ticks, misses, skipped ticks, the fraction of deadlines met,
rolling p50/p99/max of start latency, completion latency, period jitter and step time,
the worst ticks with their sim time and mode, and (``?histograms=true``) the cumulative
histograms since the last reset; plus the physics loop's rate and the telemetry clients.
``POST /api/loop/reset`` starts those statistics over (e.g. at the start of a
measurement, as ``softarm bench --load`` does).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import anyio
import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, Field


from console.api_common import QueryBool, fault_names, finite_list
from console.deadline import HISTOGRAM_BIN_US, HISTOGRAM_KEYS, DeadlineStats, Spread
from console.runtime import Runtime, Snapshot

__all__ = [
    "DEFAULT_RATE_HZ",
    "MIN_RATE_HZ",
    "MAX_RATE_HZ",
    "QUEUE_FRAMES",
    "TelemetryHub",
    "LoopResponse",
    "parse_rate_hz",
    "telemetry_frame",
    "telemetry_router",
]

logger = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 30.0
"""Frames per second when the client asks for no rate (the viewer's redraw rate)."""
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 60.0
"""The rates a client may ask for (a browser draws at most 60 frames per second)."""
QUEUE_FRAMES = 2
"""Frames waiting per client at most; beyond, the oldest is dropped (a slow client gets the latest)."""
CLOSE_POLICY_VIOLATION = 1008
"""WebSocket close code for a refused request (RFC 6455)."""


# -- frames ------------------------------------------------------------------------


def _number(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _p99(spread: Spread | None) -> float | None:
    return None if spread is None else _number(spread.p99_us)


def telemetry_frame(snap: Snapshot, seq: int = 0) -> dict[str, Any]:
    """One telemetry frame of ``snap``: plain JSON types only, null for every non-finite number.

    Keys: ``seq`` (frame number of the producer), ``plant``, ``plant_serial`` (changes on a
    plant switch), ``t_s`` (sim time), ``controller`` (the mode that runs), ``q_rad``,
    ``qd_rad_s``, ``q_goal_rad``, ``q_ref_rad`` (the reference model's q_ref under an
    adaptive mode, else q_goal: what the MPC tracks), ``p_plus_kpa``, ``p_minus_kpa``
    (empty for Baxter), ``u`` (the input the plant holds: kPa or rad), ``payload_kg``,
    ``adaptive_law`` and ``theta`` (per adapted link; both null unless adaptive),
    ``estop``, ``paused``, ``faults`` (names of :class:`plant.interface.Fault` flags),
    ``last_fault``, and ``loop``: ``loop_rate_hz`` and ``real_time_factor`` (physics),
    ``rate_hz`` (asked), ``control_rate_hz`` (achieved), ``ticks``, ``deadline_misses``,
    ``skipped_ticks``, ``deadlines_met`` (fraction), ``jitter_p99_us``,
    ``latency_p99_us``, ``start_latency_p99_us`` (the last few seconds),
    ``step_time_us`` (last), ``median_step_time_us``.
    """
    m = snap.measurement
    control = snap.control
    adaptive = snap.adaptive
    q_goal = np.asarray(snap.q_goal_rad, dtype=float)
    q_ref = q_goal
    if adaptive is not None:
        q_ref = np.where(np.isfinite(adaptive.q_ref_rad), adaptive.q_ref_rad, q_goal)
    deadline: DeadlineStats | None = control.deadline
    stats = snap.stats
    return {
        "seq": int(seq),
        "plant": snap.plant,
        "plant_serial": int(snap.plant_serial),
        "t_s": _number(m.t_s),
        "controller": control.mode,
        "q_rad": finite_list(m.q_rad),
        "qd_rad_s": finite_list(m.qd_rad_s),
        "q_goal_rad": finite_list(q_goal),
        "q_ref_rad": finite_list(q_ref),
        "p_plus_kpa": finite_list(m.p_plus_kpa),
        "p_minus_kpa": finite_list(m.p_minus_kpa),
        "u": finite_list(snap.u),
        "payload_kg": _number(snap.payload_kg),
        "adaptive_law": None if adaptive is None else adaptive.law,
        "theta": None if adaptive is None else [finite_list(t) for t in adaptive.theta_per_link()],
        "estop": bool(snap.estop),
        "paused": bool(snap.paused),
        "faults": fault_names(snap.faults),
        "last_fault": control.last_fault,
        "loop": {
            "loop_rate_hz": _number(stats.loop_rate_hz),
            "real_time_factor": _number(stats.real_time_factor),
            "rate_hz": _number(control.rate_hz),
            "control_rate_hz": _number(control.control_rate_hz),
            "ticks": int(control.ticks),
            "deadline_misses": int(control.deadline_misses),
            "skipped_ticks": int(control.skipped_ticks),
            "deadlines_met": _number(control.deadlines_met),
            "jitter_p99_us": None if deadline is None else _p99(deadline.jitter),
            "latency_p99_us": None if deadline is None else _p99(deadline.latency),
            "start_latency_p99_us": None if deadline is None else _p99(deadline.start_latency),
            "step_time_us": _number(control.step_time_us),
            "median_step_time_us": _number(control.median_step_time_us),
        },
    }


_DECIMAL_RE = re.compile(r"(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def parse_rate_hz(text: str | None) -> float:
    """The ``rate_hz`` query parameter as a number of frames per second, or a ValueError
    saying what is wrong (not a plain decimal number such as ``30`` or ``12.5``: Python's
    ``float`` would also take ``1_0``, `` 30``, ``inf`` or other scripts' digits; outside
    ``MIN_RATE_HZ .. MAX_RATE_HZ``)."""
    if text is None or text == "":
        return DEFAULT_RATE_HZ
    if not _DECIMAL_RE.fullmatch(text):
        raise ValueError(f"rate_hz = {text!r}: must be a number of frames per second")
    rate = float(text)
    if not (MIN_RATE_HZ <= rate <= MAX_RATE_HZ):  # NaN fails this too
        raise ValueError(f"rate_hz = {text}: must be between {MIN_RATE_HZ:g} and {MAX_RATE_HZ:g} frames per second")
    return rate


# -- the producer and its clients ------------------------------------------------------


class _Client:
    """One connected client: its rate, its bounded queue of encoded frames and its counts."""

    def __init__(self, rate_hz: float, queue_frames: int) -> None:
        self.rate_hz = rate_hz
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize=queue_frames)
        self.credit = 1.0  # the first frame goes out at once
        self.dropped = 0
        self.sent = 0

    def offer(self, frame: str) -> None:
        """Queue ``frame``; when the queue is full, drop its oldest frame first (never waits)."""
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(frame)


@dataclass(frozen=True)
class ClientStatus:
    """A connected client as :meth:`TelemetryHub.status` reports it."""

    rate_hz: float
    sent: int
    dropped: int
    queued: int


class TelemetryHub:
    """The one producer of an event loop and its clients (see the module docstring).

    Args:
        sample: returns the frame to send (a dict of JSON types); called once per
            frame period while a client is connected, in the event loop's thread.
        queue_frames: frames waiting per client at most.
    """

    def __init__(self, sample: Callable[[int], dict[str, Any]], *, queue_frames: int = QUEUE_FRAMES) -> None:
        self._sample = sample
        self._queue_frames = queue_frames
        self._clients: list[_Client] = []
        self._task: asyncio.Task | None = None
        self.frames = 0  # frames produced (sampled and encoded) since the hub was made
        self._last_error: str | None = None

    def add(self, rate_hz: float) -> _Client:
        """Register a client asking for ``rate_hz``; starts the producer if it is not running
        (call from the event loop)."""
        client = _Client(rate_hz, self._queue_frames)
        self._clients.append(client)
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._produce(), name="softarm-telemetry")
        return client

    def remove(self, client: _Client) -> None:
        """Forget ``client``; the producer stops after the last one leaves."""
        if client in self._clients:
            self._clients.remove(client)
        if not self._clients and self._task is not None:
            task, self._task = self._task, None  # a client joining now starts a new producer
            task.cancel()  # at once, not after the next period's sleep

    @property
    def producing(self) -> bool:
        """Whether the producer task runs."""
        return self._task is not None

    def status(self) -> list[ClientStatus]:
        """The connected clients: the rate asked, frames sent and dropped, frames waiting."""
        return [ClientStatus(c.rate_hz, c.sent, c.dropped, c.queue.qsize()) for c in list(self._clients)]

    async def _produce(self) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        try:
            while self._clients:
                rate = max(c.rate_hz for c in self._clients)
                due = [c for c in self._clients if c.credit >= 1.0 - 1e-9]
                if due:
                    try:
                        text = json.dumps(self._sample(self.frames), allow_nan=False, separators=(",", ":"))
                    except Exception as err:  # noqa: BLE001 - a bad frame must not end the stream
                        if repr(err) != self._last_error:  # once per distinct error, not 30 times a second
                            self._last_error = repr(err)
                            logger.exception("telemetry frame failed")
                    else:
                        self.frames += 1
                        for client in due:
                            client.credit -= 1.0
                            client.offer(text)
                for client in self._clients:
                    client.credit = min(client.credit + client.rate_hz / rate, 1.0)
                next_t += 1.0 / rate
                now = loop.time()
                if next_t < now - 1.0 / rate:
                    next_t = now  # fell behind (a busy event loop): no burst of frames to catch up
                await asyncio.sleep(max(next_t - now, 0.0))
        finally:
            if self._task is asyncio.current_task():
                self._task = None

    async def serve(self, websocket: WebSocket, rate_hz: float) -> None:
        """Stream to an accepted ``websocket`` until it disconnects or a send fails: a sender
        and a receiver (which only watches for the disconnect) in one task group, so that
        the end of either, or a cancellation from the server, ends both."""
        client = self.add(rate_hz)
        try:
            async with anyio.create_task_group() as group:

                async def send() -> None:
                    try:
                        while True:
                            text = await client.queue.get()
                            await websocket.send_text(text)
                            client.sent += 1
                    except (WebSocketDisconnect, OSError, RuntimeError) as err:  # the client is gone
                        logger.debug("telemetry client gone: %s", err)
                    group.cancel_scope.cancel()

                async def receive() -> None:
                    try:
                        while (await websocket.receive()).get("type") != "websocket.disconnect":
                            pass  # messages from the client are ignored
                    except (WebSocketDisconnect, OSError, RuntimeError) as err:
                        logger.debug("telemetry client gone: %s", err)
                    group.cancel_scope.cancel()

                group.start_soon(send)
                group.start_soon(receive)
        finally:
            self.remove(client)


# -- GET /api/loop ----------------------------------------------------------------------


class SpreadModel(BaseModel):
    p50_us: float = Field(description="median, us")
    p99_us: float = Field(description="99th percentile, us")
    max_us: float = Field(description="largest, us")


class WorstTickModel(BaseModel):
    latency_us: float = Field(description="command written minus due, us")
    start_latency_us: float = Field(description="controller step started minus due, us")
    step_time_us: float = Field(description="the controller step's wall time, us")
    t_s: float = Field(description="sim time of the tick, s")
    mode: str = Field(description="the control mode that ran it")
    wall_s: float = Field(description="server clock when the command was written, s (compare with wall_s)")


class TelemetryClientModel(BaseModel):
    rate_hz: float = Field(description="frames per second asked for")
    sent: int = Field(description="frames sent")
    dropped: int = Field(description="frames dropped because the client read too slowly")
    queued: int = Field(description="frames waiting to be sent")


class LoopResponse(BaseModel):
    t_s: float = Field(description="sim time, s")
    wall_s: float = Field(description="the server's monotonic clock now, s (the worst ticks' wall_s use it)")
    loop_rate_hz: float = Field(description="physics steps per wall second over the last second")
    real_time_factor: float = Field(description="simulated seconds per wall second")
    overruns: int = Field(description="iterations in which the physics loop dropped a backlog")
    mode: str = Field(description="the control mode the loop runs")
    rate_hz: float = Field(description="control rate asked for (300 Hz pneumatic, 200 Hz Baxter)")
    period_us: float = Field(description="control period: the deadline after a tick is due, us")
    control_rate_hz: float = Field(description="control ticks per wall second over the last second")
    ticks: int = Field(description="control ticks run since the mode was selected or the statistics reset")
    ticks_written: int = Field(description="ticks whose command reached the plant (since then)")
    deadline_misses: int = Field(description="ticks whose command was written more than one period after due")
    skipped_ticks: int = Field(description="ticks that did not run because the loop was more than a period late")
    deadlines_met: float | None = Field(
        description="(written - misses) / (written + skipped) since then; null before the first tick"
    )
    window_s: float = Field(description="length of the rolling window of the spreads below, s")
    window_ticks: int = Field(description="ticks written within the window")
    window_misses: int = Field(description="deadline misses within the window")
    start_latency: SpreadModel | None = Field(description="controller step started minus due (window)")
    latency: SpreadModel | None = Field(description="command written minus due (window)")
    jitter: SpreadModel | None = Field(
        description="|interval between two ticks' starts - interval between their due times| (window)"
    )
    step_time: SpreadModel | None = Field(description="the controller step's wall time (window)")
    worst: list[WorstTickModel] = Field(description="the worst latencies since then, worst first")
    scheduler: str | None = Field(
        None, description='what the loop thread got from the scheduler: "fifo 50, cpu 1", "nice -10", '
        '"normal: no permission" (null: a loop that did not ask, in a library runtime)')
    histogram_bin_us: float = Field(description="width of a histogram bin, us")
    histograms: dict[str, list[int]] | None = Field(
        None, description="with ?histograms=true: counts per bin since then of start_latency, latency, jitter, "
        "step_time (trailing empty bins left out; the last bin of the full range holds everything beyond)"
    )
    telemetry_clients: list[TelemetryClientModel] = Field(description="the connected WS /api/telemetry clients")


def _spread_model(spread: Spread | None) -> SpreadModel | None:
    if spread is None:
        return None
    return SpreadModel(p50_us=spread.p50_us, p99_us=spread.p99_us, max_us=spread.max_us)


def _trimmed(counts: np.ndarray) -> list[int]:
    nonzero = np.flatnonzero(counts)
    return [int(v) for v in counts[: nonzero[-1] + 1]] if nonzero.size else []


def loop_response(snap: Snapshot, clients: list[ClientStatus], *, histograms: bool = False) -> LoopResponse:
    """What GET /api/loop answers for ``snap``."""
    control, stats = snap.control, snap.stats
    d = control.deadline
    finite = lambda v: float(v) if math.isfinite(v) else 0.0  # noqa: E731
    return LoopResponse(
        t_s=snap.measurement.t_s,
        wall_s=time.perf_counter(),
        loop_rate_hz=finite(stats.loop_rate_hz),
        real_time_factor=finite(stats.real_time_factor),
        overruns=stats.overruns,
        mode=control.mode,
        rate_hz=control.rate_hz,
        period_us=1e6 / control.rate_hz,
        control_rate_hz=finite(control.control_rate_hz),
        ticks=control.ticks,
        ticks_written=0 if d is None else d.ticks,
        deadline_misses=control.deadline_misses,
        skipped_ticks=control.skipped_ticks,
        deadlines_met=control.deadlines_met,
        window_s=0.0 if d is None else d.window_s,
        window_ticks=0 if d is None else d.window_ticks,
        window_misses=0 if d is None else d.window_misses,
        start_latency=None if d is None else _spread_model(d.start_latency),
        latency=None if d is None else _spread_model(d.latency),
        jitter=None if d is None else _spread_model(d.jitter),
        step_time=None if d is None else _spread_model(d.step_time),
        worst=[] if d is None else [WorstTickModel(**vars(w)) for w in d.worst],
        scheduler=snap.scheduler,
        histogram_bin_us=HISTOGRAM_BIN_US,
        histograms=None if not histograms or d is None else {k: _trimmed(d.histograms[k]) for k in HISTOGRAM_KEYS},
        telemetry_clients=[TelemetryClientModel(**vars(c)) for c in clients],
    )


# -- the router -----------------------------------------------------------------------------


def telemetry_router(runtime: Runtime) -> APIRouter:
    """``WS /api/telemetry``, ``GET /api/loop`` and ``POST /api/loop/reset`` of ``runtime``."""
    router = APIRouter()
    hubs: dict[asyncio.AbstractEventLoop, TelemetryHub] = {}  # one producer per event loop

    def sample(seq: int) -> dict[str, Any]:
        return telemetry_frame(runtime.snapshot(), seq)

    def hub_here() -> TelemetryHub:
        loop = asyncio.get_running_loop()
        for other in [lp for lp in hubs if lp.is_closed()]:
            del hubs[other]  # an event loop that ended (a test client's)
        hub = hubs.get(loop)
        if hub is None:
            hub = hubs[loop] = TelemetryHub(sample)
        return hub

    def clients() -> list[ClientStatus]:
        return [c for hub in list(hubs.values()) for c in hub.status()]

    @router.websocket("/api/telemetry")
    async def telemetry(websocket: WebSocket, rate_hz: str | None = None) -> None:
        """Telemetry frames (JSON text) at ``rate_hz`` (1 to 60, default 30) until the client leaves."""
        await websocket.accept()
        try:
            rate = parse_rate_hz(rate_hz)
        except ValueError as err:
            await websocket.close(code=CLOSE_POLICY_VIOLATION, reason=str(err))
            return
        await hub_here().serve(websocket, rate)

    @router.get("/api/loop", response_model=LoopResponse, tags=["status"])
    def loop_stats(histograms: QueryBool = False) -> LoopResponse:
        """The control loop's timing: deadline misses, skipped ticks, the fraction of deadlines
        met, rolling p50/p99/max of start latency, latency, period jitter and step time, the
        worst ticks; with ``histograms=true`` the histograms since the last reset."""
        return loop_response(runtime.snapshot(), clients(), histograms=histograms)

    @router.post("/api/loop/reset", response_model=LoopResponse, tags=["status"])
    def reset_loop_stats() -> LoopResponse:
        """Start the controller's tick statistics over now (counts, worst ticks, histograms)."""
        runtime.reset_control_stats()
        return loop_response(runtime.snapshot(), clients())

    return router
