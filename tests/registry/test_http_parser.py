"""``coral serve``'s HTTP parser (``CORAL_HTTP_PARSER``): httptools with the head bounded by
``registry.api.uvicorn_adapter``, or h11. Both on a real ``coral serve``.

The case that matters: a client that trickles a head and never ends it. uvicorn's own httptools
protocol appends it to memory without a bound; ours answers 431 once it passes
``CORAL_MAX_HTTP_HEADER_BYTES``.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.support.server import LiveRegistry, read_until_closed

LIMIT = 16 * 1024


def _rss_kib(pid: int) -> int:
    """Resident set of the server's (only) process: VmRSS from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _trickle(port: int, head: bytes, *, piece: int, total: int) -> tuple[bytes, int]:
    """Send ``head`` then padding in ``piece``-byte writes up to ``total`` bytes, never ending the head;
    returns what the server answered and how many bytes were sent before it closed."""
    sent = 0
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(head)
        sent += len(head)
        pad = b"X-Pad: " + b"p" * (piece - 9) + b"\r\n"
        try:
            while sent < total:
                s.sendall(pad)
                sent += len(pad)
                time.sleep(0.0005)
        except (BrokenPipeError, ConnectionResetError):
            pass
        return read_until_closed(s), sent


@pytest.fixture(scope="module", params=["httptools", "h11"])
def live(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[str, LiveRegistry]]:
    env = {"CORAL_HTTP_PARSER": request.param, "CORAL_MAX_HTTP_HEADER_BYTES": str(LIMIT)}
    with LiveRegistry(tmp_path_factory.mktemp(f"parser-{request.param}"), env=env) as reg:
        yield request.param, reg


def test_serves_keep_alive_and_pipelined_requests(live: tuple[str, LiveRegistry]) -> None:
    _parser, reg = live
    with httpx.Client(base_url=reg.url) as client:
        for _ in range(20):  # one connection
            r = client.get("/healthz")
            assert r.status_code == 200, r.text
        r = client.get("/api/v1/experts", params={"instruction": "pick up the bowl", "limit": 5})
        assert r.status_code == 200 and r.json()["count"] == 0
    # Two requests in one write: both answered, in order.
    two = (
        b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
        b"GET /api/v1/experts?limit=1 HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", reg.port), timeout=30) as s:
        s.sendall(two)
        out = read_until_closed(s)
    assert out.count(b"HTTP/1.1 200") == 2, out[:500]
    assert b'"count":0' in out.replace(b" ", b"")


def test_endless_head_is_refused_with_431_and_memory_stays_bounded(live: tuple[str, LiveRegistry]) -> None:
    parser, reg = live
    assert reg.proc is not None
    before = _rss_kib(reg.proc.pid)
    # 64 MB offered, 1 KiB a write, the head never ends: refused after about LIMIT bytes.
    answer, sent = _trickle(reg.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n", piece=1024, total=64 << 20)
    status = answer.split(b"\r\n", 1)[0]
    if parser == "httptools":
        assert status.startswith(b"HTTP/1.1 431"), answer[:300]
        body = json.loads(answer.split(b"\r\n\r\n", 1)[1])
        assert body["error"] == "headers_too_large" and "CORAL_MAX_HTTP_HEADER_BYTES" in body["detail"], body
    else:
        assert status.split()[1] in (b"431", b"400"), answer[:300]  # h11's own refusal
    # The server stopped reading long before 64 MB: what it took is bounded by the socket buffers.
    assert sent < 16 << 20, sent
    assert _rss_kib(reg.proc.pid) - before < 16 * 1024, "the worker's memory grew with the unfinished head"
    assert httpx.get(f"{reg.url}/healthz", timeout=30).status_code == 200  # still serving


def test_complete_head_over_the_bound_gets_431_from_the_app(live: tuple[str, LiveRegistry]) -> None:
    """A head that arrives whole in one read passes the parser's count; HeaderLimitMiddleware refuses it."""
    parser, reg = live
    head = (
        b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n" + b"X-Pad: " + b"p" * (LIMIT + 100) + b"\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", reg.port), timeout=30) as s:
        s.sendall(head)
        out = read_until_closed(s)
    assert out.split(b"\r\n", 1)[0].split()[1] in ((b"431",) if parser == "httptools" else (b"431", b"400")), out[:300]
    fine = b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\nX-Pad: " + b"p" * (LIMIT // 2) + b"\r\n\r\n"
    with socket.create_connection(("127.0.0.1", reg.port), timeout=30) as s:
        s.sendall(fine)
        out = s.recv(65536)
    assert out.startswith(b"HTTP/1.1 200"), out[:300]


def test_uvicorns_plain_httptools_would_buffer_the_endless_head() -> None:
    """The control: without the bound, httptools' protocol keeps every byte of an unfinished head.

    Driven in-process with a stub transport, so the test shows what ``BoundedHttpToolsProtocol`` adds."""
    import asyncio

    from uvicorn.config import Config
    from uvicorn.server import ServerState

    from registry.api.uvicorn_adapter import BoundedHttpToolsProtocol, HttpToolsProtocol

    class Transport(asyncio.Transport):
        def __init__(self) -> None:
            super().__init__()
            self.out = b""
            self.closed = False

        def get_extra_info(self, name: str, default: object = None) -> object:
            return {"sockname": ("127.0.0.1", 1), "peername": ("127.0.0.1", 2)}.get(name, default)

        def write(self, data: bytes) -> None:  # type: ignore[override]
            self.out += bytes(data)

        def close(self) -> None:
            self.closed = True

        def is_closing(self) -> bool:
            return self.closed

    async def app(scope: object, receive: object, send: object) -> None:
        raise AssertionError("no request may reach the app")

    async def feed(cls: type[HttpToolsProtocol]) -> Transport:
        config = Config(app=app, http="httptools")
        config.load()
        os.environ["CORAL_MAX_HTTP_HEADER_BYTES"] = str(LIMIT)
        BoundedHttpToolsProtocol.max_head_bytes = None
        proto = cls(config=config, server_state=ServerState(), app_state={})
        transport = Transport()
        proto.connection_made(transport)
        proto.data_received(b"GET / HTTP/1.1\r\nHost: x\r\nX-Pad: ")
        for _ in range(256):  # 1 MiB of one header value
            if transport.closed:
                break
            proto.data_received(b"p" * 4096)
        return transport

    try:
        plain = asyncio.run(feed(HttpToolsProtocol))
        bounded = asyncio.run(feed(BoundedHttpToolsProtocol))
    finally:
        os.environ.pop("CORAL_MAX_HTTP_HEADER_BYTES", None)
        BoundedHttpToolsProtocol.max_head_bytes = None
    assert not plain.closed and plain.out == b""  # took 1 MiB and is waiting for more
    assert bounded.closed and bounded.out.startswith(b"HTTP/1.1 431"), bounded.out[:200]
