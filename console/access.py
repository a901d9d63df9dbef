"""Who may change the running plant: the operator token of ``softarm serve``.

Both servers listen on 127.0.0.1 by default, where only this computer's users reach
them. ``softarm serve --host <other>`` (a lab network) needs an operator token
(``--token`` or the environment variable :data:`TOKEN_ENV`, at least
:data:`MIN_TOKEN_LENGTH` characters; :func:`check_serve_access` refuses to start
otherwise). With a token set (loopback too, if given):

- REST API (:func:`install_operator_token`): every state-changing request (POST, PUT,
  PATCH, DELETE) must carry it, as ``Authorization: Bearer <token>`` or
  ``X-Softarm-Token: <token>``; without it, or with a wrong one, the answer is 401
  ``{"detail": "..."}`` and nothing changes. Reading (GET, HEAD, OPTIONS: the state,
  the docs, the operator page) stays open, and so do WebSocket connections
  (``/api/telemetry`` streams what GET /api/state answers; it takes no commands). One
  write stays open on purpose: engaging the emergency stop (``POST /api/estop``,
  :data:`OPEN_WRITES`): anyone who sees the arm misbehave may stop it; clearing it
  needs the token. The OpenAPI document declares both header schemes, on the
  operations that need them, so /docs has an "Authorize" button.
- viser (:class:`ClientTokens`, used by :class:`console.viewer.Viewer`): each browser
  tab enters the token in its own text field (not shown to the other tabs); until it
  has, its GUI is view-only: a change it makes is put back and it is told why.

Tokens are compared with :func:`hmac.compare_digest` (no timing side channel).
"""

from __future__ import annotations

import hmac
import ipaddress
import threading
from collections.abc import Callable, Iterable
from typing import Any

from fastapi import FastAPI
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

__all__ = [
    "MIN_TOKEN_LENGTH",
    "TOKEN_ENV",
    "TOKEN_HEADER",
    "STATE_CHANGING_METHODS",
    "OPEN_WRITES",
    "VIEW_ONLY_MESSAGE",
    "AccessError",
    "is_loopback",
    "check_serve_access",
    "token_matches",
    "request_token",
    "needs_token",
    "OperatorTokenMiddleware",
    "install_operator_token",
    "ClientTokens",
]

MIN_TOKEN_LENGTH = 16
"""The shortest operator token accepted (a short one is guessed too easily over a network)."""
TOKEN_ENV = "SOFTARM_TOKEN"
"""The environment variable ``softarm serve`` reads the token from when ``--token`` is not given."""
TOKEN_HEADER = "X-Softarm-Token"
"""The header that carries the token (besides ``Authorization: Bearer``)."""
STATE_CHANGING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
"""HTTP methods that need the token; the others only read."""
OPEN_WRITES = frozenset({("POST", "/api/estop")})
"""State-changing requests that need no token: engaging the emergency stop (stopping is never locked)."""
VIEW_ONLY_MESSAGE = "view-only: enter the operator token"
"""What a viser client without the token is told when it tries to change something."""

_BEARER = "bearer "


class AccessError(ValueError):
    """``softarm serve`` options that would expose the console without (or with a weak) token."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable from this computer only (127.0.0.0/8, ::1, "localhost").

    The wildcard addresses ("0.0.0.0", "::", "") listen on every interface: not loopback.
    """
    text = host.strip().strip("[]").lower()
    if text == "localhost":
        return True
    try:
        return ipaddress.ip_address(text).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def check_serve_access(host: str, token: str | None) -> str | None:
    """The token ``softarm serve`` runs with, after checking it fits ``host``.

    Args:
        host: the interface both servers will listen on.
        token: ``--token`` or :data:`TOKEN_ENV` (None or "" when neither is given).

    Returns:
        The token, or None when there is none (only allowed on loopback).

    Raises:
        AccessError: a non-loopback host without a token, or a token shorter than
            :data:`MIN_TOKEN_LENGTH`, with spaces or beyond ASCII; the message says what to do.
    """
    token = token or None
    if token is None:
        if not is_loopback(host):
            raise AccessError(
                f"--host {host} exposes the console beyond this computer: give an operator token with "
                f"--token TOKEN or the environment variable {TOKEN_ENV} (at least {MIN_TOKEN_LENGTH} "
                "characters, e.g. `python -c \"import secrets; print(secrets.token_urlsafe(24))\"`), "
                "or listen on 127.0.0.1"
            )
        return None
    if len(token) < MIN_TOKEN_LENGTH:
        raise AccessError(
            f"the operator token has {len(token)} characters; use at least {MIN_TOKEN_LENGTH} "
            "(e.g. `python -c \"import secrets; print(secrets.token_urlsafe(24))\"`)"
        )
    if not (token.isascii() and token.isprintable()) or any(c.isspace() for c in token):
        raise AccessError("the operator token must be printable ASCII without spaces (it travels in an HTTP header)")
    return token


