"""The console's access boundary inside viser: :class:`ViserGuard`, one adapter, pinned to viser 1.1.1.

viser runs its own websockets server in a thread of its own, checks neither ``Origin`` nor
``Host``, and applies whatever a client sends: a ``GuiUpdateMessage`` sets any property of
any input (value, label, disabled, options, ...) and fires its callbacks, from any page
that opened a WebSocket to it. viser exposes no option for either, so the guard sits in
the two narrowest places that cover every path in:

- **the handshake**: the websockets server's ``process_request`` hook (viser serves its
  static client through it) is wrapped: a request whose ``Host`` or ``Origin`` the
  :class:`~console.access.AccessPolicy` refuses gets 403 before viser sees it, the client
  files included; a handshake that carries the operator token (``?token=...`` in the
  WebSocket URL: the operator page passes it to the embedded view) makes its client an
  operator in :class:`~console.access.ClientTokens`;
- **the messages**: every message from a client passes :meth:`ViserGuard.screen` before
  viser's handlers see it. Only the camera (a client counts as connected from its first
  one) and ``value`` updates of enabled inputs the console built pass, and those only from
  a client that may change state (or of an input open to all: the e-stop, a client's own
  token field). A value must be of the input's kind (a number in a slider's range, one of
  a dropdown's options, a bool for a checkbox, ``True`` for a button press). Anything else
  (another property, a share-URL request, a file upload, ...) is dropped and logged; a
  view-only client is told so and its widget is put back.

A button registered with :meth:`ViserGuard.on_press` runs its action on viser's event
loop the moment the press arrives (the e-stop: no thread pool queue in between).

viser's internals move between releases, so the guard checks the version it was written
for (:data:`VISER_VERSION`) and every internal it touches when installed, and refuses to
start otherwise; ``tests/test_viser_guard.py`` speaks viser's wire protocol to prove each
refusal, so an upgrade that bypassed the guard fails loudly.
"""

from __future__ import annotations

import gc
import http
import logging
import math
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import viser
import websockets.asyncio.server
from viser import _messages as messages

from console.access import VIEW_ONLY_MESSAGE, AccessPolicy, ClientTokens, RequestFacts, header_pairs

__all__ = ["VISER_VERSION", "MAX_TEXT_LENGTH", "ViserGuard", "GuardError"]

logger = logging.getLogger(__name__)

VISER_VERSION = "1.1.1"
"""The viser release whose internals this adapter was written against (pinned in pyproject.toml)."""
MAX_TEXT_LENGTH = 10_000
"""The longest text a client may put in a text field (a goal script is far shorter)."""

_PASSED = (messages.ViewerCameraMessage,)


class GuardError(RuntimeError):
    """viser is not the release the guard was written for, or lacks an internal it wraps."""


