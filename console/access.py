"""Who may reach the console and who may drive the arm: one access policy for both servers.

``softarm serve`` runs two servers, the REST API with the operator page (FastAPI) and the
3D view with its GUI (viser). Both answer only what :class:`AccessPolicy` lets through,
decided once per request or WebSocket handshake by :meth:`AccessPolicy.decide` (pure: the
facts of a request in, a refusal or a pass out), and enforced by :class:`AccessMiddleware`
(FastAPI) and :mod:`console.viser_guard` (viser):

1. **Host allow-list** (DNS rebinding): the ``Host`` header must name this computer's
   loopback (``localhost``, ``127.x.x.x``, ``::1``), the address given with ``--host``
   (with a wildcard ``--host``: this computer's own host name and addresses) or a name added
   with ``--allow-host``; anything else gets 403, on every request, reads included.
2. **Origin**: a state-changing request (POST, PUT, PATCH, DELETE) and every WebSocket
   handshake that carries an ``Origin`` (or, without one, a ``Referer``) that is not one of
   the console's own origins (``http://<allowed name>:<its ports>``) gets 403: a web page of
   another site cannot drive the arm, not even with a bodiless ``no-cors`` POST. Requests
   with neither header (curl, scripts) are judged by the token rule alone.
3. **Operator token**, as a notebook server has: ``softarm serve`` makes a random one at
   start and prints the operator page's URL with it (``?token=...``); ``--token`` or
   :data:`TOKEN_ENV` set one (at least :data:`MIN_TOKEN_LENGTH` characters), ``--no-token``
   turns it off on loopback only (:func:`serve_token`). With a token, every state-changing
   request needs it (``Authorization: Bearer <token>`` or ``X-Softarm-Token: <token>``,
   401 without), except engaging the emergency stop (``POST /api/estop``,
   :data:`OPEN_WRITES`: stopping is never locked; clearing it is). Reading stays open on
   loopback; beyond loopback every read of ``/api/`` needs the token too (but
   ``/api/health``), as does a WebSocket (query parameter ``token``, since a browser cannot
   set headers on one). The operator page, its scripts and the API docs are static and stay
   open.
4. **viser clients** (:class:`ClientTokens`): a tab whose handshake carried the token (the
   operator page passes it to the embedded 3D view) is an operator; any other tab is
   view-only until it types the token in its own field.

Tokens are compared with :func:`hmac.compare_digest` (no timing side channel) and never
echoed in an answer or a log line.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import secrets
import socket
import threading
import urllib.parse
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from fastapi import FastAPI
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

__all__ = [
    "MIN_TOKEN_LENGTH",
    "TOKEN_ENV",
    "TOKEN_HEADER",
    "TOKEN_QUERY",
    "STATE_CHANGING_METHODS",
    "OPEN_WRITES",
    "OPEN_READS",
    "VIEW_ONLY_MESSAGE",
    "AccessError",
    "AccessPolicy",
    "Decision",
    "RequestFacts",
    "is_loopback",
    "check_serve_access",
    "serve_token",
    "token_matches",
    "request_token",
    "needs_token",
    "AccessMiddleware",
    "install_access",
    "install_operator_token",
    "ClientTokens",
    "header_pairs",
]

logger = logging.getLogger(__name__)

MIN_TOKEN_LENGTH = 16
"""The shortest operator token accepted (a short one is guessed too easily over a network)."""
TOKEN_ENV = "SOFTARM_TOKEN"
"""The environment variable ``softarm serve`` reads the token from when ``--token`` is not given."""
TOKEN_HEADER = "X-Softarm-Token"
"""The header that carries the token (besides ``Authorization: Bearer``)."""
TOKEN_QUERY = "token"
"""The query parameter that carries the token where no header can: the page's URL, a WebSocket."""
STATE_CHANGING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
"""HTTP methods that change state; the others only read."""
OPEN_WRITES = frozenset({("POST", "/api/estop")})
"""State-changing requests that need no token: engaging the emergency stop (stopping is never locked)."""
OPEN_READS = frozenset({"/api/health"})
"""``/api/`` reads that need no token beyond loopback (a monitor may poll whether the console is up)."""
VIEW_ONLY_MESSAGE = "view-only: enter the operator token"
"""What a viser client without the token is told when it tries to change something."""

_BEARER = "bearer "
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
_WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})
_WEB_SCHEMES = ("http", "https")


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
                f"--token=TOKEN or the environment variable {TOKEN_ENV} (at least {MIN_TOKEN_LENGTH} "
                "characters, e.g. `python -c \"import secrets; print(secrets.token_urlsafe(24))\"`), "
                "or leave both out and use the token softarm serve makes, or listen on 127.0.0.1"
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


