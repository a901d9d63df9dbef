"""``softarm bench --load``: does the control loop keep its deadlines while the console is busy?

It starts the console as ``softarm serve`` does, in a subprocess of its own (King Louie
under CT-MPC by default: 300 Hz control over 1 kHz physics, the viser 3D view running
too), on free loopback ports. Then, in two phases measured in the same run:

1. **idle** (``baseline_s``): nobody connected; the loop's statistics are reset at the
   start (``POST /api/loop/reset``) and read at the end (``GET /api/loop?histograms=true``).
2. **load** (``duration_s``): what an operator's browser does, from this process:
   ``clients`` WebSocket clients reading ``WS /api/telemetry`` at ``ws_rate_hz`` and
   parsing every frame (as a page would), one viser client receiving the 3D view's
   messages (as the embedded view would), and ``request_rate_hz`` API requests per
   second on a fixed schedule, a mix of ``GET /api/state``, ``GET /api/gains``,
   ``PATCH /api/gains`` (with the current values: a slider let go without a change)
   and ``GET /api/goal``. Same reset and read around it.

Per phase it reports the achieved control rate, the fraction of deadlines met (a
command written within one period of its tick being due, :mod:`console.deadline`;
target >= 99.5 % at 300 Hz), misses and skipped ticks, p50/p99/max of the tick
period jitter, start latency, completion latency and step time (from the loop's
histograms: exact to one 20 us bin over the whole phase; the largest latency exact),
the physics loop's rate and overruns; under load also the achieved request rate,
request latencies and errors, and each client's frame rate. Then the ratio load/idle.

Beside each phase it records the machine's state: the server process's CPU use, the
load average, and a *reference sleeper*, a separate process that only sleeps 1 ms at a
time and notes how late it wakes. Its *stalled time* (the share of the phase spent in
wake-ups later than one control period) is about the share of deadlines a loop would
miss that did nothing but wait on this machine's scheduler: on a shared machine, a bound
on what no code in the server can do better than.

The server runs in its own process (as ``softarm serve`` does), so the clients here
do not share its interpreter lock, as a browser would not. The machine is shared:
run it more than once before believing one number.
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from console.access import TOKEN_HEADER
from console.deadline import HISTOGRAM_BIN_US, HISTOGRAM_BINS, histogram_spread
from console.ports import free_port

__all__ = ["LoadConfig", "BenchServer", "run_load_bench", "format_load_bench", "DEADLINE_TARGET"]

DEADLINE_TARGET = 0.999
"""The fraction of deadlines a console under load should meet (at 300 Hz; its control loop runs in
a real-time process of its own)."""
_REQUEST_MIX = ("GET /api/state", "GET /api/gains", "PATCH /api/gains", "GET /api/state", "GET /api/goal")
_MAX_IN_FLIGHT = 16  # concurrent requests at most (a browser holds about six connections per host)
_START_TIMEOUT_S = 120.0
_CONNECT_S = 0.5  # the load's clients connect before its measured stretch starts
_LINGER_S = 1.0  # and stay connected this long after it, while its statistics are read
# The machine's own scheduling noise, measured beside each phase by a separate process that does
# nothing but sleep 1 ms and note how late it woke: what no code in the server can do better than.
_SLEEPER = """
import json, sys, time
end = time.perf_counter() + float(sys.argv[1]); period = float(sys.argv[2]); late = []
while (t := time.perf_counter()) < end:
    time.sleep(0.001)
    late.append(time.perf_counter() - t - 0.001)