class ViserGuard:
    """Wraps a started ``viser.ViserServer``'s handshake and incoming messages (see the module docstring).

    Args:
        server: the viser server, just started (before any GUI is built).
        policy: the console's access policy, with viser's port among its ports.
        tokens: which clients may change state; handshakes with the token are added to it.

    Raises:
        GuardError: another viser release, or one without the internals the guard wraps.
    """

    def __init__(self, server: viser.ViserServer, policy: AccessPolicy, tokens: ClientTokens) -> None:
        if viser.__version__ != VISER_VERSION:
            raise GuardError(
                f"console.viser_guard was written for viser {VISER_VERSION} and this is viser {viser.__version__}: "
                "its access checks would not hold; install the pinned version (pip install -c constraints.txt .)"
            )
        self._server = server
        self._policy = policy
        self._tokens = tokens
        self._open: set[str] = set()  # uuids of the inputs any connected client may use
        self._on_press: dict[str, Callable[[], None]] = {}
        self._operator_handshakes: weakref.WeakSet[Any] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._notify_pool = ThreadPoolExecutor(1, thread_name_prefix="softarm-viser-guard")
        try:
            ws = server._websock_server  # noqa: SLF001 - see the module docstring
            self._live = ws._live_connections  # noqa: SLF001
            inner = ws._handle_incoming_message  # noqa: SLF001
            ws.on_client_connect  # noqa: B018 - checked before anything is wrapped
            handshake = _websockets_server(server.get_port())
        except (AttributeError, LookupError) as err:
            raise GuardError(f"viser {viser.__version__} lacks what console.viser_guard wraps ({err})") from err
        inner_request = handshake.process_request

        def process_request(connection: Any, request: Any) -> Any:
            refusal = self.handshake(connection, request)
            if refusal is not None:
                return connection.respond(http.HTTPStatus(refusal[0]), refusal[1] + "\n")
            return inner_request(connection, request) if inner_request is not None else None

        handshake.process_request = process_request

        async def server_messages(client_id: int, message: Any) -> None:
            screened = self.screen(client_id, message, scope="server")
            if screened is not None:
                await inner(client_id, screened)

        ws._handle_incoming_message = server_messages  # noqa: SLF001
        ws.on_client_connect(self._on_connect)
        ws.on_client_disconnect(lambda connection: self._tokens.forget(connection.client_id))
        for connection in list(self._live.values()):  # connected before the guard: made to come in again
            server._websock_server._background_event_loop.call_soon_threadsafe(  # noqa: SLF001
                lambda c=connection: c.transport.abort())

    # ---------------------------------------------------------------- registration

    def open_input(self, handle: Any) -> None:
        """Let every connected client use ``handle`` (the e-stop, a client's own token field)."""
        with self._lock:
            self._open.add(handle._impl.uuid)  # noqa: SLF001

    def on_press(self, button: viser.GuiButtonHandle, action: Callable[[], None]) -> None:
        """Run ``action`` on viser's event loop the moment ``button`` is pressed by a client
        allowed to (before its callbacks, which run later in viser's thread pool). ``action``
        must not block; it must not raise (a raise is logged)."""
        with self._lock:
            self._on_press[button._impl.uuid] = action  # noqa: SLF001

    def close(self) -> None:
        """Stop the notification thread (the server stops its connections itself)."""
        self._notify_pool.shutdown(wait=False, cancel_futures=True)

    # ---------------------------------------------------------------- the handshake

    def handshake(self, connection: Any, request: Any) -> tuple[int, str] | None:
        """``(status, why)`` to refuse an HTTP request or WebSocket handshake to viser, else None
        (a handshake with the token is remembered as an operator's)."""
        upgrade = str(request.headers.get("Upgrade", "")).lower() == "websocket"
        facts = RequestFacts.from_headers("websocket" if upgrade else "http", "GET", request.path,
                                          header_pairs(request.headers))
        if not upgrade:
            facts = RequestFacts("http", "GET", "/", facts.host)  # viser's client files: only the Host counts
        decision = self._policy.decide(facts)
        if not decision.allowed:
            logger.warning("viser refused %s from %s: %s", "a WebSocket" if upgrade else "a request",
                           facts.origin or "no origin", decision.detail)
            return decision.status, decision.detail
        if upgrade and decision.operator and self._tokens.required:
            self._operator_handshakes.add(connection)
        return None

    def _on_connect(self, connection: Any) -> None:
        """A WebSocket passed the handshake and got its client id: screen its client-scoped
        messages too, and make it an operator if its handshake carried the token."""
        client_id = connection.client_id
        raw = self._live.get(client_id)
        if raw is not None and raw in self._operator_handshakes:
            self._tokens.authorize(client_id)
        inner = connection._handle_incoming_message  # noqa: SLF001

        async def client_messages(cid: int, message: Any) -> None:
            screened = self.screen(cid, message, scope="client")
            if screened is not None:
                await inner(cid, screened)

        connection._handle_incoming_message = client_messages  # noqa: SLF001

    # ---------------------------------------------------------------- the messages

    def screen(self, client_id: int, message: Any, *, scope: str) -> Any | None:
        """The message viser may handle, or None to drop it (pure but for its logging, the
        view-only notice and :meth:`on_press` actions, which happen once: at ``scope`` "server"
        for the server's inputs, at "client" for a client's own)."""
        if isinstance(message, _PASSED):
            return message
        if not isinstance(message, messages.GuiUpdateMessage):
            if scope == "server":
                logger.warning("viser client %s sent a %s: ignored (the console takes only the camera and "
                               "input values)", client_id, type(message).__name__)
            return None
        handle = self._handle(client_id, message.uuid, scope)
        if handle is None:
            return None  # the other scope's input, or none the console built
        label = getattr(handle, "label", "?")
        others = sorted(k for k in message.updates if k != "value")
        if others:
            logger.warning("viser client %s tried to set %s of the input %r: ignored", client_id, ", ".join(others), label)
        if "value" not in message.updates:
            return None
        value = message.updates["value"]
        why = _refuse_value(handle, value)
        if why is not None:
            logger.warning("viser client %s: value %r for %r refused: %s", client_id, value, label, why)
            self._put_back(client_id, handle, None)
            return None
        with self._lock:
            open_ = message.uuid in self._open
            action = self._on_press.get(message.uuid)
        if not (open_ or self._tokens.allowed(client_id)):
            logger.info("view-only viser client %s: change of %r refused", client_id, label)
            self._put_back(client_id, handle, f"{VIEW_ONLY_MESSAGE} (field at the top of the panel) to change the plant")
            return None
        if action is not None:
            try:
                action()
            except Exception:  # noqa: BLE001 - the press still reaches the button's callbacks
                logger.exception("the action of %r failed", label)
        return messages.GuiUpdateMessage(message.uuid, {"value": value})

    def _handle(self, client_id: int, uuid: str, scope: str) -> Any | None:
        if scope == "server":
            gui = self._server.gui
        else:
            client = self._server.get_clients().get(client_id)
            if client is None:
                return None
            gui = client.gui
        handle = gui._gui_input_handle_from_uuid.get(uuid)  # noqa: SLF001
        return None if handle is None or handle._impl.removed else handle  # noqa: SLF001

    def _put_back(self, client_id: int, handle: Any, notice: str | None) -> None:
        """Show ``client_id`` the input's value again (its browser already moved it) and, with
        ``notice``, tell it why (in a thread: notifications are queued from outside the loop)."""
        def run() -> None:
            client = self._server.get_clients().get(client_id)
            if client is None:
                return
            if not isinstance(handle, viser.GuiButtonHandle):
                client._websock_connection.queue_message(  # noqa: SLF001 - to this client only
                    messages.GuiUpdateMessage(handle._impl.uuid, {"value": handle.value}))  # noqa: SLF001
            if notice is not None:
                client.add_notification("View-only", notice, auto_close_seconds=5.0, color="yellow")

        try:
            self._notify_pool.submit(run)
        except RuntimeError:  # closed: the server is stopping
            pass