def serve_token(host: str, given: str | None, *, no_token: bool = False) -> str | None:
    """The operator token of ``softarm serve``: ``given`` (``--token`` or :data:`TOKEN_ENV`),
    checked (:func:`check_serve_access`); without one a fresh random token (a notebook
    server's way: every start a new one, printed in the page's URL); None with ``no_token``,
    which only loopback allows.

    Raises:
        AccessError: ``no_token`` beyond loopback, ``no_token`` together with a token, or a
            token :func:`check_serve_access` refuses.
    """
    if no_token:
        if given:
            raise AccessError("--no-token and an operator token (--token or $SOFTARM_TOKEN) contradict each other")
        if not is_loopback(host):
            raise AccessError(
                f"--no-token is only allowed on loopback: --host {host} exposes the console beyond this "
                "computer, where every change needs the operator token"
            )
        return None
    return check_serve_access(host, given or secrets.token_urlsafe(24))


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


def _host_name(value: str) -> str | None:
    """The name part of a ``Host`` header or URL authority (lower case, IPv6 without brackets)."""
    text = value.strip().lower()
    if not text:
        return None
    if text.startswith("["):
        end = text.find("]")
        return text[1:end] if end > 0 else None
    if text.count(":") > 1:  # a bare IPv6 address (no port)
        return text
    return text.partition(":")[0] or None


def _this_computers_names() -> set[str]:
    """This computer's host name and addresses: what a wildcard ``--host`` is reached by on a lab network."""
    names: set[str] = set()
    for name in {socket.gethostname(), socket.getfqdn()}:
        if not name:
            continue
        names.add(name.lower())
        try:
            for info in socket.getaddrinfo(name, None):
                names.add(str(info[4][0]).lower())
        except OSError:
            pass
    return names


@dataclass(frozen=True)
class RequestFacts:
    """What the access decision reads of one HTTP request or WebSocket handshake.

    Attributes:
        kind: "http" or "websocket".
        method: the HTTP method ("GET" for a WebSocket handshake).
        path: the path without the query.
        host: the ``Host`` header (None when missing).
        origin: the ``Origin`` header, else None.
        referer: the ``Referer`` header, else None.
        token: the token it carries (header, bearer or :data:`TOKEN_QUERY`), else None.
    """

    kind: Literal["http", "websocket"]
    method: str
    path: str
    host: str | None
    origin: str | None = None
    referer: str | None = None
    token: str | None = None

    @classmethod
    def from_headers(cls, kind: Literal["http", "websocket"], method: str, target: str,
                     headers: Iterable[tuple[str, str]]) -> RequestFacts:
        """The facts of a request line (``target``: path and query) and its headers, as text pairs."""
        path, _, query = target.partition("?")
        values: dict[str, str] = {}
        raw: list[tuple[bytes, bytes]] = []
        for key, value in headers:
            values.setdefault(key.lower(), value)
            raw.append((key.encode("latin-1"), value.encode("latin-1", "replace")))
        token = request_token(raw)
        if token is None and query:
            token = (urllib.parse.parse_qs(query).get(TOKEN_QUERY) or [None])[0]
        return cls(kind, method.upper(), urllib.parse.unquote(path) or "/", values.get("host"),
                   values.get("origin"), values.get("referer"), token)

    @classmethod
    def from_asgi(cls, scope: Scope) -> RequestFacts:
        """The facts of an ASGI ``http`` or ``websocket`` scope."""
        headers = [(k.decode("latin-1"), v.decode("latin-1")) for k, v in scope.get("headers", ())]
        query = scope.get("query_string", b"").decode("latin-1")
        target = scope.get("path", "/") + (f"?{query}" if query else "")
        kind: Literal["http", "websocket"] = "websocket" if scope["type"] == "websocket" else "http"
        return cls.from_headers(kind, scope.get("method", "GET"), target, headers)


@dataclass(frozen=True)
class Decision:
    """What :meth:`AccessPolicy.decide` says of a request.

    Attributes:
        status: 0 to let it through; else the HTTP status to refuse it with (401, 403).
        detail: why it was refused (never the token).
        operator: whether it carries the operator token (or none is needed): a viser client
            that is an operator may change the plant from its first message.
    """

    status: int
    detail: str = ""
    operator: bool = False

    @property
    def allowed(self) -> bool:
        return self.status == 0