total = sum(late) + 0.001 * len(late)
stalled = sum(x for x in late if x > period)
late.sort(); n = len(late)
print(json.dumps({"wakes": n, "p50_us": late[n // 2] * 1e6, "p99_us": late[int(n * 0.99)] * 1e6,
                  "max_us": late[-1] * 1e6, "late_by_a_period": sum(x > period for x in late) / n,
                  "stalled_fraction": stalled / total}))
"""


@dataclass(frozen=True)
class LoadConfig:
    """What the load benchmark runs (defaults: the issue's numbers).

    ``cpu_hogs`` CPU-bound processes (a busy loop each) and, with ``chromium``, Debian's
    headless Chromium showing the operator page (its embedded 3D view renders through
    SwiftShader, about a core) run beside the console through the load phase, from
    ``extra_settle_s`` before it (the page loads and its view starts rendering first)."""

    duration_s: float = 60.0
    baseline_s: float = 20.0
    plant: str = "king-louie"
    controller: str = "ct-mpc"
    clients: int = 3
    ws_rate_hz: float = 30.0
    request_rate_hz: float = 50.0
    viser_clients: int = 1
    warm_up_s: float = 2.0
    cpu_hogs: int = 0
    chromium: bool = False
    extra_settle_s: float = 8.0


@dataclass
class _Load:
    """What the load phase's clients saw."""

    frames: list[int] = field(default_factory=list)
    frame_bytes: list[int] = field(default_factory=list)
    frame_errors: list[str] = field(default_factory=list)
    viser_messages: int = 0
    viser_error: str | None = None
    latencies_s: list[float] = field(default_factory=list)
    by_kind: dict[str, int] = field(default_factory=dict)
    errors: int = 0
    error_samples: list[str] = field(default_factory=list)
    last_frame: dict[str, Any] | None = None
    reset: dict[str, Any] = field(default_factory=dict)  # POST /api/loop/reset's answer at the start
    end: dict[str, Any] = field(default_factory=dict)  # GET /api/loop?histograms=true at the end
    cpu_start_s: float | None = None  # the server's CPU seconds at the reset and at the end
    cpu_end_s: float | None = None


class _Sleeper:
    """The reference sleeper (:data:`_SLEEPER`) in a subprocess for ``duration_s``."""

    def __init__(self, duration_s: float, period_s: float) -> None:
        self._proc = subprocess.Popen([sys.executable, "-c", _SLEEPER, repr(duration_s), repr(period_s)],
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    def result(self) -> dict[str, float] | None:
        try:
            out, _ = self._proc.communicate(timeout=30.0)
            return json.loads(out)
        except (subprocess.TimeoutExpired, ValueError):
            self._proc.kill()
            return None


class BenchServer:
    """``softarm serve`` in a subprocess on free loopback ports (``extra_args``: more of its
    options, e.g. ``--hardware FILE``); a context manager."""

    def __init__(self, cfg: LoadConfig, extra_args: tuple[str, ...] = ()) -> None:
        self._extra_args = tuple(extra_args)
        self.port = free_port()
        self.viser_port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.token = secrets.token_urlsafe(24)
        self.headers = {TOKEN_HEADER: self.token}  # what every request of the bench's clients carries
        self._cfg = cfg
        self._log = tempfile.NamedTemporaryFile("w+", prefix="softarm-bench-load-", suffix=".log", delete=False)
        # the server records as a real console does, into a folder of its own (removed afterwards)
        self._recordings = tempfile.TemporaryDirectory(prefix="softarm-bench-load-recordings-")
        self._proc: subprocess.Popen | None = None

    def serve_args(self) -> list[str]:
        """The ``softarm serve`` arguments of this server. The token is given as
        ``--token=TOKEN``: one in 64 random tokens starts with ``-``, which argparse would
        read as an option after a separate ``--token``."""
        return [
            "serve", "--plant", self._cfg.plant, "--controller", self._cfg.controller, "--host", "127.0.0.1",
            "--port", str(self.port), "--viser-port", str(self.viser_port),
            "--recordings-dir", self._recordings.name, f"--token={self.token}", *self._extra_args,
        ]

    def __enter__(self) -> BenchServer:
        env = dict(os.environ)
        env["OPENBLAS_NUM_THREADS"] = "1"
        env.pop("SOFTARM_TOKEN", None)  # the token is the one given here: the bench's PATCHes carry it
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "console.cli", *self.serve_args()], stdout=self._log, stderr=subprocess.STDOUT,
            env=env,
        )
        deadline = time.monotonic() + _START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"softarm serve exited with status {self._proc.returncode}:\n{self.log_tail()}")
            try:
                health = httpx.get(f"{self.base_url}/api/health", timeout=2.0).json()
                if health.get("status") == "ok":
                    self.viser_url = health.get("viser_url") or f"http://127.0.0.1:{self.viser_port}"
                    return self
            except (httpx.HTTPError, ValueError):
                pass
            time.sleep(0.2)
        self.__exit__()
        raise RuntimeError(f"softarm serve did not answer within {_START_TIMEOUT_S:g} s:\n{self.log_tail()}")

    def cpu_s(self) -> float | None:
        """CPU seconds the console's processes (the UI process and its loop process) have used so
        far (Linux: /proc; None elsewhere)."""
        if self._proc is None:
            return None
        total = 0.0
        for pid in (self._proc.pid, *self.children()):
            cpu = _cpu_s(pid)
            if cpu is None:
                return None
            total += cpu
        return total

    def loop_cpu_s(self) -> float | None:
        """CPU seconds of the loop process alone (None without /proc, or before it runs)."""
        children = self.children()
        return _cpu_s(children[0]) if children else None

    def children(self) -> list[int]:
        """The server process's children: its loop process."""
        if self._proc is None:
            return []
        try:
            return [int(p) for p in Path(f"/proc/{self._proc.pid}/task/{self._proc.pid}/children").read_text().split()]
        except (OSError, ValueError):
            return []

    @property
    def operator_url(self) -> str:
        """The operator page's URL with the token, as softarm serve prints it for a token it made."""
        return f"{self.base_url}/?token={self.token}"

    def log_tail(self, lines: int = 30) -> str:
        self._log.flush()
        return "\n".join(Path(self._log.name).read_text(errors="replace").splitlines()[-lines:])

    def __exit__(self, *exc: object) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # serve's clean stop
            try:
                proc.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10.0)
        self._log.close()
        Path(self._log.name).unlink(missing_ok=True)
        self._recordings.cleanup()


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium (``make test`` installs it)."""
_CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1400,900")


class _ExtraLoads:
    """The load phase's extra loads (:class:`LoadConfig`): busy loops and a rendering browser."""

    def __init__(self, cfg: LoadConfig, url: str) -> None:
        self._cfg = cfg
        self._url = url
        self._procs: list[subprocess.Popen] = []
        self._profile: tempfile.TemporaryDirectory | None = None

    def __enter__(self) -> _ExtraLoads:
        for _ in range(self._cfg.cpu_hogs):
            self._procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
        if self._cfg.chromium:
            if not CHROMIUM.exists():
                raise RuntimeError(f"--chromium needs Debian's Chromium at {CHROMIUM} (`make chromium`)")
            self._profile = tempfile.TemporaryDirectory(prefix="softarm-bench-chromium-")
            self._procs.append(subprocess.Popen(
                [str(CHROMIUM), *_CHROMIUM_ARGS, f"--user-data-dir={self._profile.name}", self._url],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        if self._procs:
            time.sleep(self._cfg.extra_settle_s)  # the page loads, its 3D view starts rendering
            dead = [p.args for p in self._procs if p.poll() is not None]
            if dead:
                raise RuntimeError(f"an extra load exited at once: {dead[0]}")
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self._procs:
            proc.terminate()
        for proc in self._procs:
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
        if self._profile is not None:
            self._profile.cleanup()


def _get_loop(client: httpx.Client, histograms: bool = False) -> dict[str, Any]:
    response = client.get("/api/loop", params={"histograms": "true"} if histograms else None)
    response.raise_for_status()
    return response.json()


def _phase_stats(
    start: dict[str, Any], end: dict[str, Any], cpu_s: tuple[float | None, float | None] = (None, None)
) -> dict[str, Any]:
    """One phase's loop figures from the ``/api/loop`` answers at its start (just after the
    reset) and its end (with the histograms); ``cpu_s``: the server's CPU seconds then."""
    wall_s = end["wall_s"] - start["wall_s"]
    cpu0, cpu1 = cpu_s
    hist = end["histograms"] or {}

    def spread(key: str) -> dict[str, float] | None:
        s = histogram_spread(hist.get(key, []))
        return None if s is None else {"p50_us": s.p50_us, "p99_us": s.p99_us, "max_us": s.max_us}

    latency = spread("latency")
    if latency is not None and end["worst"]:
        latency["max_us"] = end["worst"][0]["latency_us"]  # exact
    due = end["ticks_written"] + end["skipped_ticks"]
    return {
        "wall_s": wall_s,
        "control_rate_hz": end["ticks"] / wall_s if wall_s > 0 else 0.0,
        "rate_hz": end["rate_hz"],
        "ticks": end["ticks"],
        "ticks_written": end["ticks_written"],
        "ticks_due": due,
        "deadlines_met": end["deadlines_met"],
        "deadline_misses": end["deadline_misses"],
        "skipped_ticks": end["skipped_ticks"],
        "jitter": spread("jitter"),
        "start_latency": spread("start_latency"),
        "latency": latency,
        "step_time": spread("step_time"),
        "loop_rate_hz": end["loop_rate_hz"],
        "real_time_factor": end["real_time_factor"],
        "overruns": end["overruns"] - start["overruns"],
        "worst": end["worst"][:5],
        "histogram_bin_us": end["histogram_bin_us"],
        "histograms": hist,  # counts per bin over the phase (GET /api/loop?histograms=true)
        # the machine's state: a shared machine's other work shows up in every number above
        "server_cpu_pct": None if cpu0 is None or cpu1 is None or wall_s <= 0 else 100.0 * (cpu1 - cpu0) / wall_s,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "reference_sleeper": None,  # filled in by run_load_bench
    }


async def _ws_reader(url: str, start_at: float, stop_at: float, load: _Load, index: int) -> None:
    """A telemetry client: parses every frame (as the page does); counts those from ``start_at`` on."""
    from websockets.asyncio.client import connect

    loop = asyncio.get_running_loop()
    try:
        async with connect(url, max_size=None, open_timeout=20) as ws:
            while (remaining := stop_at + _LINGER_S - loop.time()) > 0:
                try:
                    text = await asyncio.wait_for(ws.recv(), timeout=remaining)
                except asyncio.TimeoutError:
                    break
                frame = json.loads(text)
                if start_at <= loop.time() < stop_at:
                    load.frames[index] += 1
                    load.frame_bytes[index] += len(text)
                load.last_frame = frame
    except Exception as err:  # noqa: BLE001 - reported in the table
        load.frame_errors.append(f"client {index + 1}: {type(err).__name__}: {err}")


async def _viser_reader(url: str, start_at: float, stop_at: float, load: _Load) -> None:
    """A viser client: receives everything the 3D view sends to a browser tab (and drops it)."""
    import viser
    from websockets.asyncio.client import connect

    loop = asyncio.get_running_loop()
    ws_url = url.replace("http://", "ws://")
    try:
        async with connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,  # type: ignore[list-item]
                           open_timeout=20) as ws:
            while (remaining := stop_at + _LINGER_S - loop.time()) > 0:
                try:
                    await asyncio.wait_for(ws.recv(), timeout=remaining)
                except asyncio.TimeoutError:
                    break
                if start_at <= loop.time() < stop_at:  # not the scene's initial burst
                    load.viser_messages += 1
    except Exception as err:  # noqa: BLE001
        load.viser_error = f"{type(err).__name__}: {err}"


async def _api_driver(base_url: str, rate_hz: float, start_at: float, stop_at: float, load: _Load,
                      headers: dict[str, str]) -> None:
    """Requests on a fixed schedule (request i at ``start_at + i / rate_hz``), at most
    ``_MAX_IN_FLIGHT`` at once: a server that falls behind lowers the achieved rate."""
    loop = asyncio.get_running_loop()
    limits = httpx.Limits(max_connections=_MAX_IN_FLIGHT, max_keepalive_connections=_MAX_IN_FLIGHT)
    async with httpx.AsyncClient(base_url=base_url, timeout=10.0, limits=limits, headers=headers) as client:
        gains = (await client.get("/api/gains")).json()
        slots = asyncio.Semaphore(_MAX_IN_FLIGHT)
        pending: set[asyncio.Task] = set()

        async def one(kind: str) -> None:
            method, path = kind.split(" ", 1)
            t0 = time.perf_counter()
            try:
                if method == "PATCH":
                    response = await client.patch(path, json=gains)
                else:
                    response = await client.get(path)
                ok = response.status_code < 400
                if ok:
                    response.json()
                elif len(load.error_samples) < 5:
                    load.error_samples.append(f"{kind}: {response.status_code} {response.text[:120]}")
            except httpx.HTTPError as err:
                ok = False
                if len(load.error_samples) < 5:
                    load.error_samples.append(f"{kind}: {type(err).__name__}: {err}")
            finally:
                slots.release()
            if ok:
                load.latencies_s.append(time.perf_counter() - t0)
                load.by_kind[kind] = load.by_kind.get(kind, 0) + 1
            else:
                load.errors += 1

        i = 0
        while True:
            due = start_at + i / rate_hz
            if due >= stop_at:
                break
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            await slots.acquire()
            if loop.time() >= stop_at:
                slots.release()
                break
            task = asyncio.create_task(one(_REQUEST_MIX[i % len(_REQUEST_MIX)]))
            pending.add(task)
            task.add_done_callback(pending.discard)
            i += 1
        if pending:
            await asyncio.wait(pending, timeout=10.0)


async def _progress(stop_at: float, duration_s: float, load: _Load, on_progress: Callable[[float, dict], None]) -> None:
    loop = asyncio.get_running_loop()
    start = stop_at - duration_s
    while (now := loop.time()) < stop_at:
        frame = load.last_frame or {}
        on_progress(min(max(now - start, 0.0), duration_s), frame.get("loop") or {})
        await asyncio.sleep(min(0.5, max(stop_at - now, 0.0)))
    on_progress(duration_s, (load.last_frame or {}).get("loop") or {})


async def _run_load(
    server: BenchServer, cfg: LoadConfig, on_progress: Callable[[float, dict], None] | None
) -> _Load:
    """The load phase: the clients connect, and ``cfg.duration_s`` later it ends; what they
    saw from ``_CONNECT_S`` after the start on is counted (the connections are open by then)."""
    loop = asyncio.get_running_loop()
    load = _Load(frames=[0] * cfg.clients, frame_bytes=[0] * cfg.clients)
    ws_url = server.base_url.replace("http://", "ws://") + f"/api/telemetry?rate_hz={cfg.ws_rate_hz:g}"
    start_at = loop.time() + _CONNECT_S
    stop_at = start_at + cfg.duration_s
    tasks = [asyncio.ensure_future(_ws_reader(ws_url, start_at, stop_at, load, i)) for i in range(cfg.clients)]
    tasks += [asyncio.ensure_future(_viser_reader(server.viser_url, start_at, stop_at, load)) for _ in range(cfg.viser_clients)]
    tasks.append(asyncio.ensure_future(_api_driver(server.base_url, cfg.request_rate_hz, start_at, stop_at, load,
                                                   server.headers)))
    tasks.append(asyncio.ensure_future(_reset_and_read(server, start_at, stop_at, load)))
    if on_progress is not None:
        tasks.append(asyncio.ensure_future(_progress(stop_at, cfg.duration_s, load, on_progress)))
    await asyncio.gather(*tasks)
    return load


async def _reset_and_read(server: BenchServer, start_at: float, stop_at: float, load: _Load) -> None:
    """Start the loop's statistics over when the measured stretch starts, and read them (with
    the histograms) when it ends, while the clients are still connected."""
    loop = asyncio.get_running_loop()
    async with httpx.AsyncClient(base_url=server.base_url, timeout=10.0, headers=server.headers) as client:
        await asyncio.sleep(max(start_at - loop.time(), 0.0))
        response = await client.post("/api/loop/reset")
        response.raise_for_status()
        load.reset = response.json()
        load.cpu_start_s = server.cpu_s()
        await asyncio.sleep(max(stop_at - loop.time(), 0.0))
        response = await client.get("/api/loop", params={"histograms": "true"})
        response.raise_for_status()
        load.end = response.json()
        load.cpu_end_s = server.cpu_s()


def _ratio(load: float | None, idle: float | None) -> float | None:
    if load is None or idle is None or idle == 0:
        return None
    return load / idle


def run_load_bench(
    cfg: LoadConfig = LoadConfig(),
    *,
    json_path: Path | None = None,
    on_phase: Callable[[str, float], Callable[[float, dict], None] | None] | None = None,
) -> dict[str, Any]:
    """Both phases in one run (see the module docstring); the result is also written to
    ``json_path`` when given.

    Args:
        cfg: durations, plant, controller, client counts and rates.
        json_path: where to write the result as JSON.
        on_phase: called with a phase's name ("idle", "load") and length before it runs;
            returns a progress callback (elapsed s, the latest telemetry frame's ``loop``) or None.
    """
    if cfg.duration_s <= 0 or cfg.baseline_s <= 0:
        raise ValueError(f"duration and baseline must be > 0 s, got {cfg.duration_s}, {cfg.baseline_s}")
    with BenchServer(cfg) as server, httpx.Client(base_url=server.base_url, timeout=10.0, headers=server.headers) as client:
        time.sleep(cfg.warm_up_s)  # the first ticks after the start are not the steady state
        # idle
        progress = on_phase("idle", cfg.baseline_s) if on_phase else None
        start = client.post("/api/loop/reset").json()
        sleeper = _Sleeper(cfg.baseline_s, 1.0 / start["rate_hz"])
        cpu0 = server.cpu_s()
        t_end = time.monotonic() + cfg.baseline_s
        while (now := time.monotonic()) < t_end:
            time.sleep(min(0.5, t_end - now))
            if progress:
                progress(cfg.baseline_s - max(t_end - time.monotonic(), 0.0), {})
        idle = _phase_stats(start, _get_loop(client, histograms=True), (cpu0, server.cpu_s()))
        idle["reference_sleeper"] = sleeper.result()
        # load
        with _ExtraLoads(cfg, server.operator_url):
            progress = on_phase("load", cfg.duration_s) if on_phase else None
            sleeper = _Sleeper(cfg.duration_s + _CONNECT_S, 1.0 / start["rate_hz"])
            load = asyncio.run(_run_load(server, cfg, progress))
        end = load.end
        loaded = _phase_stats(load.reset, end, (load.cpu_start_s, load.cpu_end_s))
        loaded["reference_sleeper"] = sleeper.result()
        ran_s = cfg.duration_s
        requests = len(load.latencies_s)
        lat_ms = np.asarray(load.latencies_s) * 1e3
        loaded.update({
            "requests": requests,
            "request_rate_hz": requests / ran_s,
            "request_errors": load.errors,
            "request_error_samples": load.error_samples,
            "requests_by_kind": load.by_kind,
            "request_latency_ms": None if requests == 0 else {
                "p50": float(np.percentile(lat_ms, 50)), "p99": float(np.percentile(lat_ms, 99)),
                "max": float(lat_ms.max()),
            },
            "ws_frame_rates_hz": [n / ran_s for n in load.frames],
            "ws_frame_bytes_mean": [b / n if n else None for n, b in zip(load.frames, load.frame_bytes)],
            "ws_errors": load.frame_errors,
            "viser_messages_per_s": load.viser_messages / ran_s,
            "viser_error": load.viser_error,
            "telemetry_clients_on_server": end["telemetry_clients"],
        })
    ratio = {}
    for key in ("control_rate_hz", "deadlines_met"):
        ratio[key] = _ratio(loaded[key], idle[key])
    for key in ("jitter", "start_latency", "latency", "step_time"):
        for q in ("p50_us", "p99_us", "max_us"):
            a, b = loaded[key] and loaded[key][q], idle[key] and idle[key][q]
            capped = any(v is not None and abs(v - HISTOGRAM_BINS * HISTOGRAM_BIN_US) < 1e-6 for v in (a, b))
            ratio[f"{key}_{q}"] = None if capped else _ratio(a, b)  # beyond the histogram: no ratio
    doc = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count()},
        "config": {**vars(cfg), "request_mix": list(_REQUEST_MIX), "deadline_target": DEADLINE_TARGET},
        "idle": idle,
        "load": loaded,
        "ratio": ratio,
    }
    if json_path is not None:
        json_path.write_text(json.dumps(doc, indent=2))
    return doc


