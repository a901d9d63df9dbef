"""The hardware emulator in a process of its own, driven from Python.

A real robot does not share a Python interpreter (nor its GIL, nor its garbage
collector) with softarm's control loop, and on a small machine an in-process
:class:`~plant.hardware.emulator.HardwareEmulator` stalls its publishers whenever
the loop or the bridge holds the GIL: the watchdog then rightly calls the sensors
stale. :class:`EmulatorProcess` runs the emulator in a spawned process, as
``softarm emulate-hardware`` does, and keeps what a test or a scripted dry run
needs of it: its port, :meth:`stats`, :meth:`truth`, fault injection and the
simulator's state, as method calls over a local pipe (``multiprocessing``'s manager).

    with EmulatorProcess("king-louie", load_hardware_config(example_path("king-louie"))) as emu:
        plant = HardwarePlant(config_pointed_at(emu.port))
        emu.inject({"fault": "drop", "topic": "/king_louie/hand/pose"})

Times it takes and returns (``last_command_perf``, ``commands_after``) are ``time.perf_counter`` of the emulator's
process, which on Linux is the same system-wide monotonic clock as the caller's.
"""

from __future__ import annotations

import gc
import os
import secrets
import select
import subprocess
import sys
import threading
from multiprocessing.managers import BaseManager
from pathlib import Path
from typing import IO, Any

import numpy as np

from plant.hardware.config import HardwareConfig
from plant.hardware.emulator import EmulatorError, HardwareEmulator
from plant.simulator import SimConfig

__all__ = ["EmulatorProcess"]


class _EmulatorService:
    """Lives in the emulator's process: owns the started emulator."""

    def __init__(self, plant: str, config: HardwareConfig, port: int, seed: int,
                 sim_config: SimConfig | None, options: dict[str, Any]) -> None:
        self._emulator = HardwareEmulator(plant, config, port=port, seed=seed, sim_config=sim_config, **options)
        self._emulator.start()
        gc.freeze()  # the start-up objects: a full collection later scans only what is new

    def port(self) -> int:
        return self._emulator.port

    def stats(self) -> dict:
        return self._emulator.stats()

    def format_stats(self) -> str:
        return self._emulator.format_stats()

    def truth(self, stamp: int | float | dict) -> np.ndarray | None:
        return self._emulator.truth(stamp)

    def inject(self, fault: dict) -> dict:
        return self._emulator.inject(fault)

    def clear_faults(self) -> None:
        self._emulator.clear_faults()

    def sim_u(self) -> np.ndarray:
        return self._emulator.sim_u()

    def sim_state(self) -> np.ndarray:
        return self._emulator.sim_state()

    def last_command_perf(self) -> float | None:
        return self._emulator.last_command_perf()

    def commands_after(self, perf_s: float, limit: int | None = 1) -> list[dict]:
        return self._emulator.commands_after(perf_s, limit)

    def stop(self) -> None:
        self._emulator.stop()


class _Manager(BaseManager):
    pass


_Manager.register("Emulator", _EmulatorService)
_REPO_ROOT = Path(__file__).resolve().parents[2]


def _read_line(stream: IO[bytes], timeout_s: float) -> bytes:
    """One line from a child's stdout, or b"" after ``timeout_s``."""
    ready, _, _ = select.select([stream], [], [], timeout_s)
    return stream.readline().strip() if ready else b""


def _serve() -> None:
    """The emulator's process: read the authkey from stdin, serve the manager on a
    loopback port (printed as ``port N``), exit when stdin closes (the parent stopped
    it, or died)."""
    sys.setswitchinterval(0.001)  # the physics and the publishers share the GIL (softarm emulate-hardware)
    authkey = bytes.fromhex(sys.stdin.readline().strip())
    server = _Manager(address=("127.0.0.1", 0), authkey=authkey).get_server()
    print(f"port {server.address[1]}", flush=True)

    def exit_on_eof() -> None:
        sys.stdin.read()
        os._exit(0)

    threading.Thread(target=exit_on_eof, name="emulator-parent-watch", daemon=True).start()
    server.serve_forever()



