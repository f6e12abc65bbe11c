"""Security checks against a real server: token storage and revocation, size bounds, paths, CORS.

* tokens are stored only as their sha256 (the secret is nowhere in the SQLite
  files, WAL included, nor in the server log), scoped, and a revocation takes
  effect on the very next request;
* the token check uses ``hmac.compare_digest`` (code inspection);
* request bodies, multipart parts, uploads and request heads are bounded (413, 431);
* no name, tag, id or hash from a request reaches the filesystem: traversal,
  absolute paths, NUL bytes and URL-encoded traversal are refused or not found,
  and nothing outside the data dir is read or written;
* CORS is off by default (and on only for the configured origins).
"""

from __future__ import annotations

import ast
import inspect
import json
import socket
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from registry import auth
from tests.reliability.conftest import Seeded, expert_files, register_backbone
from tests.support.server import LiveRegistry, read_until_closed

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sec(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Seeded]:
    live = LiveRegistry(tmp_path_factory.mktemp("sec") / "data", env={"CORAL_MAX_UPLOAD_BYTES": "2MB"})
    live.start()
    try:
        admin = live.headers(live.token("admin", name="admin"))
        writer = live.headers(live.token("write", name="writer"))
        yield Seeded(live, admin, writer, register_backbone(live, admin))
    finally:
        live.stop()


def test_tokens_are_stored_only_as_hashes(sec: Seeded) -> None:
    secret = sec.live.token("read", name="hash-check")
    assert secret.startswith("coral_") and len(secret) > 40
    files = [p for p in sec.live.data_dir.iterdir() if p.name.startswith("coral.db")]
    assert any(p.name == "coral.db" for p in files)
    for path in [*files, sec.live.log_path]:
        raw = path.read_bytes()
        assert secret.encode() not in raw and secret[6:].encode() not in raw, f"the token secret is in {path.name}"
    with sqlite3.connect(sec.live.data_dir / "coral.db") as db:
        stored = db.execute("SELECT token_hash FROM api_tokens WHERE name = 'hash-check'").fetchone()[0]
    assert stored == auth.hash_token(secret)
    # And the API never shows it again.
    listed = httpx.get(f"{sec.live.api}/tokens", headers=sec.admin, timeout=30).text
    assert secret not in listed and stored not in listed


def test_revocation_is_effective_immediately_and_scopes_hold(sec: Seeded) -> None:
    token = sec.live.token("write", name="short-lived")
    h = sec.live.headers(token)
    assert httpx.get(f"{sec.live.api}/stats", headers=h, timeout=30).status_code == 200
    reader = sec.live.headers(sec.live.token("read", name="only-reads"))
    r = httpx.post(f"{sec.live.api}/backbones", json={"hash": "a" * 64, "name": "x"}, headers=reader, timeout=30)
    assert r.status_code == 403 and r.json()["error"] == "forbidden"
    r = httpx.post(f"{sec.live.api}/tokens", json={"name": "escalate", "scope": "admin"}, headers=h, timeout=30)
    assert r.status_code == 403  # a write token cannot mint an admin one
    # Revoked over the API by an admin, on the running server: the next request is refused.
    assert httpx.delete(f"{sec.live.api}/tokens/short-lived", headers=sec.admin, timeout=30).status_code == 200
    r = httpx.get(f"{sec.live.api}/stats", headers=h, timeout=30)
    assert r.status_code == 401 and "revoked" in r.json()["detail"]
    # Revoked with the CLI (straight into the database), same: no cache in the server keeps it alive.
    other = sec.live.headers(sec.live.token("write", name="cli-revoked"))
    assert httpx.get(f"{sec.live.api}/stats", headers=other, timeout=30).status_code == 200
    sec.live.cli("token", "revoke", "cli-revoked")
    assert httpx.get(f"{sec.live.api}/stats", headers=other, timeout=30).status_code == 401
    # A made-up token of the right shape, and a truncated real one, are 401 even on open reads.
    for bad in ("coral_" + "A" * 43, token[:-1]):
        assert (
            httpx.get(f"{sec.live.api}/experts", headers={"Authorization": f"Bearer {bad}"}, timeout=30).status_code
            == 401
        )


def test_token_comparison_is_constant_time() -> None:
    tree = ast.parse(inspect.getsource(auth.authenticate))
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)]
    assert any(c.func.attr == "compare_digest" and getattr(c.func.value, "id", "") == "hmac" for c in calls)
    # No plain Python comparison of secrets or digests anywhere in the auth module (SQL lookups by hash are fine).
    module = ast.parse(inspect.getsource(auth))
    for node in ast.walk(module):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.Eq | ast.NotEq) for op in node.ops):
            names = {getattr(n, "id", getattr(n, "attr", "")) for n in ast.walk(node)}
            assert not names & {"token", "digest", "secret"} or "ApiToken" in names, ast.unparse(node)