def token_matches(expected: str, given: str | None) -> bool:
    """Whether ``given`` is ``expected``, compared in constant time."""
    if given is None:
        return False
    return hmac.compare_digest(expected.encode("utf-8"), given.encode("utf-8", "replace"))


def request_token(headers: Iterable[tuple[bytes, bytes]]) -> str | None:
    """The token a request carries: ``X-Softarm-Token``, else ``Authorization: Bearer``; None without."""
    bearer = None
    for key, value in headers:
        name = key.decode("latin-1").lower()
        if name == TOKEN_HEADER.lower():
            return value.decode("latin-1").strip()
        if name == "authorization":
            text = value.decode("latin-1").strip()
            if text.lower().startswith(_BEARER):
                bearer = text[len(_BEARER):].strip()
    return bearer


def needs_token(method: str, path: str) -> bool:
    """Whether a request of ``method`` on ``path`` changes state and so needs the token."""
    method = method.upper()
    return method in STATE_CHANGING_METHODS and (method, path.rstrip("/") or "/") not in OPEN_WRITES


class OperatorTokenMiddleware:
    """ASGI middleware answering 401 to a state-changing HTTP request without the right token.

    It sits in front of every route (those added later and those of included routers
    too), so a new endpoint is guarded without doing anything. WebSocket connections
    and reading requests pass.
    """

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app = app
        self._token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and needs_token(scope["method"], scope["path"]):
            given = request_token(scope.get("headers", ()))
            if not token_matches(self._token, given):
                what = "no operator token" if given is None else "a wrong operator token"
                response = JSONResponse(
                    status_code=401,
                    content={"detail": f"{scope['method']} {scope['path']} needs the operator token and "
                             f"the request carries {what}: send it as 'Authorization: Bearer <token>' or "
                             f"'{TOKEN_HEADER}: <token>' (the token softarm serve was started with)"},
                    headers={"WWW-Authenticate": "Bearer"},
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


_SECURITY_SCHEMES = {
    "operatorBearer": {
        "type": "http", "scheme": "bearer",
        "description": "the operator token of `softarm serve --token` (needed by every state-changing request)",
    },
    "operatorHeader": {
        "type": "apiKey", "in": "header", "name": TOKEN_HEADER,
        "description": "the same token in its own header",
    },
}
_UNAUTHORIZED = {
    "description": "no operator token, or a wrong one; nothing changed",
    "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}},
}


def install_operator_token(app: FastAPI, token: str) -> None:
    """Guard ``app``'s state-changing requests with ``token`` and declare it in the OpenAPI document.

    Call once, before the app serves (it adds :class:`OperatorTokenMiddleware`).
    """
    app.add_middleware(OperatorTokenMiddleware, token=token)
    build: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        schema.setdefault("components", {}).setdefault("securitySchemes", {}).update(_SECURITY_SCHEMES)
        for path, operations in schema.get("paths", {}).items():
            for method, operation in operations.items():
                if isinstance(operation, dict) and needs_token(method, path):
                    operation["security"] = [{"operatorBearer": []}, {"operatorHeader": []}]
                    if "ErrorResponse" in schema["components"].get("schemas", {}):
                        operation.setdefault("responses", {})["401"] = _UNAUTHORIZED
                    else:
                        operation.setdefault("responses", {})["401"] = {"description": _UNAUTHORIZED["description"]}
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


class ClientTokens:
    """Which viser clients have entered the operator token (thread-safe).

    Args:
        token: the operator token; None: no token, every client may change everything.
    """

    def __init__(self, token: str | None) -> None:
        self._token = token
        self._lock = threading.Lock()
        self._authorized: set[int] = set()

    @property
    def required(self) -> bool:
        """Whether clients must enter a token before they may change anything."""
        return self._token is not None

    def enter(self, client_id: int, text: str) -> bool:
        """Client ``client_id`` typed ``text`` as its token; returns whether it is the token.

        A wrong (or emptied) entry makes the client view-only again.
        """
        ok = self._token is None or token_matches(self._token, text.strip())
        with self._lock:
            if ok:
                self._authorized.add(client_id)
            else:
                self._authorized.discard(client_id)
        return ok

    def forget(self, client_id: int) -> None:
        """Drop a disconnected client (a reconnecting tab enters the token again)."""
        with self._lock:
            self._authorized.discard(client_id)

    def allowed(self, client_id: int | None) -> bool:
        """Whether ``client_id`` may change state (always, without a token; never for no client)."""
        if self._token is None:
            return True
        with self._lock:
            return client_id is not None and client_id in self._authorized
