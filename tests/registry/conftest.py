"""Registry-area fixtures: real servers, each on SQLite and on the local PostgreSQL.

``reg`` is session-scoped and parametrized over the two backends (a fresh
PostgreSQL database, dropped afterwards; skipped with the reason when the
server is down): pytest runs every registry test against the SQLite server,
then against the PostgreSQL one. ``strict_reg`` (module scope) runs with
``CORAL_REQUIRE_READ_TOKEN=1``. Tests share a server, so they use unique
instructions and tags, never assume an empty catalog, and compare
before/after snapshots to prove nothing leaked.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry, TempPostgresDatabase, free_port, postgres_available

BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


@dataclass(frozen=True)
class Snapshot:
    blobs: frozenset[str]
    incoming: frozenset[str]
    rows: int


@dataclass
class Reg:
    """A running registry plus tokens, a registered backbone and HTTP helpers."""

    live: LiveRegistry
    backend: str
    workdir: Path
    http: httpx.Client
    admin: dict[str, str] = field(default_factory=dict)
    writer: dict[str, str] = field(default_factory=dict)
    reader: dict[str, str] = field(default_factory=dict)
    backbone: str = ""

    @property
    def api(self) -> str:
        return self.live.api

    @property
    def blob_root(self) -> Path:
        return self.live.data_dir / "blobs"

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return self.http.get(self.api + path, **kw)

    def post(self, path: str, **kw: Any) -> httpx.Response:
        return self.http.post(self.api + path, **kw)

    def expert_file(self, instruction: str | None = None, **kw: Any) -> Path:
        path = self.workdir / f"e-{uuid.uuid4().hex[:12]}.safetensors"
        kw.setdefault("backbone_hash", self.backbone)
        return make_expert_file(path, instruction=instruction or unique_task(), **kw)

    def upload(
        self,
        file: Path | bytes,
        metadata: dict[str, Any] | None = None,
        *,
        headers: dict[str, str] | None = None,
        filename: str = "expert.safetensors",
        metadata_first: bool = False,
    ) -> httpx.Response:
        data = file.read_bytes() if isinstance(file, Path) else file
        parts: list[tuple[str, Any]] = [("file", (filename, data, "application/octet-stream"))]
        if metadata is not None:
            meta_part = ("metadata", (None, json.dumps(metadata), "application/json"))
            parts.insert(0 if metadata_first else 1, meta_part)
        return self.http.post(self.api + "/experts", files=parts, headers=self.writer if headers is None else headers)

    def upload_ok(self, file: Path | bytes, metadata: dict[str, Any] | None = None, **kw: Any) -> dict[str, Any]:
        r = self.upload(file, metadata, **kw)
        assert r.status_code in (200, 201), r.text
        body: dict[str, Any] = r.json()
        return body

    def snapshot(self) -> Snapshot:
        blobs = frozenset(p.name for p in self.blob_root.glob("??/??/*"))
        incoming = frozenset(p.name for p in (self.blob_root / ".incoming").glob("*"))
        rows = self.get("/experts", params={"include_yanked": "true", "limit": 1}).json()["count"]
        return Snapshot(blobs=blobs, incoming=incoming, rows=rows)

    def assert_nothing_left(self, before: Snapshot) -> None:
        after = self.snapshot()
        assert after.blobs == before.blobs, f"blobs left behind: {sorted(after.blobs - before.blobs)}"
        assert after.incoming == before.incoming, f"temp files left behind: {sorted(after.incoming - before.incoming)}"
        assert after.rows == before.rows, "a catalog row was left behind"


def unique_task() -> str:
    return f"put the bowl on the plate {uuid.uuid4().hex[:10]}"


def error_of(response: httpx.Response) -> dict[str, Any]:
    """The JSON error body, checked for the shape every error must have."""
    body = response.json()
    assert set(body) == {"error", "detail", "field"}, body
    assert isinstance(body["error"], str) and isinstance(body["detail"], str) and body["detail"]
    assert "Traceback" not in body["detail"]
    return dict(body)


#: Settings of the shared servers: a small upload limit so the oversize cases stay fast.
SHARED_ENV = {"CORAL_MAX_UPLOAD_BYTES": "1000000"}


@pytest.fixture(scope="session", params=BACKENDS)
def backend_url(request: pytest.FixtureRequest) -> Iterator[tuple[str, str | None]]:
    """("sqlite", None) or ("postgres", URL of a fresh database, dropped afterwards)."""
    if request.param == "sqlite":
        yield "sqlite", None
        return
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
    with TempPostgresDatabase() as url:
        yield "postgres", url


@contextmanager
def running_registry(backend: str, url: str | None, root: Path, env: dict[str, str]) -> Iterator[Reg]:
    """A server on its own data dir with an admin, a write and a read token and one registered backbone."""
    with ExitStack() as stack:
        live = stack.enter_context(LiveRegistry(root / "data", database_url=url, env=env))
        http = stack.enter_context(httpx.Client(timeout=60))
        r = Reg(live=live, backend=backend, workdir=root, http=http)
        r.admin = live.headers(live.token("admin"))
        # The other tokens through the API (one CLI process per server is enough).
        for scope in ("write", "read"):
            res = r.post("/tokens", json={"name": f"{scope}-{uuid.uuid4().hex[:8]}", "scope": scope}, headers=r.admin)
            assert res.status_code == 201, res.text
            setattr(r, "writer" if scope == "write" else "reader", live.headers(res.json()["token"]))
        r.backbone = fake_backbone_hash(f"module-backbone-{uuid.uuid4().hex}")
        res = r.post(
            "/backbones", json={"hash": r.backbone, "name": "tiny-vla", "size_bytes": 3_000_000}, headers=r.admin
        )
        assert res.status_code == 201, res.text
        yield r


@pytest.fixture(scope="session")
def reg(backend_url: tuple[str, str | None], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Reg]:
    """The registry area's shared server per backend (session scope: started once per backend)."""
    backend, url = backend_url
    with running_registry(backend, url, tmp_path_factory.mktemp(f"reg-{backend}"), SHARED_ENV) as r:
        yield r


@pytest.fixture(scope="module")
def strict_reg(backend_url: tuple[str, str | None], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Reg]:
    """A server per backend with ``CORAL_REQUIRE_READ_TOKEN=1`` (reads need a token)."""
    backend, url = backend_url
    with ExitStack() as stack:
        if url is not None:
            url = stack.enter_context(TempPostgresDatabase())  # its own database beside the shared server's
        env = {**SHARED_ENV, "CORAL_REQUIRE_READ_TOKEN": "1"}
        yield stack.enter_context(running_registry(backend, url, tmp_path_factory.mktemp(f"strict-{backend}"), env))


#: Credentials moto accepts; servers pointed at the moto endpoint get them as AWS_* variables.
S3_CREDS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    """moto's S3 server (a real HTTP endpoint) on a loopback port, one per test module."""
    moto_server = pytest.importorskip("moto.server")
    pytest.importorskip("boto3")
    port = free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()