def _raw_request(port: int, head: bytes, piece: int = 0) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        try:
            if piece:
                for i in range(0, len(head), piece):
                    s.sendall(head[i : i + piece])
                    time.sleep(0.002)
            else:
                s.sendall(head)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed before the whole head was sent
        return read_until_closed(s)


def test_body_part_upload_and_header_sizes_are_bounded(sec: Seeded, tmp_path: Path) -> None:
    api = sec.live.api
    big_json = {"hash": "b" * 64, "name": "x" * (2 << 20)}
    r = httpx.post(f"{api}/backbones", json=big_json, headers=sec.writer, timeout=60)
    assert r.status_code == 413 and r.json()["error"] == "payload_too_large"

    def chunked() -> Iterator[bytes]:  # no Content-Length: the bound must hold on the stream itself
        for _ in range(40):
            yield b" " * 65536

    r = httpx.post(
        f"{api}/backbones", content=chunked(), headers={**sec.writer, "Content-Type": "application/json"}, timeout=60
    )
    assert r.status_code == 413, r.text
    # The multipart metadata part (64 KiB) and the file part (CORAL_MAX_UPLOAD_BYTES=2MB here).
    ((path, instruction),) = expert_files(tmp_path, 1, backbone=sec.backbone)
    meta = {"task_instruction": instruction, "backbone_hash": sec.backbone, "alpha": 8.0, "name": "n" * 100_000}
    with open(path, "rb") as fh:
        r = httpx.post(
            f"{api}/experts",
            headers=sec.writer,
            data={"metadata": json.dumps(meta)},
            files={"file": ("a", fh)},
            timeout=60,
        )
    assert r.status_code == 413, r.text
    ((big, big_instruction),) = expert_files(tmp_path / "big", 1, backbone=sec.backbone, extra_bytes=3_000_000)
    meta = {"task_instruction": big_instruction, "backbone_hash": sec.backbone, "alpha": 8.0}
    with open(big, "rb") as fh:
        r = httpx.post(
            f"{api}/experts",
            headers=sec.writer,
            data={"metadata": json.dumps(meta)},
            files={"file": ("a", fh)},
            timeout=60,
        )
    assert r.status_code == 413 and r.json()["error"] == "file_too_large", r.text
    assert not list((sec.live.data_dir / "blobs" / ".incoming").glob("*.part"))  # nothing half-written stays
    # The request head: 100 KB of headers (the bound is 64 KiB) is refused before the app; 8 KB is fine.
    port = sec.live.port
    huge = (
        b"GET /healthz HTTP/1.1\r\nHost: x\r\n"
        + b"".join(b"X-Pad-%d: %s\r\n" % (i, b"p" * 1000) for i in range(100))
        + b"\r\n"
    )
    # Sent in pieces, as a slow client does: h11 refuses once its buffer of an unfinished head passes the bound.
    status_line = _raw_request(port, huge, piece=4096).split(b"\r\n", 1)[0]
    assert status_line.split()[1] in (b"431", b"400"), status_line
    # The same 100 KB head in ONE write: h11 parses a complete head past its bound, so the app's own
    # check (HeaderLimitMiddleware) must answer 431.
    status_line = _raw_request(port, huge).split(b"\r\n", 1)[0]
    assert status_line.split()[1] == b"431", status_line
    # 2 MB at once is refused too.
    many = (
        b"GET /healthz HTTP/1.1\r\nHost: x\r\n"
        + b"".join(b"X-Pad-%d: %s\r\n" % (i, b"p" * 1000) for i in range(2000))
        + b"\r\n"
    )
    status_line = _raw_request(port, many).split(b"\r\n", 1)[0]
    assert status_line.split()[1] in (b"431", b"400"), status_line
    fine = b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\nX-Pad: " + b"p" * 8000 + b"\r\n\r\n"
    assert _raw_request(port, fine).startswith(b"HTTP/1.1 200")
    assert httpx.get(f"{sec.live.url}/healthz", timeout=30).status_code == 200  # still serving


