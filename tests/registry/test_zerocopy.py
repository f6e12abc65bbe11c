"""Zero-copy downloads (registry.api.zerocopy) against real servers: the bytes, the HTTP framing, the failures.

The module reaches into uvicorn's two HTTP protocols; these tests pin that it
still does the right thing with each: whole files and ranges byte-exact,
keep-alive connections reusable after a sendfile body, a client that hangs up
or stalls costs nothing lasting, TLS is never given raw sendfile, and the
chunked fallback serves the same bytes.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import socket
import ssl
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, LiveRegistry, base_env, free_port

#: Bigger than any loopback socket buffer, so a transfer spans many sendfile calls and poll waits.
BIG = 24 << 20


@contextmanager
def served(tmp: Path, **env: str) -> Iterator[tuple[LiveRegistry, dict[str, Any], bytes]]:
    """A registry (debug log, so the sendfile path is visible) holding one ~24 MB expert."""
    live = LiveRegistry(tmp / "data", env={"CORAL_LOG_LEVEL": "debug", **env})
    with live:
        admin = live.headers(live.token("admin"))
        backbone = fake_backbone_hash(f"zc-{uuid.uuid4().hex}")
        r = httpx.post(f"{live.api}/backbones", json={"hash": backbone, "name": "zc"}, headers=admin, timeout=30)
        assert r.status_code == 201, r.text
        path = make_expert_file(
            tmp / "big.safetensors", instruction="stack the blocks", backbone_hash=backbone, extra_bytes=BIG
        )
        data = path.read_bytes()
        r = httpx.post(f"{live.api}/experts", files={"file": ("e.safetensors", data)}, headers=admin, timeout=120)
        assert r.status_code == 201, r.text
        yield live, r.json(), data


def sendfile_lines(log: str) -> int:
    return log.count("with sendfile")


def get_on(
    conn: http.client.HTTPConnection, path: str, headers: dict[str, str] | None = None
) -> tuple[int, dict[str, str], bytes]:
    conn.request("GET", path, headers=headers or {})
    resp = conn.getresponse()
    return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()


def test_whole_file_ranges_and_keep_alive_through_sendfile(tmp_path: Path) -> None:
    with served(tmp_path) as (live, expert, data):
        path = f"/api/v1/experts/{expert['id']}/file"
        conn = http.client.HTTPConnection("127.0.0.1", live.port, timeout=60)
        # One connection for everything: each sendfile body must leave uvicorn's HTTP state
        # exactly as if it had written the bytes itself, or the next request on it breaks.
        status, headers, body = get_on(conn, path)
        assert status == 200 and body == data
        assert headers["etag"] == f'"{expert["sha256"]}"' and int(headers["content-length"]) == len(data)
        assert hashlib.sha256(body).hexdigest() == expert["sha256"]
        cases = [
            ("bytes=0-0", 0, 1),
            ("bytes=100-", 100, len(data)),
            ("bytes=-4096", len(data) - 4096, len(data)),
            (f"bytes=1000-{len(data) // 2}", 1000, len(data) // 2 + 1),
        ]
        for rng, start, end in cases:
            status, headers, body = get_on(conn, path, {"Range": rng})
            assert status == 206, rng
            assert body == data[start:end], rng
            assert headers["content-range"] == f"bytes {start}-{end - 1}/{len(data)}"
        status, _, body = get_on(conn, "/api/v1/experts?limit=1")
        assert status == 200 and body.startswith(b"{")
        status, _, body = get_on(conn, path)
        assert status == 200 and body == data
        conn.close()
        # Every body above (whole and ranges) went by sendfile, not by the chunked fallback. The server logs
        # it after the last byte left, so the client can read the body before the line is written: wait for it.
        deadline = time.monotonic() + 10
        while sendfile_lines(live.log()) < 2 + len(cases) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sendfile_lines(live.log()) == 2 + len(cases)


def test_fallback_without_zero_copy_serves_the_same_bytes(tmp_path: Path) -> None:
    with served(tmp_path, CORAL_ZERO_COPY_DOWNLOADS="0") as (live, expert, data):
        path = f"/api/v1/experts/{expert['id']}/file"
        conn = http.client.HTTPConnection("127.0.0.1", live.port, timeout=60)
        assert get_on(conn, path)[2] == data
        assert get_on(conn, path, {"Range": "bytes=5-9"})[2] == data[5:10]
        conn.close()
        assert sendfile_lines(live.log()) == 0


def _fd_count(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def test_client_hanging_up_or_stalling_mid_body_costs_nothing(tmp_path: Path) -> None:
    with served(tmp_path, CORAL_DOWNLOAD_STALL_SECONDS="2") as (live, expert, data):
        assert live.proc is not None
        path = f"/api/v1/experts/{expert['id']}/file"
        httpx.get(f"{live.api}/experts/{expert['id']}/file", timeout=60)  # warm: threads, pools
        fds_before = _fd_count(live.proc.pid)
        request = f"GET {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode()
        # Hang-ups: read a little of the body, then reset the connection.
        for _ in range(5):
            with socket.create_connection(("127.0.0.1", live.port)) as s:
                s.sendall(request)
                s.recv(65536)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        # A stall: ask and never read. The server gives up after CORAL_DOWNLOAD_STALL_SECONDS
        # and resets the connection (a FIN would leave the kernel trickling queued bytes).
        with socket.create_connection(("127.0.0.1", live.port)) as s:
            s.sendall(request)
            time.sleep(4)
            s.settimeout(10)
            with pytest.raises(ConnectionResetError):
                while s.recv(1 << 20):
                    pass
        # Meanwhile and afterwards the server serves whole files, and holds no extra fds.
        r = httpx.get(f"{live.api}/experts/{expert['id']}/file", timeout=60)
        assert r.status_code == 200 and r.content == data
        deadline = time.monotonic() + 10
        while _fd_count(live.proc.pid) > fds_before and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _fd_count(live.proc.pid) <= fds_before
        log = live.log()
        assert "download aborted after headers" in log
        assert "Traceback" not in log and "without completing response" not in log


@contextmanager
def uvicorn_directly(tmp: Path, data_dir: Path, *args: str) -> Iterator[tuple[str, Path]]:
    """uvicorn itself (not ``coral serve``) on the same data dir, with the given protocol options."""
    from uvicorn.config import LOGGING_CONFIG

    port = free_port()
    env = base_env(CORAL_DATA_DIR=str(data_dir), CORAL_LOG_LEVEL="debug")
    log = tmp / f"uvicorn-{port}.log"
    log_config = tmp / f"logging-{port}.json"
    log_config.write_text(
        json.dumps(
            {
                **LOGGING_CONFIG,
                "loggers": {
                    **LOGGING_CONFIG["loggers"],
                    "registry": {"handlers": ["default"], "level": "DEBUG", "propagate": False},
                },
            }
        )
    )
    cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        "--factory",
        "registry.app:create_app_from_env",
        "--port",
        str(port),
        "--log-level",
        "debug",
        "--log-config",
        str(log_config),
        *args,
    ]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    scheme = "https" if "--ssl-certfile" in args else "http"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{scheme}://127.0.0.1:{port}/healthz", timeout=1, verify=False).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        else:
            raise RuntimeError(log.read_text())
        yield f"{scheme}://127.0.0.1:{port}", log
    finally:
        proc.terminate()
        proc.wait(15)


def test_httptools_protocol_and_tls(tmp_path: Path) -> None:
    with served(tmp_path) as (live, expert, data), ExitStack() as stack:
        path = f"/api/v1/experts/{expert['id']}/file"
        # httptools: the other protocol zerocopy knows.
        url, plain_log = stack.enter_context(uvicorn_directly(tmp_path, live.data_dir, "--http", "httptools"))
        with httpx.Client(timeout=60) as c:
            assert c.get(url + path).content == data
            assert c.get(url + path, headers={"Range": "bytes=7-70"}).content == data[7:71]
            assert c.get(url + path).content == data  # same keep-alive connection
        # TLS: sendfile would put plaintext on the wire, so the body must go through the TLS transport.
        key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
        subprocess.run(
            [
                "openssl",
                "req",
                "-x509",
                "-newkey",
                "rsa:2048",
                "-nodes",
                "-keyout",
                str(key),
                "-out",
                str(cert),
                "-days",
                "1",
                "-subj",
                "/CN=127.0.0.1",
            ],
            check=True,
            capture_output=True,
        )
        tls, tls_log = stack.enter_context(
            uvicorn_directly(tmp_path, live.data_dir, "--ssl-keyfile", str(key), "--ssl-certfile", str(cert))
        )
        ctx = ssl.create_default_context(cafile=str(cert))
        ctx.check_hostname = False
        with httpx.Client(timeout=60, verify=ctx) as c:
            r = c.get(tls + path)
            assert r.status_code == 200 and r.content == data
        assert sendfile_lines(plain_log.read_text()) == 3
        assert sendfile_lines(tls_log.read_text()) == 0