@dataclass(frozen=True)
class AccessPolicy:
    """The console's access boundary (see the module docstring for the rules).

    Attributes:
        token: the operator token; None: no token (loopback only).
        hosts: the ``Host`` names accepted (lower case, without port); None: any (a test
            app or an embedding that checks hosts itself).
        ports: the console's own ports (REST API, viser); an origin must be
            ``http(s)://<one of hosts>:<one of ports>``. Empty: no origin is the console's own,
            so every request that carries one is refused.
        loopback: whether the console listens on loopback only (reads then need no token).
    """

    token: str | None = None
    hosts: frozenset[str] | None = None
    ports: frozenset[int] = field(default_factory=frozenset)
    loopback: bool = True

    @classmethod
    def for_serve(cls, host: str, token: str | None, *, allow_hosts: Iterable[str] = (),
                  ports: Iterable[int] = ()) -> AccessPolicy:
        """The policy of ``softarm serve --host host``: loopback names, ``host`` itself (a
        wildcard: this computer's own names and addresses) and ``allow_hosts``."""
        names = set(_LOOPBACK_NAMES)
        bare = host.strip().strip("[]").lower()
        if bare in _WILDCARD_HOSTS:
            names |= _this_computers_names()
        else:
            names.add(bare)
        for name in allow_hosts:
            cleaned = _host_name(name)
            if cleaned is None:
                raise AccessError(f"--allow-host {name!r} is not a host name")
            names.add(cleaned)
        return cls(token=token, hosts=frozenset(names), ports=frozenset(int(p) for p in ports),
                   loopback=is_loopback(host))

    def serving(self, port: int) -> AccessPolicy:
        """This policy with ``port`` among the console's own (viser's, once it has one)."""
        return replace(self, ports=self.ports | {int(port)})

    def host_allowed(self, host: str | None) -> bool:
        """Whether a ``Host`` header names this console (always, when hosts are not checked)."""
        if self.hosts is None:
            return True
        name = _host_name(host or "")
        if name is None:
            return False
        if name in self.hosts:
            return True
        try:
            return ipaddress.ip_address(name).is_loopback  # 127.0.1.1, ...: loopback too
        except ValueError:
            return False

    def origin_allowed(self, origin: str) -> bool:
        """Whether ``origin`` (``scheme://name[:port]``, or a Referer URL) is one of the console's own."""
        try:
            url = urllib.parse.urlsplit(origin.strip())
            port = url.port
        except ValueError:
            return False
        if url.scheme not in _WEB_SCHEMES or url.hostname is None:
            return False  # "null" (a sandboxed frame, a file), another scheme
        if port is None:
            port = 443 if url.scheme == "https" else 80
        return port in self.ports and self.host_allowed(url.hostname)

    def decide(self, request: RequestFacts) -> Decision:
        """Let ``request`` through or refuse it, by the rules of the module docstring (pure)."""
        if not self.host_allowed(request.host):
            shown = _host_name(request.host or "") or "(none)"
            return Decision(403, f"Host {shown!r} is not one of this console's names; if you reached it by "
                            f"that name on purpose, start softarm serve with --allow-host {shown}")
        changes = request.kind == "websocket" or request.method in STATE_CHANGING_METHODS
        if changes and self.hosts is not None:
            source = request.origin if request.origin is not None else request.referer
            if source is not None and not self.origin_allowed(source):
                what = "Origin" if request.origin is not None else "Referer"
                return Decision(403, f"{request.method} {request.path} refused: it comes from another site "
                                f"({what} {source.strip()[:100]!r}); only the console's own pages may change it")
        if self.token is None:
            return Decision(0, operator=True)
        if request.token is not None and not token_matches(self.token, request.token):
            return Decision(401, f"{request.method} {request.path} needs the operator token and the request "
                            "carries a wrong operator token")
        operator = request.token is not None
        if operator:
            return Decision(0, operator=True)
        if request.kind == "http" and needs_token(request.method, request.path):
            return Decision(401, f"{request.method} {request.path} needs the operator token and the request "
                            f"carries no operator token: send it as 'Authorization: Bearer <token>' or "
                            f"'{TOKEN_HEADER}: <token>' (the token softarm serve printed)")
        if not self.loopback and self._read_needs_token(request):
            return Decision(401, f"{request.path}: beyond loopback reading needs the operator token too "
                            f"('{TOKEN_HEADER}: <token>', or ?{TOKEN_QUERY}=<token> on a WebSocket)")
        return Decision(0)

    @staticmethod
    def _read_needs_token(request: RequestFacts) -> bool:
        if request.kind == "websocket":
            return True
        path = request.path.rstrip("/") or "/"
        return path.startswith("/api/") and path not in OPEN_READS


