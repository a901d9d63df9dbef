"""The control loop in a process of its own: :class:`LoopProcess` (the UI's handle) and its child.

``softarm serve`` runs two processes. The *loop process* (this module's ``main``, started
as ``python -m console.loop.process``) owns time and the robot: the plant (simulator or
rosbridge bridge), the runtime's real-time loop thread (controller, goal script, e-stop,
watchdog) and the recorder's writer. The *UI process* owns people: FastAPI, viser and the
telemetry, which reach the loop through :class:`~console.loop.client.RuntimeClient`:
requests over :mod:`console.loop.rpc`, state off :mod:`console.loop.board`. Nothing the UI
does (a slow request, a rendering browser, a garbage collection, a crash) holds the loop's
interpreter lock.

The loop process:

- reads its configuration (JSON, one line) from stdin, builds and starts the runtime
  (its loop thread asks for real-time scheduling, :mod:`console.loop.realtime`), freezes
  its start-up heap against garbage-collection pauses, and prints ``ready {...}`` (or
  ``error <why>``) on stdout;
- listens for requests on a Unix-domain socket in a private folder,
  ``<tmp>/softarm-<uid>/loop-<pid>/`` (``rpc.sock`` and its key, both readable by this
  user only): the UI, and ``softarm estop`` from a terminal when the UI hangs
  (:func:`engage_estop_everywhere`);
- posts a snapshot on the board every :data:`POST_PERIOD_S` and after every change;
- ignores SIGINT (Ctrl-C reaches both processes; the UI stops the loop in order);
- when stdin closes without a ``shutdown`` first (the UI process died), engages the
  e-stop ("the UI process is gone"), holds it for :data:`UI_GONE_HOLD_S`, and exits
  cleanly: the recording is finished, the robot's connection closed (its own heartbeat
  timeout keeps it safe from then on).
"""

from __future__ import annotations

import gc
import json
import logging
import os
import secrets
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from console.loop.api import CALLS, CHANGES, PROPERTIES, RECORDER_CALLS
from console.loop.board import BoardWriter
from console.loop.rpc import RpcClient, RpcServer

__all__ = ["LoopConfig", "LoopProcess", "LoopStartError", "POST_PERIOD_S", "UI_GONE_HOLD_S", "LOOP_SWITCH_INTERVAL_S",
           "consoles_of_this_user", "engage_estop_everywhere"]

logger = logging.getLogger(__name__)

POST_PERIOD_S = 0.02
"""How often the loop process posts its snapshot on the board (50 Hz: the 3D view moves at 30)."""
LOOP_SWITCH_INTERVAL_S = 0.0002
"""The loop process's GIL switch interval (Python's default is 5 ms, the UI's 1 ms): how long
the loop thread, woken for a tick, may wait for a thread of its process holding the lock."""
UI_GONE_HOLD_S = 1.0
"""How long the loop process holds the safe state after the UI process died, before it exits."""
_REPO_ROOT = Path(__file__).resolve().parents[2]
_READY_TIMEOUT_S = 180.0


class LoopStartError(RuntimeError):
    """The loop process could not start: a robot that is not there, an unknown plant, ..."""


@dataclass(frozen=True)
class LoopConfig:
    """What the loop process runs (JSON on its stdin).

    Attributes:
        plant: the plant's name (with ``hardware_file``: the robot's, from the file).
        controller: the mode to start with.
        record: record every run into ``recordings_dir``.
        recordings_dir: where recordings (and theta files) go.
        seed: the simulator's seed.
        hardware_file: drive the real robot of this hardware file (None: simulate).
        calibration_file: its zero-pose calibration.
        realtime: the loop thread asks for real-time scheduling.
        record_rate: what a recorded row is (:data:`console.recorder.RECORD_RATES`).
        keep_recordings_gb, keep_recordings_days: the retention policy of the live recordings
            (:meth:`console.retention.RetentionPolicy.from_options`; None for both: keep every one).
    """

    plant: str = "king-louie"
    controller: str = "ct-mpc"
    record: bool = True
    recordings_dir: str = "recordings"
    seed: int = 0
    hardware_file: str | None = None
    calibration_file: str | None = None
    realtime: bool = True
    record_rate: str = "control"
    keep_recordings_gb: float | None = None
    keep_recordings_days: float | None = None


