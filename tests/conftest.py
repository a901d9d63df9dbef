"""Shared helpers for the console tests: free ports and a `softarm serve` subprocess."""

from __future__ import annotations

import contextlib
import functools
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from console.loop.clock import SimClock
from console.ports import free_port  # noqa: F401 - the tests take their free ports from here
from console.runtime import Runtime

REPO_ROOT = Path(__file__).resolve().parents[1]


_DRIVEN: set = set()  # the started SimRuntimes: the waits below drive their loops


class SimRuntime(Runtime):
    """A :class:`console.runtime.Runtime` on a :class:`console.loop.clock.SimClock`, driven by
    this module's waits (:func:`wait_until`, :func:`wait_sim_s`) instead of a thread: the
    same loop, iteration by iteration, deterministic whatever the machine's load, and as fast
    as the machine goes. For the tests of what the loop does; the few that are about real
    time keep :class:`Runtime`."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("clock", SimClock())
        super().__init__(*args, **kwargs)

    def start(self) -> None:
        super().start()
        _DRIVEN.add(self)

    def stop(self, timeout_s: float = 5.0) -> None:
        _DRIVEN.discard(self)
        super().stop(timeout_s)


ONE_AT_A_TIME = ("browser", "realtime")
"""The markers of the tests that want the machine to themselves: Chromium rendering in software
(about a core each), and the loop on the wall clock against its loads. On pytest-xdist's workers
(``make test TEST_WORKERS=2``: ``-n 2 --dist loadgroup``) they run one after the other on one worker while the
other worker takes the rest."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Schedule for pytest-xdist's ``--dist loadgroup``: the tests of :data:`ONE_AT_A_TIME` in one
    group, every other test with the tests of its file (its module fixtures, a wheel built, the
    docs site, are then built once, on one worker). Without xdist the marker does nothing."""
    for item in items:
        alone = any(item.get_closest_marker(name) for name in ONE_AT_A_TIME)
        item.add_marker(pytest.mark.xdist_group("one-at-a-time" if alone else item.path.stem))


@pytest.fixture(autouse=True)
def _no_sim_runtime_outlives_its_test():
    """A SimRuntime a test left started would turn the next test's wall-clock waits into drives
    of it (those of longer-lived fixtures, started before the test, are theirs to stop)."""
    before = set(_DRIVEN)
    yield
    for rt in list(_DRIVEN - before):
        rt.stop()


def rrd_entities(path: Path) -> dict[str, list]:
    """A recording's entities (its recording store, not its blueprint): path -> the record
    batches of its chunks, in file order."""
    import warnings

    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for chunk in RrdReader(str(path)).stream():
            out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def wait_until(predicate, what: str, timeout_s: float = 30.0, poll_s: float = 0.02):
    """Poll ``predicate`` until it returns something truthy (and return that); fail after
    ``timeout_s`` of wall time, and, while a :class:`SimRuntime` runs (each poll drives it
    ``poll_s`` on), of its simulated time too (a condition on a server or a thread still gets
    its wall time; one on the loop gets its sim time, however fast or slow the machine)."""
    start = time.monotonic()
    backstop = start + timeout_s * (20.0 if _DRIVEN else 1.0)
    sim_left_s = timeout_s
    while True:
        value = predicate()
        if value:
            return value
        now = time.monotonic()
        if now >= backstop or (now - start >= timeout_s and sim_left_s <= 0.0):
            break
        if _DRIVEN and sim_left_s > 0.0:
            for rt in list(_DRIVEN):
                rt.advance(poll_s)
            sim_left_s -= poll_s
        else:
            time.sleep(poll_s)
    pytest.fail(f"timed out waiting for {what}")


def wait_sim_s(rt, duration_s: float, timeout_s: float = 60.0) -> None:
    """Wait until the runtime ``rt`` has simulated ``duration_s`` more seconds (a
    :class:`SimRuntime` is driven that far; a real-time one has a wall-clock deadline of ``timeout_s``)."""
    if rt in _DRIVEN:
        rt.advance(duration_s)
        return
    start = rt.sim_time_s()
    wait_until(lambda: rt.sim_time_s() >= start + duration_s, f"{duration_s} s of sim time", timeout_s)


class SlowController:
    """A controller stand-in whose step takes ``step_s`` (longer than a control period: deadline
    misses) and holds the input it was reset to: its step moves ``clock`` (the runtime's
    SimClock) on by ``step_s``."""

    failures = 0

    def __init__(self, step_s: float, clock: SimClock) -> None:
        self.step_s = step_s
        self.clock = clock
        self.u = None

    def reset(self, u_applied=None) -> None:
        import numpy as np

        self.u = np.array(u_applied)

    def set_weights(self, weights) -> None:
        pass

    def step(self, x, q_goal_rad):
        self.clock.advance(self.step_s)
        return type("Out", (), {"u": self.u})()


def assert_refused(response, *words: str) -> str:
    """422 with a readable string message that mentions every one of ``words``."""
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, str)
    for word in words:
        assert word.lower() in detail.lower(), f"{word!r} not in {detail!r}"
    return detail


_SERVED: dict[int, ServeProcess] = {}  # the running `softarm serve` subprocesses, by their API port


_ITS_OWN = "its own"


def call_json(method: str, url: str, body: dict | None = None, *, token: str | None = _ITS_OWN,
              timeout_s: float = 10.0) -> tuple[int, dict]:
    """One JSON request to a console, with the operator token of the :func:`run_serve` process
    on that port (the one it printed), or ``token`` (None: none); ``(status, body)``, errors included."""
    import json
    import urllib.error
    import urllib.request

    headers = {"content-type": "application/json"}
    if token is _ITS_OWN:
        served = _SERVED.get(urllib.parse.urlsplit(url).port or 0)
        token = served.token if served is not None else None
    if token is not None:
        headers["X-Softarm-Token"] = token
    request = urllib.request.Request(url, method=method, headers=headers,
                                     data=None if body is None else json.dumps(body).encode())
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            return response.status, json.load(response)
    except urllib.error.HTTPError as err:
        return err.code, json.load(err)


def send_json(method: str, url: str, body: dict | None = None, *, timeout_s: float = 10.0) -> dict:
    """:func:`call_json` that must succeed: its body (the test fails with the answer otherwise)."""
    status, answer = call_json(method, url, body, timeout_s=timeout_s)
    assert 200 <= status < 300, f"{method} {url}: {status} {answer}"
    return answer


def get_json(url: str) -> dict:
    """GET ``url`` (with the operator token); its JSON body."""
    return send_json("GET", url)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` still runs: a zombie (exited, not yet reaped by its parent, or by
    nobody when its parent died first) counts as gone. Linux's /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def child_pids(pid: int) -> list[int]:
    """The children of process ``pid`` (those of every thread of it; Linux's /proc)."""
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(c) for c in (task / "children").read_text().split()]
    return found


