"""Bound requests: heads to ``CORAL_MAX_HTTP_HEADER_BYTES``, JSON bodies to ``CORAL_MAX_JSON_BYTES``.

The upload route bounds its own stream.

A pure ASGI middleware, so nothing is buffered before the check: a declared
``Content-Length`` over the bound is refused at once with 413, and a chunked
body is cut off as soon as it passes the bound.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from registry.errors import HeadersTooLargeError, PayloadTooLargeError


class HeaderLimitMiddleware:
    """h11 bounds a head only while it is incomplete; one that arrives whole in a single read
    passes it, so the total is checked again here, before any route sees the request."""

    def __init__(self, app: ASGIApp, *, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            # name + ": " + value + CRLF per header, plus the request line's target.
            size = len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"")
            size += sum(len(name) + len(value) + 4 for name, value in scope.get("headers", ()))
            if size > self.max_bytes:
                await _send_error(
                    send,
                    HeadersTooLargeError(
                        f"the request head is {size} bytes, over the limit of {self.max_bytes}", field="headers"
                    ),
                )
                return
        await self.app(scope, receive, send)


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, *, max_bytes: int, exempt: Callable[[Scope], bool]) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.exempt = exempt

    def _error(self) -> PayloadTooLargeError:
        return PayloadTooLargeError(
            f"the request body is over {self.max_bytes} bytes",
            field="body",
            fix="JSON bodies are small; raise CORAL_MAX_JSON_BYTES if you really need more.",
        )

    def _declared_over(self, scope: Scope) -> bool:
        """A Content-Length over the bound (one that is not a number declares nothing)."""
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > self.max_bytes:
                    return True
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.exempt(scope):
            await self.app(scope, receive, send)
            return
        if self._declared_over(scope):
            await _send_error(send, self._error())
            return
        seen = 0
        overflow = False
        started = False

        async def limited() -> Message:
            nonlocal seen, overflow
            if overflow:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    overflow = True
                    raise self._error()
            return message

        async def guarded(message: Message) -> None:
            # Whatever the app answers to a body we cut off (FastAPI turns the error
            # raised in receive() into "400 error parsing the body") is replaced by the 413.
            nonlocal started
            if overflow and not started:
                return
            started = True
            await send(message)

        try:
            await self.app(scope, limited, guarded)
        except Exception:
            if not overflow:
                raise
        if overflow and not started:
            await _send_error(send, self._error())


async def _send_error(send: Send, exc: PayloadTooLargeError | HeadersTooLargeError) -> None:
    import json

    body = json.dumps(exc.to_dict()).encode()
    headers: list[Any] = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]
    await send({"type": "http.response.start", "status": exc.http_status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
