"""The runtime as the UI process sees it: :class:`RuntimeClient`, the same API, one process away.

FastAPI, viser, the telemetry and the presets use the runtime through the attributes
listed in :mod:`console.loop.api`; a :class:`RuntimeClient` offers exactly those, each a
request to the loop process (:mod:`console.loop.rpc`), and :meth:`RuntimeClient.snapshot`
off the board the loop process posts (:mod:`console.loop.board`): reading the state
never waits for the loop, and a change is on the board before its request returns.

When the loop process is gone (it crashed, or was killed), every request raises
:class:`~console.runtime.LoopNotRespondingError` (the REST API answers 503), the snapshot
says the loop is not running, and :attr:`RuntimeClient.loop_gone` says why: the robot's
own heartbeat timeout is what puts it in its safe state then.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from collections.abc import Callable
from typing import Any

from console.loop.api import CALLS, PROPERTIES, RECORDER_CALLS
from console.loop.board import BoardError, BoardReader
from console.loop.rpc import LoopGoneError, RpcClient
from console.runtime import LoopNotRespondingError, Snapshot

__all__ = ["RuntimeClient", "RecorderClient", "LOOP_GONE_MESSAGE"]

LOOP_GONE_MESSAGE = "the control loop process is gone: the robot's own heartbeat timeout puts it in its safe state"
"""What the console says when the loop process is gone."""
_STALE_S = 1.0  # a board not posted for this long, with the loop process gone: not running


class RecorderClient:
    """The live recorder's answers the recordings API asks for, from the loop process."""

    def __init__(self, rpc: RpcClient) -> None:
        self._rpc = rpc

    def __getattr__(self, name: str) -> Callable[..., Any]:
        if name not in RECORDER_CALLS:
            raise AttributeError(name)

        def call(*args: Any, **kwargs: Any) -> Any:
            return _request(self._rpc, "recorder", name, *args, **kwargs)

        return call


def _request(rpc: RpcClient, kind: str, name: str, *args: Any, **kwargs: Any) -> Any:
    try:
        return rpc.request(kind, name, *args, **kwargs)
    except LoopGoneError as err:
        raise LoopNotRespondingError(f"{LOOP_GONE_MESSAGE} ({err})") from None


class RuntimeClient:
    """:class:`console.runtime.Runtime`'s API over the loop process (module docstring).

    Args:
        socket, key: the loop process's request socket and its key.
        board: the name of the board it posts its snapshot on.
        alive: whether the loop process is still there (its handle's :attr:`LoopProcess.alive`).
    """

    def __init__(self, socket: str, key: bytes, board: str, *, alive: Callable[[], bool] = lambda: True) -> None:
        self._rpc = RpcClient(socket, key)
        self._board = BoardReader(board)
        self._alive = alive
        self._estops = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="softarm-estop")
        self._recorder = RecorderClient(self._rpc) if _request(self._rpc, "control", "recording") else None

    # -- state, off the board -------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        """The newest snapshot the loop process posted (at most ~20 ms old; a change is posted
        before its request returns). With the loop process gone: the last one, not running."""
        try:
            _seq, snap = self._board.read()
        except BoardError as err:
            raise LoopNotRespondingError(f"{LOOP_GONE_MESSAGE} ({err})") from None
        if not self.loop_alive:
            snap = dataclasses.replace(snap, stats=dataclasses.replace(snap.stats, running=False))
        return snap

    @property
    def loop_alive(self) -> bool:
        """Whether the loop process is there."""
        return self._alive()

    @property
    def loop_pid(self) -> int:
        """The loop process's pid."""
        return int(_request(self._rpc, "control", "ping"))

    @property
    def loop_gone(self) -> str | None:
        """Why the console cannot drive the plant any more, or None while the loop process runs."""
        return None if self.loop_alive else LOOP_GONE_MESSAGE

    # -- the rest, as requests ---------------------------------------------------------------

    def __getattr__(self, name: str) -> Any:
        if name in PROPERTIES:
            return _request(self._rpc, "get", name)
        if name in CALLS:
            def call(*args: Any, **kwargs: Any) -> Any:
                return _request(self._rpc, "call", name, *args, **kwargs)

            call.__name__ = name
            return call
        raise AttributeError(f"the runtime offers the UI no {name!r}")

    @property
    def recorder(self) -> RecorderClient | None:
        """The live recorder's answers (None when the console does not record)."""
        return self._recorder

    def request_estop(self, reason: str = "operator") -> concurrent.futures.Future:
        """Engage the e-stop without waiting: the request goes out on a thread (and a
        connection) of its own; the future completes when the loop has taken it."""
        return self._estops.submit(_request, self._rpc, "call", "engage_estop", reason)

    def start(self) -> None:
        """The loop process runs its loop from its start (:class:`console.loop.process.LoopProcess`)."""

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close this client's connections (the loop process is stopped by its handle)."""
        self._estops.shutdown(wait=False, cancel_futures=True)
        self._rpc.close()
        self._board.close()
