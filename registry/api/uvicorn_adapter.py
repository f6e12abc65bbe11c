"""The one module that knows uvicorn's, h11's and httptools' internals (their versions are pinned).

Two measured gains need them, and neither library has an extension point for either:

* **A bounded request head on httptools.** httptools (llhttp, C) is uvicorn's fast parser:
  under ``benchmarks/lookup_scale.py`` parsing with h11 (pure Python) was the largest single
  cost of a small request (httptools: 1.18-1.25x the requests per second on ``/healthz``).
  But uvicorn sets httptools no bound on the head: ``on_url`` and ``on_header`` append
  whatever arrives, so a client that never ends its head grows the worker's memory without
  limit, and a middleware sees a head only once it is complete, too late.
  :class:`BoundedHttpToolsProtocol` counts the bytes of an unfinished head as they are fed to
  the parser and answers ``431`` (the registry's JSON error body) past
  ``CORAL_MAX_HTTP_HEADER_BYTES``, before any ASGI task exists. At most one socket read
  (uvloop reads up to 256 KiB) passes the bound before the check sees it. ``coral serve``
  passes the class to uvicorn as ``http=``, since uvicorn builds protocols from its config alone.
* **Zero-copy downloads.** :mod:`registry.api.zerocopy` implements the ASGI zero-copy send
  extension, which uvicorn lacks (0.77x nginx at one client against 0.39x chunked). It needs
  the connection's socket, whether the client left, and to tell the protocol that body bytes
  went out by another road: :class:`ResponseCycle` is that view of uvicorn's cycle (h11's
  Content-Length writer, or httptools' ``expected_content_length``).

``pyproject.toml`` bounds uvicorn and h11 to the releases these are tested on, so CI always
runs the newest one allowed; ``tests/registry/test_http_parser.py`` and
``tests/registry/test_zerocopy.py`` pin the behaviour, and ``tests/test_architecture.py``
fails if another module reaches into these libraries.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from registry.errors import HeadersTooLargeError
from registry.settings import Settings

__all__ = ["BoundedHttpToolsProtocol", "HttpToolsProtocol", "ResponseCycle"]


# ---------------------------------------------------------------- a bounded head on httptools
def _head_bound() -> int:
    return Settings().max_http_header_bytes


class BoundedHttpToolsProtocol(HttpToolsProtocol):
    """``HttpToolsProtocol`` that refuses a request head over the bound with 431."""

    max_head_bytes: int | None = None  # per process, from the settings on first use

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if BoundedHttpToolsProtocol.max_head_bytes is None:
            BoundedHttpToolsProtocol.max_head_bytes = _head_bound()
        self._head_bytes = 0
        self._in_head = False

    def on_message_begin(self) -> None:
        self._in_head = True
        self._head_bytes = 0
        super().on_message_begin()

    def on_headers_complete(self) -> None:
        self._in_head = False
        super().on_headers_complete()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        # After the parser saw the bytes: a head that is still unfinished holds all of them (a chunk in which
        # an earlier message ended and a new one began is counted whole: it can only over-count, by one read).
        if self._in_head and self.parser is not None and not self.transport.is_closing():
            self._head_bytes += len(data)
            limit = self.max_head_bytes or 0
            if self._head_bytes > limit:
                self._in_head = False
                self._send_431(self._head_bytes, limit)

    def _send_431(self, size: int, limit: int) -> None:
        err = HeadersTooLargeError(
            f"the request head is over {size} bytes and still not complete, over the limit of {limit}", field="headers"
        )
        body = json.dumps(err.to_dict()).encode()
        self.logger.warning("request head over %d bytes refused (431)", limit)
        self.transport.write(
            b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: application/json\r\n"
            b"content-length: %d\r\nconnection: close\r\n\r\n%s" % (len(body), body)
        )
        self.transport.close()


# ---------------------------------------------------------------- zero-copy sends
def _h11_account(cycle: Any, count: int) -> Callable[[], None] | None:
    writer: Any = getattr(getattr(cycle, "conn", None), "_writer", None)
    if type(writer).__name__ != "ContentLengthWriter" or not isinstance(getattr(writer, "_length", None), int):
        return None
    if writer._length < count:
        return None

    def account() -> None:
        writer._length -= count

    return account


def _httptools_account(cycle: Any, count: int) -> Callable[[], None] | None:
    if getattr(cycle, "chunked_encoding", None) is not False:
        return None
    if not isinstance(getattr(cycle, "expected_content_length", None), int) or cycle.expected_content_length < count:
        return None

    def account() -> None:
        cycle.expected_content_length -= count

    return account


_PROTOCOLS: dict[str, Callable[[Any, int], Callable[[], None] | None]] = {
    "uvicorn.protocols.http.h11_impl": _h11_account,
    "uvicorn.protocols.http.httptools_impl": _httptools_account,
}


class ResponseCycle:
    """uvicorn's per-request cycle (behind its ``send``), seen through what zero-copy sends need."""

    def __init__(self, cycle: Any, accounting: Callable[[Any, int], Callable[[], None] | None]) -> None:
        self._cycle = cycle
        self._accounting = accounting

    @classmethod
    def of(cls, send: Any) -> ResponseCycle | None:
        """The cycle behind an ASGI ``send`` when the server is a uvicorn protocol we know, else None."""
        cycle = getattr(send, "__self__", None)
        accounting = _PROTOCOLS.get(type(cycle).__module__) if cycle is not None else None
        return cls(cycle, accounting) if accounting is not None else None

    @property
    def transport(self) -> Any:
        return self._cycle.transport

    @property
    def disconnected(self) -> bool:
        return bool(getattr(self._cycle, "disconnected", False))

    def socket_fd(self) -> int | None:
        """The connection's socket fd, or None where bytes must not bypass the transport (TLS)."""
        transport = getattr(self._cycle, "transport", None)
        if transport is None or transport.get_extra_info("sslcontext") is not None:
            return None
        if transport.get_extra_info("ssl_object") is not None:
            return None
        sock = transport.get_extra_info("socket")
        try:
            fd = sock.fileno() if sock is not None else -1
        except (OSError, ValueError):
            return None
        return fd if fd >= 0 else None

    def body_accounting(self, count: int) -> Callable[[], None] | None:
        """A callable telling the protocol ``count`` body bytes were sent, or None if it cannot be told."""
        return self._accounting(self._cycle, count)