TRAVERSAL_PATHS = [
    "/experts/..%2F..%2F..%2Fetc%2Fpasswd/file",
    "/experts/%2e%2e%2f%2e%2e%2fetc%2fpasswd/file",
    "/experts/%2Fetc%2Fpasswd/file",
    "/experts/1%00/file",
    "/experts/1%2F..%2F..%2Fcoral.db/file",
    "/experts/..%252F..%252Fcoral.db/file",
    "/backbones/..%2F..%2Fcoral.db",
    "/backbones/%2Fetc%2Fpasswd",
    "/backbones/" + "a" * 63 + "%00",
    "/experts/-1/file",
    "/experts/99999999999999999999999/file",
]


def test_no_user_input_reaches_the_filesystem(sec: Seeded, tmp_path: Path) -> None:
    live, api = sec.live, sec.live.api
    before = sorted(str(p.relative_to(live.data_dir)) for p in live.data_dir.rglob("*") if "server-" not in p.name)
    for path in TRAVERSAL_PATHS:
        for method in ("GET", "HEAD"):
            r = httpx.request(method, api + path, timeout=30)
            assert r.status_code in ((404, 422, 405) if method == "HEAD" else (404, 422)), (method, path, r.status_code)
            assert b"root:" not in r.content and b"SQLite format" not in r.content
    # Names and tags that look like paths are refused at upload; nothing is stored for them.
    ((file, instruction),) = expert_files(tmp_path, 1, backbone=sec.backbone)
    bad_meta = [
        {"name": "../../etc/passwd"},
        {"name": "/etc/passwd"},
        {"name": "a\x00b"},
        {"name": ".hidden"},
        {"name": "..%2F..%2Fx"},
        {"tags": ["../x"]},
        {"tags": ["a\x00"]},
        {"tags": ["/abs"]},
    ]
    for extra in bad_meta:
        meta = {"task_instruction": instruction, "backbone_hash": sec.backbone, "alpha": 8.0, **extra}
        with open(file, "rb") as fh:
            r = httpx.post(
                f"{api}/experts",
                headers=sec.writer,
                data={"metadata": json.dumps(meta)},
                files={"file": ("../../../../tmp/evil.safetensors", fh)},
                timeout=60,
            )
        assert r.status_code == 422 and r.json()["field"] in ("name", "tags"), (extra, r.text)
    # The client's file name is ignored: a fine upload with a hostile file name lands under its sha256 only.
    meta = {"task_instruction": instruction, "backbone_hash": sec.backbone, "alpha": 8.0}
    with open(file, "rb") as fh:
        r = httpx.post(
            f"{api}/experts",
            headers=sec.writer,
            data={"metadata": json.dumps(meta)},
            files={"file": ("/../../../../tmp/evil-coral-upload", fh)},
            timeout=60,
        )
    assert r.status_code == 201, r.text
    assert not Path("/tmp/evil-coral-upload").exists()
    sha = r.json()["sha256"]
    after = sorted(str(p.relative_to(live.data_dir)) for p in live.data_dir.rglob("*") if "server-" not in p.name)
    new = set(after) - set(before)
    assert new <= {
        "blobs/.lock",
        f"blobs/{sha[:2]}",
        f"blobs/{sha[:2]}/{sha[2:4]}",
        f"blobs/{sha[:2]}/{sha[2:4]}/{sha}",
    }, new
    # Token names and backbone hashes from URLs: refused or unknown, never a path.
    for name in ("..%2F..%2Fcoral.db", "%2Fetc%2Fpasswd", "a%00b"):
        assert httpx.delete(f"{api}/tokens/{name}", headers=sec.admin, timeout=30).status_code in (404, 422)
    r = httpx.post(f"{api}/backbones", json={"hash": "../../" + "a" * 58, "name": "x"}, headers=sec.writer, timeout=30)
    assert r.status_code == 422


def test_cors_is_off_by_default_and_on_only_for_configured_origins(sec: Seeded, tmp_path: Path) -> None:
    origin = {"Origin": "https://evil.example"}
    preflight = {**origin, "Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization"}
    r = httpx.options(f"{sec.live.api}/experts", headers=preflight, timeout=30)
    assert "access-control-allow-origin" not in r.headers and r.status_code in (404, 405)
    r = httpx.get(f"{sec.live.api}/experts", headers=origin, timeout=30)
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    with LiveRegistry(tmp_path / "cors", env={"CORAL_CORS_ORIGINS": "https://dash.example"}) as live:
        ok = httpx.get(f"{live.api}/experts", headers={"Origin": "https://dash.example"}, timeout=30)
        assert ok.headers.get("access-control-allow-origin") == "https://dash.example"
        other = httpx.get(f"{live.api}/experts", headers=origin, timeout=30)
        assert "access-control-allow-origin" not in other.headers
