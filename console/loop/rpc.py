"""Requests from the UI process to the loop process: one call, one answer, over a local socket.

The transport is the standard library's :mod:`multiprocessing.connection` (length-framed
pickles, HMAC challenge on connect with a random key) on a Unix-domain socket in a private
folder: nothing a browser can reach. Each UI thread opens its own connection
(:class:`RpcClient`), served by a thread of its own in the loop process
(:class:`RpcServer`), so a slow request never holds up another: the e-stop does not wait
behind a history being pickled.

A request is ``(kind, name, args, kwargs)``; the answer ``(True, value)`` or ``(False,
exception)``: the loop process's exception, raised again in the caller (a ValueError
stays a ValueError, with its message).
"""

from __future__ import annotations

import logging
import pickle
import threading
from collections.abc import Callable
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Connection, Listener
from typing import Any

__all__ = ["RpcServer", "RpcClient", "LoopGoneError"]

logger = logging.getLogger(__name__)

Handler = Callable[[str, str, tuple, dict], Any]
"""handler(kind, name, args, kwargs) -> the answer, or raises what the caller gets."""


class LoopGoneError(RuntimeError):
    """The loop process does not answer: it exited or crashed (the robot's own heartbeat
    timeout then puts it in its safe state)."""


def _picklable(err: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - an exception that does not travel: its text does
        return RuntimeError(f"{type(err).__name__}: {err}")


class RpcServer:
    """Accepts the UI process's connections on ``address`` and answers each request with
    ``handler`` (in one thread per connection).

    Args:
        address: the Unix-domain socket's path.
        authkey: the key a client must prove it holds.
        handler: what answers a request.
        on_disconnect: called when a connection closes (the UI process may be gone).
    """

    def __init__(self, address: str, authkey: bytes, handler: Handler,
                 on_disconnect: Callable[[], None] | None = None) -> None:
        self._listener = Listener(address, family="AF_UNIX", authkey=authkey)
        self._handler = handler
        self._on_disconnect = on_disconnect
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="softarm-loop-rpc", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                conn = self._listener.accept()
            except (OSError, EOFError, AuthenticationError):  # closed, or a client that failed the challenge
                if self._closed.is_set():
                    return
                logger.warning("a connection to the loop process was refused (a wrong key, or it hung up)")
                continue
            threading.Thread(target=self._serve, args=(conn,), name="softarm-loop-rpc-conn", daemon=True).start()

    def _serve(self, conn: Connection) -> None:
        try:
            while True:
                try:
                    kind, name, args, kwargs = conn.recv()
                except (EOFError, OSError):
                    return
                try:
                    answer = (True, self._handler(kind, name, args, kwargs))
                except Exception as err:  # noqa: BLE001 - the caller gets it
                    answer = (False, _picklable(err))
                try:
                    conn.send(answer)
                except (OSError, pickle.PicklingError) as err:
                    if isinstance(err, pickle.PicklingError):
                        conn.send((False, RuntimeError(f"the answer to {name} does not travel: {err}")))
                    else:
                        return
        finally:
            conn.close()
            if self._on_disconnect is not None and not self._closed.is_set():
                self._on_disconnect()

    def close(self) -> None:
        self._closed.set()
        self._listener.close()


class RpcClient:
    """The UI process's side: one connection per calling thread, opened on first use.

    Args:
        address: the loop process's socket.
        authkey: its key.
        timeout_s: how long one request may wait for its answer before the loop counts as gone.
    """

    def __init__(self, address: str, authkey: bytes, timeout_s: float = 10.0) -> None:
        self._address = address
        self._authkey = authkey
        self._timeout_s = timeout_s
        self._local = threading.local()
        self._lock = threading.Lock()
        self._connections: list[Connection] = []
        self._closed = False

    def _connection(self) -> Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            if self._closed:
                raise LoopGoneError("the connection to the loop process is closed")
            try:
                conn = Client(self._address, family="AF_UNIX", authkey=self._authkey)
            except (OSError, EOFError) as err:
                raise LoopGoneError(f"the loop process does not answer ({err})") from None
            self._local.conn = conn
            with self._lock:
                self._connections.append(conn)
        return conn

    def request(self, kind: str, name: str, *args: Any, **kwargs: Any) -> Any:
        """Send one request and return its answer (or raise the loop process's exception).

        Raises:
            LoopGoneError: the loop process is gone or did not answer within the timeout.
        """
        conn = self._connection()
        try:
            conn.send((kind, name, args, kwargs))
            if not conn.poll(self._timeout_s):
                raise LoopGoneError(f"the loop process did not answer {name} within {self._timeout_s:g} s")
            ok, value = conn.recv()
        except (EOFError, OSError, BrokenPipeError) as err:
            self._drop(conn)
            raise LoopGoneError(f"the loop process is gone ({type(err).__name__})") from None
        except LoopGoneError:
            self._drop(conn)  # its answer may still come: never read it as another request's
            raise
        if ok:
            return value
        raise value

    def _drop(self, conn: Connection) -> None:
        self._local.conn = None
        with self._lock:
            if conn in self._connections:
                self._connections.remove(conn)
        try:
            conn.close()
        except OSError:
            pass

    def close(self) -> None:
        with self._lock:
            self._closed = True
            connections, self._connections = self._connections, []
        for conn in connections:
            try:
                conn.close()
            except OSError:
                pass
