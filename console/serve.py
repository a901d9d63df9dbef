"""``softarm serve``: the control loop in a process of its own, the viser view and the REST API.

:func:`serve` starts the loop process (:mod:`console.loop.process`: the plant, the
runtime's real-time loop, the recorder), then, in this process (the UI process), the viser
view and the REST API over a :class:`~console.loop.client.RuntimeClient`; it reports their
URLs, and blocks until SIGINT (Ctrl-C) or SIGTERM; then it stops uvicorn, the viewer and
the loop process, in that order, so both ports are free when it returns. A second signal
during that stop raises KeyboardInterrupt (the impatient operator's way out). uvicorn runs
in a thread of its own: its signal handling would re-raise SIGINT at the end, and the main
thread is the only one that can receive signals.

If the loop process dies, this process stays up and says so (``/api/health``'s
``loop_gone``, the pages); the robot's own heartbeat timeout puts it in its safe state.
If this process dies, the loop process engages the e-stop and exits cleanly.
"""

from __future__ import annotations

import gc
import logging
import signal
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

import uvicorn

from console.access import TOKEN_QUERY, AccessPolicy, check_serve_access
from console.app import create_app
from console.control import DEFAULT_MODE
from console.loop.client import LOOP_GONE_MESSAGE, RuntimeClient
from console.loop.process import LoopConfig, LoopProcess
from console.presets import PresetStore
from console.recorder import DEFAULT_RECORDINGS_DIR
from console.viewer import Viewer

__all__ = ["PortInUseError", "ServeUrls", "bind_socket", "serve"]

logger = logging.getLogger(__name__)

_WILDCARD_HOSTS = ("", "0.0.0.0", "::")


class PortInUseError(OSError):
    """The port asked for the REST API is taken."""


@dataclass(frozen=True)
class ServeUrls:
    """Where a running console can be reached.

    Attributes:
        console_url: the operator page.
        viser_url: the 3D view (view-only without the token).
        docs_url: the API docs.
        operator_url: the operator page with the operator token in its query (what a notebook
            server prints: opening it makes the tab an operator); ``console_url`` without a token.
    """

    console_url: str
    viser_url: str
    docs_url: str
    operator_url: str = ""


