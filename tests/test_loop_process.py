"""The control loop in a process of its own (console/loop/): what the UI process sees of it,
and what happens when either side stops, hangs or dies.

A "UI process" here is a small helper subprocess that starts the loop process the way
`softarm serve` does and then waits; the test talks to the loop process over its socket
and board, and stops (SIGSTOP) or kills the helper. Waits poll conditions with generous
deadlines.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from conftest import REPO_ROOT, process_alive, wait_until

from console.loop.board import BoardReader
from console.loop.client import RuntimeClient
from console.loop.process import LoopConfig, LoopProcess, consoles_of_this_user, engage_estop_everywhere
from console.loop.rpc import RpcClient
from console.runtime import LoopNotRespondingError

GRUB_PERIOD_S = 1.0 / 300.0

_UI = """
import json, sys, time
from console.loop.process import LoopConfig, LoopProcess
loop = LoopProcess(LoopConfig(**json.loads(sys.argv[1]))).start()
print(json.dumps({"socket": loop.socket, "key": loop.key.hex(), "board": loop.board, "pid": loop.pid}), flush=True)
while True:
    time.sleep(3600)
"""


@pytest.fixture
def loop(tmp_path) -> Iterator[tuple[LoopProcess, RuntimeClient]]:
    process = LoopProcess(LoopConfig(plant="grub", controller="open-loop", record=False,
                                     recordings_dir=str(tmp_path))).start()
    client = process.client()
    try:
        yield process, client
    finally:
        client.stop()
        process.stop()


def test_the_ui_drives_the_runtime_in_the_loop_process(loop) -> None:
    process, rt = loop
    assert process.alive and rt.loop_pid == process.pid != os.getpid()
    assert rt.plant == "grub" and rt.info.n_joints == 1
    assert rt.controller == "open-loop" and "ct-mpc" in rt.controller_names
    assert rt.snapshot().scheduler.split(",")[0] in ("fifo 50", "nice -10", "normal: no permission")
    u = rt.set_command([60.0, 10.0])
    assert list(u) == [60.0, 10.0]
    assert list(rt.snapshot().u) == [60.0, 10.0]  # a change is on the board before its request returns
    with pytest.raises(ValueError, match="above its limit"):  # the loop process's exception, as it was
        rt.set_command([1e4, 0.0])
    t0 = rt.sim_time_s()
    wait_until(lambda: rt.snapshot().measurement.t_s > t0 + 0.2, "the loop process's physics to run")
    assert rt.snapshot().measurement.q_rad[0] > 0.0  # p+ above p-: the joint swings
    future = rt.request_estop("test")
    assert future.result(timeout=10).engaged
    status = rt.estop_status()
    assert status.engaged and status.reason == "test" and status.latency_s is not None
    assert np.all(rt.snapshot().u == 0.0)
    assert not rt.clear_estop().engaged
    history = rt.history()
    assert history.q_rad.shape[1] == 1 and len(history.t_s) > 10


def test_softarm_estop_reaches_the_loop_process_directly(loop) -> None:
    process, rt = loop
    assert any(sock == process.socket for sock, _key in consoles_of_this_user())
    said = engage_estop_everywhere("from a terminal")
    assert any(process.socket in line and "e-stop engaged" in line for line in said), said
    assert rt.estop_status().reason == "from a terminal"


def test_a_request_with_a_wrong_key_is_refused(loop) -> None:
    process, rt = loop
    stranger = RpcClient(process.socket, b"not the key", timeout_s=5.0)
    with pytest.raises(Exception):  # noqa: B017 - multiprocessing's AuthenticationError, or the loop gone
        stranger.request("call", "clear_estop")
    stranger.close()
    assert oct(os.stat(os.path.dirname(process.socket)).st_mode & 0o777) == "0o700"  # this user's only
    operator = RpcClient(process.socket, process.key, timeout_s=5.0)  # and the loop still takes new connections
    assert operator.request("control", "ping") == process.pid
    operator.close()


def test_only_the_listed_names_can_be_reached(loop) -> None:
    _process, rt = loop
    with pytest.raises(AttributeError):
        rt._sim  # noqa: B018, SLF001 - the runtime's insides stay in the loop process
    with pytest.raises(AttributeError, match="answers no"):
        rt._rpc.request("call", "_enter_safe_state")  # noqa: SLF001


def _ui(tmp_path, **config) -> tuple[subprocess.Popen, dict]:
    cfg = dict(plant="grub", controller="ct-mpc", record=False, recordings_dir=str(tmp_path), **config)
    ui = subprocess.Popen([sys.executable, "-c", _UI, json.dumps(cfg)], cwd=REPO_ROOT, stdout=subprocess.PIPE,
                          text=True)
    line = ui.stdout.readline()
    assert line, "the helper UI process did not start its loop process"
    return ui, json.loads(line)


def test_a_stopped_ui_stops_nothing_and_the_estop_still_acts(tmp_path) -> None:
    """The UI process SIGSTOPped: the loop goes on (physics, ticks, the board) and an e-stop
    from a terminal is taken within one control period."""
    ui, info = _ui(tmp_path)
    board = BoardReader(info["board"])
    try:
        os.kill(ui.pid, signal.SIGSTOP)
        _seq, before = board.read()
        wait_until(lambda: board.read()[1].measurement.t_s > before.measurement.t_s + 0.5, "the loop to go on")
        ticks = board.read()[1].control.ticks
        assert ticks > before.control.ticks  # the controller still ticks
        said = engage_estop_everywhere("UI stopped")
        assert any(info["socket"] in line and "e-stop engaged" in line for line in said), said
        client = RpcClient(info["socket"], bytes.fromhex(info["key"]))
        status = client.request("call", "estop_status")
        client.close()
        print(f"\ne-stop with the UI process stopped: taken after {status.latency_s * 1e3:.2f} ms "
              f"({status.latency_s / GRUB_PERIOD_S:.2f} control periods)")
        assert status.engaged and status.latency_s is not None
    finally:
        os.kill(ui.pid, signal.SIGCONT)
        ui.kill()
        ui.wait(timeout=10)
        board.close()


def test_a_dead_ui_engages_the_estop_and_the_loop_process_exits_cleanly(tmp_path) -> None:
    ui, info = _ui(tmp_path)
    board = BoardReader(info["board"])
    try:
        wait_until(lambda: board.read()[1].control.ticks > 30, "the controller to run")
        ui.kill()  # SIGKILL: no goodbye; the loop process's stdin closes
        ui.wait(timeout=10)
        state = wait_until(lambda: (s := board.read()[1]).estop and s, "the e-stop", timeout_s=30.0)
        assert np.all(state.u == 0.0)  # vented
        wait_until(lambda: not process_alive(info["pid"]), "the loop process to exit", timeout_s=60.0)
        assert not any(sock == info["socket"] for sock, _key in consoles_of_this_user())  # its folder is gone
    finally:
        board.close()


def test_a_dead_loop_process_is_reported_and_every_change_is_refused(loop) -> None:
    process, rt = loop
    os.kill(process.pid, signal.SIGKILL)
    wait_until(lambda: not process.alive, "the loop process to die")
    assert not rt.snapshot().stats.running and "heartbeat" in rt.loop_gone
    with pytest.raises(LoopNotRespondingError, match="heartbeat"):
        rt.set_payload(0.5)
    with pytest.raises(LoopNotRespondingError):
        rt.request_estop("too late").result(timeout=15)


def test_a_loop_process_that_cannot_start_says_why(tmp_path) -> None:
    from console.loop.process import LoopStartError

    with pytest.raises(LoopStartError, match="unknown|grub|plant"):
        LoopProcess(LoopConfig(plant="no-such-arm", record=False, recordings_dir=str(tmp_path))).start()