def _runs_dir() -> Path:
    """``<tmp>/softarm-<uid>``: this user's loop processes' folders (mode 0700)."""
    path = Path(tempfile.gettempdir()) / f"softarm-{os.getuid()}"
    path.mkdir(mode=0o700, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def consoles_of_this_user() -> list[tuple[str, bytes]]:
    """``(socket, key)`` of every loop process of this user that is still there."""
    found = []
    for folder in sorted(_runs_dir().glob("loop-*")):
        sock, key = folder / "rpc.sock", folder / "key"
        try:
            pid = int(folder.name.split("-", 1)[1])
            os.kill(pid, 0)
            found.append((str(sock), bytes.fromhex(key.read_text().strip())))
        except (ValueError, OSError):
            continue  # a folder a killed loop process left behind
    return found


def engage_estop_everywhere(reason: str = "softarm estop") -> list[str]:
    """Engage the e-stop of every console this user runs, straight at its loop process
    (whatever its UI process is doing); returns what each said."""
    said = []
    for sock, key in consoles_of_this_user():
        client = RpcClient(sock, key, timeout_s=5.0)
        try:
            status = client.request("call", "engage_estop", reason)
            said.append(f"{sock}: e-stop engaged since t = {status.since_t_s:.3f} s ({status.reason})")
        except Exception as err:  # noqa: BLE001 - report and go on to the next console
            said.append(f"{sock}: {type(err).__name__}: {err}")
        finally:
            client.close()
    return said


# -- the loop process -------------------------------------------------------------------------


class _LoopService:
    """Answers the UI's requests (:mod:`console.loop.api`'s lists) and posts the board."""

    def __init__(self, runtime: Any, board: BoardWriter, stop: threading.Event) -> None:
        self._runtime = runtime
        self._board = board
        self._stop = stop  # set: the loop process is to stop (the board is posted until close())
        self._closed = threading.Event()
        self._post_lock = threading.Lock()
        self.shutdown_requested = False

    def post(self) -> None:
        """Put the runtime's snapshot on the board (one writer at a time)."""
        snap = self._runtime.snapshot()
        with self._post_lock:
            self._board.write(snap)

    def handle(self, kind: str, name: str, args: tuple, kwargs: dict) -> Any:
        rt = self._runtime
        if kind == "call" and name in CALLS:
            result = getattr(rt, name)(*args, **kwargs)
            if name in CHANGES:
                self.post()
            return result
        if kind == "get" and name in PROPERTIES:
            return getattr(rt, name)
        if kind == "recorder" and name in RECORDER_CALLS:
            recorder = rt.recorder
            if recorder is None:
                raise LookupError("the console does not record (--no-record)")
            return getattr(recorder, name)(*args, **kwargs)
        if kind == "control" and name == "recording":
            return rt.recorder is not None
        if kind == "control" and name == "shutdown":
            self.shutdown_requested = True
            self._stop.set()
            return True
        if kind == "control" and name == "ping":
            return os.getpid()
        raise AttributeError(f"the loop process answers no {kind} {name!r}")

    def post_forever(self) -> None:
        """Post every :data:`POST_PERIOD_S` until :meth:`close` (the e-stop of a dead UI shows too)."""
        while not self._closed.wait(POST_PERIOD_S):
            try:
                self.post()
            except Exception:  # noqa: BLE001 - the board goes on; the loop is not touched
                logger.exception("posting the snapshot failed")
                self._closed.wait(1.0)

    def close(self) -> None:
        self._closed.set()


def _build_runtime(cfg: LoopConfig) -> tuple[Any, Any]:
    """The runtime of ``cfg`` (started) and its hardware plant (connected), or None."""
    from console.retention import RetentionPolicy
    from console.runtime import Runtime

    hardware = None
    plant = cfg.plant
    if cfg.hardware_file:
        from plant.hardware.config import load_hardware_config
        from plant.hardware.kinematics import SensorKinematics
        from plant.hardware.plant import HardwarePlant

        config = load_hardware_config(cfg.hardware_file)
        calibration = (SensorKinematics.for_plant(config.plant, config).load_calibration(cfg.calibration_file)
                       if cfg.calibration_file else None)
        hardware = HardwarePlant(config, calibration=calibration, connect=False)
        plant = config.plant
    factory = (lambda _name: hardware) if hardware is not None else None
    retention = RetentionPolicy.from_options(cfg.keep_recordings_gb, cfg.keep_recordings_days)
    runtime = Runtime(plant, controller=cfg.controller, seed=cfg.seed, recordings_dir=Path(cfg.recordings_dir),
                      record=cfg.record, record_rate=cfg.record_rate, retention=retention, plant_factory=factory,
                      realtime=cfg.realtime)
    if cfg.realtime:  # after the warm-up (seconds of compiling), before any thread starts: they inherit it
        from console.loop.realtime import raise_helpers

        raise_helpers()
    if hardware is not None:
        hardware.connect()  # a clear HardwareError, never a half-connected robot
    runtime.start()
    return runtime, hardware


def main() -> int:
    """The loop process (see the module docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=os.environ.get("SOFTARM_LOOP_LOG", "WARNING"),
                        format="%(asctime)s %(levelname)s %(name)s (loop process): %(message)s")
    sys.setswitchinterval(LOOP_SWITCH_INTERVAL_S)
    cfg = LoopConfig(**json.loads(sys.stdin.readline()))
    folder = _runs_dir() / f"loop-{os.getpid()}"
    folder.mkdir(mode=0o700)
    authkey = secrets.token_bytes(32)
    key_file = folder / "key"
    key_file.touch(mode=0o600)
    key_file.write_text(authkey.hex())
    runtime = hardware = board = server = service = None
    stop = threading.Event()
    try:
        try:
            runtime, hardware = _build_runtime(cfg)
        except Exception as err:  # noqa: BLE001 - said to the UI process, which says it to the operator
            print(f"error {type(err).__name__}: {err}", flush=True)
            return 2
        board = BoardWriter()
        service = _LoopService(runtime, board, stop)
        service.post()
        server = RpcServer(str(folder / "rpc.sock"), authkey, service.handle)
        threading.Thread(target=service.post_forever, name="softarm-loop-board", daemon=True).start()
        gc.collect()
        gc.freeze()  # the start-up heap (models, URDFs, numpy): no collection walks it again
        print("ready " + json.dumps({"socket": str(folder / "rpc.sock"), "key": authkey.hex(), "board": board.name,
                                     "pid": os.getpid()}), flush=True)
        parent_gone = threading.Event()

        def watch_parent() -> None:
            sys.stdin.read()  # EOF: the UI process closed our stdin, or died
            parent_gone.set()
            stop.set()

        threading.Thread(target=watch_parent, name="softarm-loop-parent-watch", daemon=True).start()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        stop.wait()
        if parent_gone.is_set() and not service.shutdown_requested:
            logger.error("the UI process is gone: e-stop engaged; the loop process exits in %.1f s", UI_GONE_HOLD_S)
            try:
                runtime.engage_estop("the UI process is gone")
            except Exception:  # noqa: BLE001 - the robot's heartbeat timeout is the last resort
                logger.exception("the e-stop could not be engaged")
            time.sleep(UI_GONE_HOLD_S)  # the safe state goes out every period meanwhile
        return 0
    finally:
        if server is not None:
            server.close()
        if service is not None:
            service.close()
        if runtime is not None:
            runtime.stop()  # finishes the recording
        if hardware is not None:
            hardware.close()  # the robot's heartbeat watchdog then puts it in its safe state
        if board is not None:
            board.close()
        shutil.rmtree(folder, ignore_errors=True)


# -- the UI process's handle ------------------------------------------------------------------


def _read_line(stream: IO[str], timeout_s: float) -> str:
    ready, _, _ = select.select([stream], [], [], timeout_s)
    return stream.readline().strip() if ready else ""


class LoopProcess:
    """Starts, watches and stops the loop process (see the module docstring).

    Args:
        config: what it runs.
    """

    def __init__(self, config: LoopConfig) -> None:
        self.config = config
        self._proc: subprocess.Popen | None = None
        self.socket: str | None = None
        self.key: bytes | None = None
        self.board: str | None = None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, timeout_s: float = _READY_TIMEOUT_S) -> LoopProcess:
        """Start it and wait until its runtime runs.

        Raises:
            LoopStartError: it said why it could not start, exited, or took longer than ``timeout_s``.
        """
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "console.loop.process"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, env=env, cwd=os.getcwd(),
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write(json.dumps(asdict(self.config)) + "\n")
        self._proc.stdin.flush()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = _read_line(self._proc.stdout, 0.5)
            if line.startswith("ready "):
                info = json.loads(line[len("ready "):])
                self.socket, self.key, self.board = info["socket"], bytes.fromhex(info["key"]), info["board"]
                return self
            if line.startswith("error "):
                self._proc.wait(timeout=10)
                raise LoopStartError(line[len("error "):])
            if self._proc.poll() is not None:
                raise LoopStartError(f"the loop process exited ({self._proc.returncode}) before it was ready")
        self.kill()
        raise LoopStartError(f"the loop process was not ready within {timeout_s:g} s")

    def client(self):
        """A :class:`~console.loop.client.RuntimeClient` of the started loop process."""
        from console.loop.client import RuntimeClient

        if self.socket is None or self.key is None or self.board is None:
            raise LoopStartError("the loop process is not started")
        return RuntimeClient(self.socket, self.key, self.board, alive=lambda: self.alive)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask it to stop (it finishes its recording and closes the robot's connection), then wait."""
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return
        if self.socket is not None and self.key is not None:
            client = RpcClient(self.socket, self.key, timeout_s=5.0)
            try:
                client.request("control", "shutdown")
            except Exception:  # noqa: BLE001 - it is going anyway: close its stdin below
                pass
            finally:
                client.close()
        try:
            assert proc.stdin is not None
            proc.stdin.close()
            proc.wait(timeout=timeout_s)
        except (subprocess.TimeoutExpired, OSError):
            self.kill()

    def kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