def bind_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` for uvicorn (port 0: any free port).

    Raises:
        PortInUseError: the port is taken, with a message saying what to do.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto IPPROTO_TCP, not the default 0: accepted connections inherit it, and asyncio sets
    # TCP_NODELAY only on sockets that say TCP. Without it Nagle held every keep-alive response's
    # body for the client's delayed ACK: each API request after a connection's first took ~44 ms.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        raise PortInUseError(
            f"cannot serve the console on {host}:{port}: {err.strerror or err}. "
            "Is another `softarm serve` running? Choose another port with --port."
        ) from err
    # Listen at once: a bound socket that does not listen yet can be bound again by another
    # SO_REUSEADDR server, and viser, moving up from a taken --viser-port, took the API's port so.
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def _url(host: str, port: int, path: str = "") -> str:
    shown = "127.0.0.1" if host in _WILDCARD_HOSTS else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"http://{shown}:{port}{path}"


def serve(
    plant: str = "king-louie",
    *,
    controller: str = DEFAULT_MODE,
    host: str = "127.0.0.1",
    port: int = 8000,
    viser_port: int = 8080,
    on_ready: Callable[[ServeUrls, RuntimeClient], None] | None = None,
    stop_event: threading.Event | None = None,
    token: str | None = None,
    recordings_dir: str | None = None,
    record: bool = True,
    record_rate: str = "control",
    keep_recordings_gb: float | None = None,
    keep_recordings_days: float | None = None,
    hardware_file: str | None = None,
    calibration_file: str | None = None,
    allow_hosts: Sequence[str] = (),
) -> None:
    """Run the console until SIGINT/SIGTERM (or ``stop_event``), then stop cleanly.

    Args:
        plant: the plant to start with.
        controller: the control mode to start with ("ct-mpc" by default, or
            "open-loop", "fs-mpc", "ts-mpc", "integrator").
        host: interface both servers listen on.
        port: REST API and operator page port (fails if taken; 0 picks one).
        viser_port: first port viser tries (it moves up to the next free one).
        on_ready: called with the URLs and the runtime (in the loop process) once both servers
            accept connections.
        stop_event: set it to stop (besides the signals); for embedding.
        token: the operator token that state-changing requests (REST API) and viser
            clients must give (:mod:`console.access`); required unless ``host`` is loopback
            (``softarm serve`` makes one unless told ``--no-token``; None here: no token).
        allow_hosts: ``Host`` names accepted besides loopback and ``host`` (``--allow-host``).
        recordings_dir: where each run's rerun recording goes (default ``recordings/``), with the
            theta files and presets in its ``theta`` and ``presets`` folders.
        record: record every run (:mod:`console.recorder`); False: nothing is written.
        record_rate: what a recorded row is: ``"control"`` (one per control tick) or ``"physics"``
            (one per physics step; :data:`console.recorder.RECORD_RATES`).
        keep_recordings_gb, keep_recordings_days: keep the newest this many GB of live recordings,
            or those of the last this many days, and remove the rest (:mod:`console.retention`;
            None for both: keep every one). The recording being written is never removed.
        hardware_file: drive the real robot of this hardware file (plant/hardware/examples/)
            instead of a simulated ``plant``: the loop process connects to it after the
            controllers' warm-up (no heartbeat gap meanwhile) and before its loop starts.
        calibration_file: the robot's zero-pose calibration (with ``hardware_file``).

    Raises:
        PortInUseError: ``port`` is taken.
        AccessError (a ValueError): a non-loopback ``host`` without a token, or a short token.
        LoopStartError: the loop process could not start (an unknown plant or controller, a
            robot that is not there or does not match its file); nothing was left running.
    """
    token = check_serve_access(host, token)
    policy = AccessPolicy.for_serve(host, token, allow_hosts=allow_hosts)  # before anything starts
    stop = stop_event or threading.Event()
    sock = bind_socket(host, port)
    policy = policy.serving(sock.getsockname()[1])
    loop: LoopProcess | None = None
    runtime: RuntimeClient | None = None
    viewer: Viewer | None = None
    server: uvicorn.Server | None = None
    server_thread: threading.Thread | None = None
    rerun_viewer = None  # the recordings API's rerun web viewer (console.api_recordings)
    experiments = None  # the experiment jobs (console.api_experiments)
    tuning = None  # the tuning studies (console.api_tuning)
    previous_handlers: dict[int, object] = {}

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        if stop.is_set():  # a second Ctrl-C: give up on the clean stop
            raise KeyboardInterrupt
        logger.info("got %s, stopping", signal.Signals(signum).name)
        stop.set()

    try:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous_handlers[sig] = signal.signal(sig, on_signal)
        # theta files and presets live beside the recordings (recordings/theta, recordings/presets)
        folder = Path(recordings_dir) if recordings_dir is not None else DEFAULT_RECORDINGS_DIR
        loop = LoopProcess(LoopConfig(
            plant=plant, controller=controller, record=record, recordings_dir=str(folder),
            record_rate=record_rate, keep_recordings_gb=keep_recordings_gb, keep_recordings_days=keep_recordings_days,
            hardware_file=hardware_file, calibration_file=calibration_file,
        )).start()
        runtime = loop.client()
        presets = PresetStore(folder / "presets")
        viewer = Viewer(runtime, host=host, port=viser_port, presets=presets, policy=policy)
        viewer.start()
        if stop.is_set():  # interrupted while starting
            return
        api_port = sock.getsockname()[1]
        console_url = _url(host, api_port, "/")
        urls = ServeUrls(
            console_url=console_url,
            viser_url=_url(host, viewer.port),
            docs_url=_url(host, api_port, "/docs"),
            operator_url=console_url if token is None else f"{console_url}?{TOKEN_QUERY}={urllib.parse.quote(token, safe='')}",
        )
        app = create_app(runtime, urls.viser_url, presets=presets, policy=viewer.policy)
        rerun_viewer = app.state.rerun_viewer  # stopped below, with the servers
        experiments = app.state.experiments  # running experiment processes, stopped below
        tuning = app.state.tuning  # a running tuning study, interrupted below (resumable)
        config = uvicorn.Config(
            app, log_level="warning", access_log=False, timeout_graceful_shutdown=3, lifespan="off",
            # telemetry frames are ~1 kB of JSON: compressing them per client costs more than it
            # saves on loopback or a lab network
            ws_per_message_deflate=False,
        )
        server = uvicorn.Server(config)
        server_thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name="softarm-uvicorn", daemon=True
        )
        server_thread.start()
        while not server.started and server_thread.is_alive() and not stop.is_set():
            time.sleep(0.02)
        if not server.started:
            if not stop.is_set():
                raise RuntimeError("the REST API server did not start (see the log above)")
            return
        # Everything is loaded (numpy, viser, FastAPI, the URDF): a full garbage collection walks
        # all of it; frozen, it is left out of every collection (the loop process does the same).
        gc.collect()
        gc.freeze()
        if on_ready is not None:
            on_ready(urls, runtime)
        loop_seen = True
        while not stop.wait(0.25):
            if not server_thread.is_alive():
                logger.error("the REST API server stopped unexpectedly")
                break
            if loop_seen and not loop.alive:
                loop_seen = False
                logger.error("%s; the pages say so until you stop softarm serve", LOOP_GONE_MESSAGE)
    finally:
        if server is not None:
            server.should_exit = True
        if server_thread is not None and server_thread.is_alive():
            server_thread.join(timeout=5.0)
        if viewer is not None:
            viewer.stop()
        if rerun_viewer is not None:
            rerun_viewer.close()
        if experiments is not None:
            experiments.close()  # no experiment process outlives the console
        if tuning is not None:
            tuning.close()
        if runtime is not None:
            runtime.stop()
        if loop is not None:
            loop.stop()  # finishes the recording and closes the robot's connection
        sock.close()
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
