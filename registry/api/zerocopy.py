"""Zero-copy file bodies: the kernel copies a blob from the page cache to the client's socket.

A proxied download through Python costs two extra copies per byte (the file
read into a buffer, the buffer into the socket) and an event-loop turn per
chunk; ``os.sendfile`` costs none of that, which is how nginx serves static
files. ``benchmarks/download_vs_nginx.py`` measured streamed chunks at 0.36x
nginx with 32 clients; this path is what closes that gap.

The ASGI "zero copy send" extension (``http.response.zerocopysend``: a file,
an offset and a count instead of body bytes) says how an app asks for it;
uvicorn does not implement it, so :func:`offer` does, for uvicorn's two HTTP
protocols, from the app's outermost layer:

    uvicorn cycle.send ◄── offer()'s send ◄── middlewares ◄── FileRangeResponse
                            │  "http.response.zerocopysend" {file, offset, count}
                            └─► wait for the transport's buffer to drain (headers are out)
                                os.sendfile(dup(socket fd), file, offset, count)   [worker thread]
                                tell the protocol `count` body bytes went out
                                cycle.send(final empty body)  → keep-alive as usual

Why each step:

* the headers go through uvicorn first, so its HTTP state is right; the body
  bytes must follow them on the wire, hence the wait for an empty write buffer;
* the socket fd is duplicated: if the client goes away, uvicorn closes *its*
  fd, and a number reused by a new connection must never receive our bytes;
* ``sendfile`` runs in a worker thread (it releases the GIL) polling the socket
  for writability, with a stall timeout, so a slow client never blocks the loop;
* the protocol is told about the bytes (h11's Content-Length writer, or
  httptools' ``expected_content_length``) so that it ends the message and
  keeps the connection alive exactly as if it had sent them;
* TLS transports are never offered the extension: ``sendfile`` would bypass
  the encryption. Nor is anything this module does not recognise: a response
  then streams its file in chunks (``FileRangeResponse``'s fallback).

What it needs of uvicorn's internals (the socket, the disconnect flag, the body accounting)
comes through :class:`registry.api.uvicorn_adapter.ResponseCycle`;
``tests/registry/test_zerocopy.py`` pins the behaviour (both protocols, ranges, keep-alive
reuse, client disconnects, the fallback).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import select
import socket
import struct
import time
from typing import Any, BinaryIO

import anyio
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response
from starlette.types import Message, Receive, Scope, Send

from registry.api.uvicorn_adapter import ResponseCycle

log = logging.getLogger("registry.download")

EXTENSION = "http.response.zerocopysend"
#: A client that accepts no byte for this long is dropped (uvicorn has no write timeout of its own);
#: ``CORAL_DOWNLOAD_STALL_SECONDS`` sets it per server.
SEND_STALL_SECONDS = 60.0
#: Concurrent sendfile threads per worker process; more downloads wait (without a thread) for one.
SENDFILE_THREADS = 64
#: Chunk size of the fallback path (fewer, larger thread hops than Starlette's default).
FALLBACK_CHUNK = 4 << 20

_limiter: anyio.CapacityLimiter | None = None


def _threads() -> anyio.CapacityLimiter:
    global _limiter
    if _limiter is None:
        _limiter = anyio.CapacityLimiter(SENDFILE_THREADS)
    return _limiter


def offer(scope: Scope, send: Send, *, stall_seconds: float = SEND_STALL_SECONDS) -> tuple[Scope, Send]:
    """``scope`` with the extension and a ``send`` that implements it, when the server is one we know."""
    cycle = ResponseCycle.of(send)
    if cycle is None or scope.get("type") != "http" or scope.get("method") != "GET":
        return scope, send
    if cycle.socket_fd() is None:
        return scope, send
    scope = {**scope, "extensions": {**(scope.get("extensions") or {}), EXTENSION: {}}}

    async def zero_copy_send(message: Message) -> None:
        if message["type"] != EXTENSION:
            await send(message)
            return
        await _send_file(cycle, send, message, stall_seconds)

    return scope, zero_copy_send


# ---------------------------------------------------------------- the transfer
async def _send_file(cycle: ResponseCycle, send: Send, message: Message, stall_seconds: float) -> None:
    file: BinaryIO = message["file"]
    offset = message.get("offset")
    offset = file.tell() if offset is None else int(offset)
    count = message.get("count")
    count = os.fstat(file.fileno()).st_size - offset if count is None else int(count)
    more_body = bool(message.get("more_body", False))
    if cycle.disconnected:
        return
    account = cycle.body_accounting(count)
    fd = cycle.socket_fd()
    if account is None or fd is None:
        # Not a Content-Length response we can account for: the bytes go through the protocol.
        await _send_chunks(send, file, offset, count, more_body)
        return
    transport = cycle.transport
    deadline = time.monotonic() + stall_seconds
    while transport.get_write_buffer_size():  # the headers (or earlier body bytes) still queued
        if time.monotonic() > deadline or cycle.disconnected:
            _reset(transport, fd)
            return
        await asyncio.sleep(0.001)
    own_fd = os.dup(fd)
    try:
        await anyio.to_thread.run_sync(
            _sendfile_all, own_fd, file.fileno(), offset, count, stall_seconds, limiter=_threads()
        )
    except (OSError, TimeoutError) as exc:
        # The client went away or stalled: nothing else can go on this connection. A reset, not a
        # FIN: the kernel would otherwise keep trickling the queued bytes to a stalled client.
        log.info("download aborted after headers: %s", exc)
        _reset(transport, own_fd)
        await asyncio.sleep(0)  # lets uvicorn see connection_lost, so it does not log an incomplete response
        return
    finally:
        os.close(own_fd)
    account()
    log.debug("sent %d bytes at offset %d with sendfile", count, offset)
    await send({"type": "http.response.body", "body": b"", "more_body": more_body})


def _reset(transport: Any, fd: int) -> None:
    # Through our own fd: the transport's may be closed already (uvloop then has none to set it on).
    with contextlib.suppress(OSError, ValueError), socket.fromfd(fd, socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    transport.abort()


def _sendfile_all(sock_fd: int, file_fd: int, offset: int, count: int, stall_seconds: float) -> None:
    poller = select.poll()
    poller.register(sock_fd, select.POLLOUT)
    stalled_since = time.monotonic()
    while count > 0:
        try:
            n = os.sendfile(sock_fd, file_fd, offset, count)
        except BlockingIOError:
            events = poller.poll(1000)
            if any(ev & (select.POLLERR | select.POLLHUP) for _, ev in events):
                raise ConnectionResetError("the client closed the connection") from None
            if time.monotonic() - stalled_since > stall_seconds:
                raise TimeoutError(f"the client accepted no byte for {stall_seconds:g} s") from None
            continue
        if n == 0:
            raise ShortFileError(f"the file ended {count} bytes early")
        offset += n
        count -= n
        stalled_since = time.monotonic()


class ShortFileError(OSError):
    """The blob is shorter than the range being sent (it cannot be: blobs are immutable)."""


async def _send_chunks(send: Send, file: BinaryIO, offset: int, count: int, more_body: bool) -> None:
    fd = file.fileno()
    end = offset + count
    while True:
        n = min(FALLBACK_CHUNK, end - offset)
        chunk = await run_in_threadpool(os.pread, fd, n, offset) if n > 0 else b""
        if n > 0 and len(chunk) != n:
            raise ShortFileError(f"the file ended {end - offset - len(chunk)} bytes early")
        offset += len(chunk)
        last = offset >= end
        await send({"type": "http.response.body", "body": chunk, "more_body": more_body or not last})
        if last:
            return


# ---------------------------------------------------------------- the response
class FileRangeResponse(Response):
    """Bytes ``[offset, offset + count)`` of an open file; zero-copy when the server offers it.

    The route opens the file (so a concurrent ``coral gc`` cannot make it vanish
    between the checks and the transfer: an open file outlives its unlink); the
    response closes it once sent (a response never sent leaves it to the garbage collector).
    """

    def __init__(
        self,
        file: BinaryIO,
        *,
        offset: int,
        count: int,
        status_code: int,
        headers: dict[str, str],
        media_type: str = "application/octet-stream",
    ) -> None:
        super().__init__(
            content=b"",
            status_code=status_code,
            headers={**headers, "Content-Length": str(count)},
            media_type=media_type,
        )
        self.file = file
        self.offset = offset
        self.count = count

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
            if EXTENSION in (scope.get("extensions") or {}):
                await send(
                    {
                        "type": EXTENSION,
                        "file": self.file,
                        "offset": self.offset,
                        "count": self.count,
                        "more_body": False,
                    }
                )
            else:
                await _send_chunks(send, self.file, self.offset, self.count, False)
        finally:
            self.file.close()