def _us(value: float) -> str:
    """A histogram value, us; the top bin's edge reads as "beyond" it."""
    top = HISTOGRAM_BINS * HISTOGRAM_BIN_US
    return f">{top:.0f}" if abs(value - top) < 1e-6 else f"{value:.0f}"


def _triple(s: dict | None) -> str:
    if s is None:
        return "-"
    return f"{_us(s['p50_us'])} / {_us(s['p99_us'])} / {_us(s['max_us'])}"


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _sleeper_pct(phase: dict[str, Any]) -> str:
    ref = phase.get("reference_sleeper")
    return "-" if not ref else f"{100.0 * ref['stalled_fraction']:.2f}"


def _sleeper_spread(phase: dict[str, Any]) -> str:
    ref = phase.get("reference_sleeper")
    return "-" if not ref else f"{ref['p99_us']:.0f} / {ref['max_us']:.0f}"


def format_load_bench(doc: dict[str, Any]) -> str:
    """The table ``softarm bench --load`` prints."""
    cfg, idle, load, ratio = doc["config"], doc["idle"], doc["load"], doc["ratio"]
    met = lambda s: None if s["deadlines_met"] is None else 100.0 * s["deadlines_met"]  # noqa: E731
    rows: list[tuple[str, str, str, str]] = [
        ("control rate, Hz (asked %g)" % idle["rate_hz"], _fmt(idle["control_rate_hz"], ".1f"),
         _fmt(load["control_rate_hz"], ".1f"), _fmt(ratio["control_rate_hz"], ".3f")),
        (f"deadlines met, % (target {100 * cfg['deadline_target']:.1f})", _fmt(met(idle), ".2f"),
         _fmt(met(load), ".2f"), _fmt(ratio["deadlines_met"], ".4f")),
        ("ticks due", str(idle["ticks_due"]), str(load["ticks_due"]), ""),
        ("deadline misses", str(idle["deadline_misses"]), str(load["deadline_misses"]), ""),
        ("skipped ticks", str(idle["skipped_ticks"]), str(load["skipped_ticks"]), ""),
    ]
    for key, label in (("jitter", "tick jitter"), ("start_latency", "start latency"),
                       ("latency", "latency (command written)"), ("step_time", "controller step")):
        r = " / ".join(_fmt(ratio[f"{key}_{q}"], ".2f") for q in ("p50_us", "p99_us", "max_us"))
        rows.append((f"{label} p50/p99/max, us", _triple(idle[key]), _triple(load[key]), r))
    rows += [
        ("physics loop, Hz / overruns", f"{idle['loop_rate_hz']:.0f} / {idle['overruns']}",
         f"{load['loop_rate_hz']:.0f} / {load['overruns']}", ""),
        ("server process CPU (UI + loop processes), % of one core", _fmt(idle["server_cpu_pct"], ".0f"),
         _fmt(load["server_cpu_pct"], ".0f"),
         _fmt(_ratio(load["server_cpu_pct"], idle["server_cpu_pct"]), ".2f")),
        ("machine load average (1 min, %d CPUs)" % (doc["machine"]["cpus"] or 0),
         _fmt(idle["load_average_1min"], ".2f"), _fmt(load["load_average_1min"], ".2f"), ""),
        ("reference sleeper: time stalled > 1 period, %", _sleeper_pct(idle), _sleeper_pct(load), ""),
        ("reference sleeper: lateness p99 / max, us", _sleeper_spread(idle), _sleeper_spread(load), ""),
        ("API requests/s (asked %g)" % cfg["request_rate_hz"], "-", _fmt(load["request_rate_hz"], ".1f"), ""),
        ("API latency p50/p99/max, ms", "-", "-" if load["request_latency_ms"] is None else
         "{p50:.1f} / {p99:.1f} / {max:.1f}".format(**load["request_latency_ms"]), ""),
        ("API errors", "-", str(load["request_errors"]), ""),
        ("WS frames/s per client (asked %g)" % cfg["ws_rate_hz"], "-",
         " ".join(f"{r:.1f}" for r in load["ws_frame_rates_hz"]), ""),
        ("viser messages/s (%d client)" % cfg["viser_clients"], "-", _fmt(load["viser_messages_per_s"], ".1f"), ""),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows + [("", f"idle ({cfg['baseline_s']:g} s)", "", "")])
    w2 = max(len(r[2]) for r in rows + [("", "", f"load ({cfg['duration_s']:g} s)", "")])
    head = (f"{cfg['plant']} under {cfg['controller']}, served by `softarm serve` (subprocess, viser on); load: "
            f"{cfg['clients']} telemetry clients at {cfg['ws_rate_hz']:g} Hz, {cfg['viser_clients']} viser client, "
            f"{cfg['request_rate_hz']:g} API requests/s"
            + (f", {cfg['cpu_hogs']} CPU-bound process{'es' if cfg['cpu_hogs'] > 1 else ''}" if cfg["cpu_hogs"] else "")
            + (", Chromium showing the operator page" if cfg["chromium"] else ""))
    lines = [head, "",
             f"{'':<{w0}}  {'idle (%g s)' % cfg['baseline_s']:>{w1}}  {'load (%g s)' % cfg['duration_s']:>{w2}}  load/idle"]
    lines += [f"{a:<{w0}}  {b:>{w1}}  {c:>{w2}}  {d}" for a, b, c, d in rows]
    problems = list(load["ws_errors"]) + ([f"viser: {load['viser_error']}"] if load["viser_error"] else [])
    problems += load["request_error_samples"]
    if problems:
        lines += ["", "errors:"] + [f"  {p}" for p in problems]
    if load["worst"]:
        lines += ["", "worst ticks under load (latency us, start latency us, step us, sim t s, mode):"]
        lines += [f"  {w['latency_us']:8.0f} {w['start_latency_us']:8.0f} {w['step_time_us']:8.0f} "
                  f"{w['t_s']:9.3f}  {w['mode']}" for w in load["worst"]]
    verdict = load["deadlines_met"] is not None and load["deadlines_met"] >= cfg["deadline_target"]
    lines += ["", f"deadlines met under load: {_fmt(met(load), '.2f')} % -> "
              f"{'meets' if verdict else 'MISSES'} the {100 * cfg['deadline_target']:.1f} % target"]
    return "\n".join(lines)
