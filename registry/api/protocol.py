"""uvicorn's httptools protocol with the request head bounded, as h11's is.

Why not h11: it parses HTTP in pure Python. Under ``benchmarks/lookup_scale.py`` (64 keep-alive
clients on 2 cores) parsing and writing with h11 was the largest single cost of a small request,
more than the route. httptools (llhttp, C) is uvicorn's fast parser, but uvicorn sets it no bound
on the head: ``on_url`` and ``on_header`` append whatever arrives, so a client that never ends its
head grows the worker's memory without limit. ``HeaderLimitMiddleware`` checks a head only once it
is complete, too late for that.

Here the bytes of an unfinished head are counted as they are fed to the parser, and a head over
``CORAL_MAX_HTTP_HEADER_BYTES`` is answered ``431`` (the registry's JSON error body) and the
connection closed, before any ASGI task exists. At most one socket read (uvloop reads up to
256 KiB) passes the bound before the check sees it; llhttp itself keeps no copy of the head.

``coral serve`` passes the class to uvicorn as ``http=`` with its bound in the environment
(``CORAL_MAX_HTTP_HEADER_BYTES``, read by :class:`registry.settings.Settings`), since uvicorn builds
protocols from its config alone.
"""

from __future__ import annotations

import json
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from registry.errors import HeadersTooLargeError
from registry.settings import Settings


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