class AccessMiddleware:
    """ASGI middleware enforcing an :class:`AccessPolicy` in front of every route (those added
    later and those of included routers too: a new endpoint is guarded without doing
    anything). A refused HTTP request gets its status and ``{"detail": "..."}``; a refused
    WebSocket handshake is closed before it is accepted (the client sees HTTP 403)."""

    def __init__(self, app: ASGIApp, policy: AccessPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        decision = self.policy.decide(RequestFacts.from_asgi(scope))
        if decision.allowed:
            await self.app(scope, receive, send)
            return
        logger.warning("refused %s %s: %s", scope.get("method", "WEBSOCKET"), scope.get("path"), decision.detail)
        if scope["type"] == "websocket":
            message = await receive()
            if message["type"] == "websocket.connect":
                await send({"type": "websocket.close", "code": 1008, "reason": decision.detail[:120]})
            return
        headers = {"WWW-Authenticate": "Bearer"} if decision.status == 401 else None
        response = JSONResponse(status_code=decision.status, content={"detail": decision.detail}, headers=headers)
        await response(scope, receive, send)


_SECURITY_SCHEMES = {
    "operatorBearer": {
        "type": "http", "scheme": "bearer",
        "description": "the operator token softarm serve printed (or --token): needed by every state-changing "
        "request, and beyond loopback by every read of /api/ but /api/health",
    },
    "operatorHeader": {
        "type": "apiKey", "in": "header", "name": TOKEN_HEADER,
        "description": "the same token in its own header",
    },
}
_ERROR_SCHEMA = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}
_UNAUTHORIZED = "no operator token, or a wrong one; nothing changed"
_FORBIDDEN = "an unknown Host (DNS rebinding), or a change from another site's page (Origin); nothing changed"


def install_access(app: FastAPI, policy: AccessPolicy) -> None:
    """Enforce ``policy`` on ``app`` (:class:`AccessMiddleware`) and declare it in the OpenAPI
    document: the token's schemes on the operations that need it, 401 and 403 answers with
    the error schema. Call once, before the app serves."""
    app.add_middleware(AccessMiddleware, policy=policy)
    build: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        components = schema.setdefault("components", {})
        has_error = "ErrorResponse" in components.get("schemas", {})
        if policy.token is not None:
            components.setdefault("securitySchemes", {}).update(_SECURITY_SCHEMES)
        for path, operations in schema.get("paths", {}).items():
            for method, operation in operations.items():
                if not isinstance(operation, dict):
                    continue
                responses = operation.setdefault("responses", {})
                if policy.hosts is not None:
                    responses["403"] = _answer(_FORBIDDEN, has_error)
                if policy.token is None:
                    continue
                facts = RequestFacts("http", method.upper(), path, None)
                if needs_token(method, path) or (not policy.loopback and policy._read_needs_token(facts)):  # noqa: SLF001
                    operation["security"] = [{"operatorBearer": []}, {"operatorHeader": []}]
                    responses["401"] = _answer(_UNAUTHORIZED, has_error)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _answer(description: str, has_error_schema: bool) -> dict[str, Any]:
    return {"description": description, **({"content": _ERROR_SCHEMA} if has_error_schema else {})}


def install_operator_token(app: FastAPI, token: str) -> None:
    """Guard ``app``'s state-changing requests with ``token`` alone (no Host or Origin checks:
    an app embedded behind a server that does those)."""
    install_access(app, AccessPolicy(token=token))


class ClientTokens:
    """Which viser clients may change the plant (thread-safe): those whose handshake carried
    the operator token, or that typed it in their own field.

    Args:
        token: the operator token; None: no token, every client may change everything.
    """

    def __init__(self, token: str | None) -> None:
        self._token = token
        self._lock = threading.Lock()
        self._authorized: set[int] = set()

    @property
    def required(self) -> bool:
        """Whether clients must give the token before they may change anything."""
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

    def authorize(self, client_id: int) -> None:
        """Client ``client_id`` proved it holds the token another way (its handshake carried it)."""
        with self._lock:
            self._authorized.add(client_id)

    def forget(self, client_id: int) -> None:
        """Drop a disconnected client (a reconnecting tab gives the token again)."""
        with self._lock:
            self._authorized.discard(client_id)

    def allowed(self, client_id: int | None) -> bool:
        """Whether ``client_id`` may change state (always, without a token; never for no client)."""
        if self._token is None:
            return True
        with self._lock:
            return client_id is not None and client_id in self._authorized


def header_pairs(headers: Mapping[str, str] | Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """Header (name, value) pairs from a mapping or an iterable of pairs (a websockets ``Headers``)."""
    items = headers.raw_items() if hasattr(headers, "raw_items") else (
        headers.items() if isinstance(headers, Mapping) else headers)
    return [(str(k), str(v)) for k, v in items]
