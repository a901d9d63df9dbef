"""A size limit on request bodies, for the whole REST API: :class:`RequestSizeLimit`.

No request of the console's API needs more than a few kilobytes (the longest is a goal
script, at most :data:`controllers.goals.MAX_SCRIPT_CHARS` characters), while a body of
megabytes would be read, parsed and validated by the UI process before any check of
its content could refuse it. This pure ASGI middleware answers 413 with
``{"detail": "..."}`` (the console's error body, :class:`console.api_common.ErrorResponse`)
saying the limit, before the application sees the request:

- with a ``Content-Length`` header, from the header alone (the body is never read; the
  server itself holds the client to the length it declared);
- without one (``Transfer-Encoding: chunked``), while the body streams in: it is read
  and counted up to the limit, then handed to the application as it came.

WebSocket connections and the lifespan pass untouched.
"""

from __future__ import annotations

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["DEFAULT_MAX_BODY_BYTES", "RequestSizeLimit"]

DEFAULT_MAX_BODY_BYTES = 64 * 1024
"""The largest request body the console takes, bytes (64 KiB)."""


def _limit_text(max_bytes: int) -> str:
    return f"{max_bytes} bytes ({max_bytes / 1024:g} KiB)"


class RequestSizeLimit:
    """ASGI middleware answering 413 to an HTTP request whose body exceeds ``max_body_bytes``.

    Args:
        app: the application it guards.
        max_body_bytes: the largest body passed on (default :data:`DEFAULT_MAX_BODY_BYTES`).
    """

    def __init__(self, app: ASGIApp, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> None:
        if max_body_bytes < 0:
            raise ValueError(f"max_body_bytes must be >= 0, got {max_body_bytes}")
        self.app = app
        self.max_body_bytes = int(max_body_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = next((value for key, value in scope.get("headers", ()) if key.lower() == b"content-length"), None)
        if declared is not None:
            text = declared.decode("latin-1").strip()
            if not text.isascii() or not text.isdigit():
                await self._refuse(scope, receive, send, 400, f"Content-Length {text!r} is not a number of bytes")
                return
            if int(text) > self.max_body_bytes:
                await self._refuse(scope, receive, send, 413, f"the request body has {int(text)} bytes; the "
                                   f"console takes at most {_limit_text(self.max_body_bytes)}")
                return
            await self.app(scope, receive, send)  # the server delivers exactly the declared length
            return
        # no Content-Length: read the streamed body, counting, then replay it
        messages: list[Message] = []
        size = 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break  # the client left (http.disconnect): the application sees that too
            size += len(message.get("body", b""))
            if size > self.max_body_bytes:
                await self._refuse(scope, receive, send, 413, "the request body is larger than the console "
                                   f"takes, at most {_limit_text(self.max_body_bytes)}")
                return
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _refuse(scope: Scope, receive: Receive, send: Send, status: int, detail: str) -> None:
        response = JSONResponse(status_code=status, content={"detail": detail}, headers={"Connection": "close"})
        await response(scope, receive, send)