def _refuse_value(handle: Any, value: Any) -> str | None:
    """Why ``value`` is not one ``handle`` can hold, else None."""
    if getattr(handle, "disabled", False):
        return "the input is disabled"
    if isinstance(handle, viser.GuiButtonHandle):
        return None if value is True else "a button press is the value true"
    if isinstance(handle, (viser.GuiDropdownHandle, viser.GuiButtonGroupHandle)):
        return None if isinstance(value, str) and value in tuple(handle.options) else "not one of its options"
    if isinstance(handle, viser.GuiCheckboxHandle):
        return None if isinstance(value, bool) else "a checkbox takes true or false"
    if isinstance(handle, viser.GuiTextHandle):
        if not isinstance(value, str):
            return "a text field takes text"
        return None if len(value) <= MAX_TEXT_LENGTH else f"longer than {MAX_TEXT_LENGTH} characters"
    if isinstance(handle, (viser.GuiSliderHandle, viser.GuiNumberHandle)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return "not a finite number"
        lo, hi = handle.min, handle.max
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            return f"outside {lo} .. {hi}"
        return None
    return f"the console takes no values from a {type(handle).__name__}"


def _websockets_server(port: int) -> websockets.asyncio.server.Server:
    """The websockets server listening on ``port``: viser keeps it only in a local variable
    of its server thread, so it is found among the live objects (once, at start)."""
    for obj in gc.get_objects():
        # type(), not isinstance(): isinstance() dereferences a dead weak proxy, which raises
        if type(obj) is websockets.asyncio.server.Server:
            try:
                sockets = obj.sockets
            except (AttributeError, RuntimeError):
                continue
            if any(s.getsockname()[1] == port for s in sockets):
                return obj
    raise LookupError(f"no websockets server listens on port {port}")