def port_is_free(port: int) -> bool:
    """Nothing listens on 127.0.0.1:port and a new server could bind it.

    Binding uses SO_REUSEADDR as uvicorn and viser do, so connections left in
    TIME_WAIT by a server that just closed them do not count as "taken".
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(1.0)
        if probe.connect_ex(("127.0.0.1", port)) == 0:
            return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@dataclass
class ServeProcess:
    """A running ``softarm serve`` and what it printed."""

    proc: subprocess.Popen
    api_port: int
    viser_port: int
    given_token: str | None = None  # --token; None: the one softarm serve made (or --no-token)
    no_token: bool = False
    lines: list[str] = field(default_factory=list)
    _queue: queue.Queue = field(default_factory=queue.Queue)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    @functools.cached_property
    def token(self) -> str | None:
        """The operator token: the one given, else the one the printed operator page's URL carries."""
        if self.no_token:
            return None
        if self.given_token is not None:
            return self.given_token
        url = self.wait_for_line(r"operator page:\s+(\S+)").group(1)
        return (urllib.parse.parse_qs(urllib.parse.urlsplit(url).query).get("token") or [None])[0]

    def output(self) -> str:
        self._drain()
        return "".join(self.lines)

    def _drain(self) -> None:
        while True:
            try:
                self.lines.append(self._queue.get_nowait())
            except queue.Empty:
                return

    def wait_for_line(self, pattern: str, timeout_s: float = 90.0) -> re.Match[str]:
        """The first printed line matching ``pattern``; fails if the process exits first."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < deadline:
            self._drain()
            for line in self.lines[seen:]:
                match = regex.search(line)
                if match:
                    return match
            seen = len(self.lines)
            if self.proc.poll() is not None and self._queue.empty():
                self._drain()
                pytest.fail(f"softarm serve exited ({self.proc.returncode}) before printing "
                            f"{pattern!r}:\n{self.output()}")
            time.sleep(0.05)
        pytest.fail(f"softarm serve did not print {pattern!r} in {timeout_s} s:\n{self.output()}")

    def interrupt(self, timeout_s: float = 15.0) -> int:
        """Send SIGINT (Ctrl-C) and return the exit status."""
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout=timeout_s)


def _pump(stream, sink: queue.Queue) -> None:
    for line in iter(stream.readline, ""):
        sink.put(line)
    stream.close()


_SCRATCH_RECORDINGS: list[str] = []


def _scratch_recordings_dir() -> str:
    """One temporary folder per test session for the recordings of `softarm serve` subprocesses."""
    if not _SCRATCH_RECORDINGS:
        import atexit
        import shutil
        import tempfile

        _SCRATCH_RECORDINGS.append(tempfile.mkdtemp(prefix="softarm-test-recordings-"))
        atexit.register(shutil.rmtree, _SCRATCH_RECORDINGS[0], ignore_errors=True)
    return _SCRATCH_RECORDINGS[0]


@contextlib.contextmanager
def run_serve(*extra_args: str, api_port: int | None = None, viser_port: int | None = None
              ) -> Iterator[ServeProcess]:
    """Start ``python -m console.cli serve`` on free ports (with the token it makes itself, as
    an operator starts it, unless ``extra_args`` say ``--token`` or ``--no-token``); kill it if
    the test did not stop it."""
    api_port = api_port or free_port()
    viser_port = viser_port or free_port()
    while viser_port == api_port:
        viser_port = free_port()
    given = extra_args[list(extra_args).index("--token") + 1] if "--token" in extra_args else None
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("SOFTARM_TOKEN", None)  # the token is the one given here
    # `softarm serve` records every run: into a scratch folder, not the checkout's recordings/
    env.setdefault("SOFTARM_RECORDINGS_DIR", _scratch_recordings_dir())
    cmd = [sys.executable, "-m", "console.cli", "serve", "--port", str(api_port),
           "--viser-port", str(viser_port), *extra_args]
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    served = ServeProcess(proc, api_port, viser_port, given, "--no-token" in extra_args)
    threading.Thread(target=_pump, args=(proc.stdout, served._queue), daemon=True).start()
    _SERVED[api_port] = served
    try:
        yield served
    finally:
        _SERVED.pop(api_port, None)
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture
def artifacts_dir() -> Path:
    """test-artifacts/ at the repository root (gitignored)."""
    path = REPO_ROOT / "test-artifacts"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture
def start_serve():
    """``start_serve(*args)``: a context manager running ``softarm serve`` (see :func:`run_serve`)."""
    return run_serve