class EmulatorProcess:
    """A :class:`HardwareEmulator` (same arguments) in a spawned process (module docstring).

    Raises (from :meth:`start`):
        EmulatorError: the emulator refused its arguments or could not listen.
    """

    def __init__(self, plant: str, config: HardwareConfig, port: int = 0, seed: int = 0, *,
                 sim_config: SimConfig | None = None, **options: Any) -> None:
        self._args = (plant, config, int(port), int(seed), sim_config, dict(options))
        self._process: subprocess.Popen | None = None
        self._manager: _Manager | None = None
        self._service: Any = None
        self.port: int | None = None

    def start(self, timeout_s: float = 30.0) -> "EmulatorProcess":
        if self._process is not None:
            raise EmulatorError("an emulator process starts once; make a new one")
        authkey = secrets.token_bytes(16)
        self._process = subprocess.Popen(
            [sys.executable, "-m", "plant.hardware.emulator_process"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=_REPO_ROOT,
        )
        assert self._process.stdin is not None and self._process.stdout is not None
        self._process.stdin.write(authkey.hex().encode() + b"\n")
        self._process.stdin.flush()  # stdin stays open: its end tells the process to go
        line = _read_line(self._process.stdout, timeout_s)
        if not line.startswith(b"port "):
            self._kill()
            raise EmulatorError(f"the emulator process did not start (it said {line!r})")
        self._manager = _Manager(address=("127.0.0.1", int(line.split()[1])), authkey=authkey)
        try:
            self._manager.connect()
            self._service = self._manager.Emulator(*self._args)
        except Exception as err:
            self._kill()
            raise EmulatorError(f"the emulator did not start: {err}") from err
        self.port = self._service.port()
        return self

    @property
    def pid(self) -> int | None:
        """The emulator process's pid (None before :meth:`start`)."""
        return None if self._process is None else self._process.pid

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def _call(self, name: str, *args: Any) -> Any:
        if self._service is None:
            raise EmulatorError("the emulator process is not running")
        return getattr(self._service, name)(*args)

    def stats(self) -> dict:
        return self._call("stats")

    def format_stats(self) -> str:
        return self._call("format_stats")

    def truth(self, stamp: int | float | dict) -> np.ndarray | None:
        """The simulator's true joint angles at a published sample's stamp (see
        :meth:`HardwareEmulator.truth`)."""
        return self._call("truth", stamp)

    def inject(self, fault: dict) -> dict:
        return self._call("inject", fault)

    def clear_faults(self) -> None:
        self._call("clear_faults")

    def sim_u(self) -> np.ndarray:
        """:meth:`HardwareEmulator.sim_u`."""
        return self._call("sim_u")

    def sim_state(self) -> np.ndarray:
        """:meth:`HardwareEmulator.sim_state`."""
        return self._call("sim_state")

    def last_command_perf(self) -> float | None:
        """:meth:`HardwareEmulator.last_command_perf` (the same clock as this process's)."""
        return self._call("last_command_perf")

    def commands_after(self, perf_s: float, limit: int | None = 1) -> list[dict]:
        """:meth:`HardwareEmulator.commands_after`: the commands the robot received after
        ``perf_s``, this process's ``time.perf_counter()`` (the same clock as the emulator's)."""
        return self._call("commands_after", perf_s, limit)

    def stop(self) -> None:
        """Stop the emulator and its process (idempotent)."""
        if self._process is None:
            return
        try:
            if self._service is not None:
                self._service.stop()
        except Exception:  # noqa: BLE001 - the process may be gone already; end it anyway
            pass
        finally:
            self._service = None
            self._kill()

    def _kill(self) -> None:
        process = self._process
        if process is None or process.poll() is not None:
            return
        if process.stdin is not None:
            process.stdin.close()  # the process exits on it
        try:
            process.wait(5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5.0)

    def __enter__(self) -> "EmulatorProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    _serve()
