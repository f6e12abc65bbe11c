"""RegistryClient against a real registry on loopback (and small real HTTP servers for faults)."""

from __future__ import annotations

import hashlib
import http.server
import json
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from manager.client import RegistryClient
from manager.errors import (
    AuthenticationError,
    ConflictError,
    InsufficientDiskSpaceError,
    IntegrityError,
    NotFoundError,
    PermissionDeniedError,
    RegistryError,
    RegistryUnavailableError,
)
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry, free_port


@pytest.fixture(scope="module")
def backbone(live_registry: LiveRegistry, admin_headers: dict[str, str]) -> str:
    h = fake_backbone_hash(f"client-tests-{uuid.uuid4().hex}")
    r = httpx.post(
        f"{live_registry.api}/backbones", json={"hash": h, "name": "client-tests"}, headers=admin_headers, timeout=30
    )
    assert r.status_code == 201, r.text
    return h


@pytest.fixture(scope="module")
def client(live_registry: LiveRegistry, write_token: str) -> Iterator[RegistryClient]:
    with RegistryClient(live_registry.url, write_token, retries=2, backoff=0.05) as c:
        yield c


@pytest.fixture(scope="module")
def big_expert(tmp_path_factory: pytest.TempPathFactory, client: RegistryClient, backbone: str) -> tuple[dict, bytes]:
    """A ~3 MB expert on the registry and its bytes."""
    path = make_expert_file(
        tmp_path_factory.mktemp("big") / "big.safetensors",
        instruction="put the bowl on the plate",
        backbone_hash=backbone,
        extra_bytes=3_000_000,
        seed=7,
    )
    rec = client.push_expert(
        path, task_instruction="put the bowl on the plate", backbone_hash=backbone, alpha=8.0, tags=("t1",)
    )
    return rec, path.read_bytes()


def test_push_list_get_find_and_pages(client: RegistryClient, backbone: str, tmp_path: Path) -> None:
    made = []
    for i in range(3):
        f = make_expert_file(
            tmp_path / f"e{i}.safetensors", instruction=f"stack block {i} on the tower", backbone_hash=backbone, seed=i
        )
        made.append(
            client.push_expert(
                f,
                task_instruction=f"stack block {i} on the tower",
                backbone_hash=backbone,
                alpha=8.0,
                name=f"stack-{i}",
            )
        )
    again = client.push_expert(
        tmp_path / "e0.safetensors",
        task_instruction="stack block 0 on the tower",
        backbone_hash=backbone,
        alpha=8.0,
        name="stack-0",
    )
    assert again["id"] == made[0]["id"]  # same bytes, same task: the existing record (a retry is harmless)
    listed = list(client.list_experts(backbone_hash=backbone, q="stack block", limit=1))  # three pages of one
    assert sorted(e["id"] for e in listed) == sorted(e["id"] for e in made)
    assert client.get_expert(made[1]["id"])["name"] == "stack-1"
    found = client.find(instruction="Stack block 2 on the tower!", backbone_hash=backbone)
    assert [e["id"] for e in found] == [made[2]["id"]]
    assert client.get_backbone(backbone)["hash"] == backbone
    assert backbone in {b["hash"] for b in client.list_backbones()}
    assert client.stats()["expert_count"] >= 3
    assert client.find_by_sha256(made[0]["sha256"])[0]["id"] == made[0]["id"]


def test_evaluations_are_idempotent_by_job_id(client: RegistryClient, big_expert: tuple[dict, bytes]) -> None:
    rec, _ = big_expert
    body = {
        "suite": "libero_goal",
        "task": "put the bowl on the plate",
        "episodes": 20,
        "successes": 15,
        "job_id": f"job-{uuid.uuid4()}",
    }
    first = client.post_evaluation(rec["id"], body)
    second = client.post_evaluation(rec["id"], body)
    assert first["id"] == second["id"] and first["success_rate"] == 0.75
    assert len([e for e in client.list_evaluations(rec["id"]) if e["job_id"] == body["job_id"]]) == 1
    with pytest.raises(ConflictError, match="job_id"):
        client.post_evaluation(rec["id"], {**body, "successes": 3})
    auto = client.post_evaluation(rec["id"], {k: v for k, v in body.items() if k != "job_id"})
    assert auto["job_id"].startswith("coral-")
    assert client.get_expert(rec["id"])["success_rate"] == auto["success_rate"]


def test_errors_map_to_classes_with_a_fix(
    live_registry: LiveRegistry, client: RegistryClient, read_token: str, big_expert: tuple[dict, bytes], backbone: str
) -> None:
    with pytest.raises(NotFoundError) as nf:
        client.get_expert(2_000_000_000)
    assert nf.value.status_code == 404 and "experts/2000000000" in str(nf.value) and "How to fix" in str(nf.value)
    with RegistryClient(live_registry.url, "coral_not-a-real-token", retries=3) as bad:
        t0 = time.perf_counter()
        with pytest.raises(AuthenticationError) as auth:
            bad.post_evaluation(big_expert[0]["id"], {"suite": "s", "task": "t", "episodes": 1, "successes": 1})
        assert bad.requests_sent == 1 and time.perf_counter() - t0 < 5  # never retried
        assert auth.value.status_code == 401 and "token" in str(auth.value).lower()
    with RegistryClient(live_registry.url, read_token) as reader, pytest.raises(PermissionDeniedError) as denied:
        reader.post_evaluation(big_expert[0]["id"], {"suite": "s", "task": "t", "episodes": 1, "successes": 1})
    assert denied.value.status_code == 403
    with pytest.raises(RegistryError):
        RegistryClient("ftp://nowhere")


def test_unreachable_registry(tmp_path: Path) -> None:
    with RegistryClient(f"http://127.0.0.1:{free_port()}", retries=2, backoff=0.01) as c:
        with pytest.raises(RegistryUnavailableError, match="after 3 attempt") as info:
            c.stats()
        assert isinstance(info.value, ConnectionError) and c.requests_sent == 3
        assert "CORAL_OFFLINE" in str(info.value)


class _FaultyHandler(http.server.BaseHTTPRequestHandler):
    """A real HTTP server: 503 twice then 200 on /api/v1/stats; 404 JSON elsewhere; redirects for /redirect/..."""

    counts: dict[str, int] = {}
    target = ""

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        self.counts[self.path] = self.counts.get(self.path, 0) + 1
        if self.path.startswith("/api/v1/stats"):
            if self.counts[self.path] <= 2:
                self._send(503, {"error": "unavailable", "detail": "warming up", "field": None})
            else:
                self._send(200, {"expert_count": 0})
        elif self.path.startswith("/api/v1/experts/") and self.path.endswith("/file"):
            self.send_response(302)  # a presigned-URL style redirect to the real registry
            self.send_header("Location", self.target + self.path)
            self.send_header("Content-Length", "0")
            self.end_headers()
        else:
            self._send(404, {"error": "not_found", "detail": "nothing here", "field": "id"})

    def _send(self, code: int, body: dict) -> None:
        raw = json.dumps(body).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(raw)))
        self.end_headers()
        self.wfile.write(raw)


@pytest.fixture
def faulty(live_registry: LiveRegistry) -> Iterator[str]:
    _FaultyHandler.counts = {}
    _FaultyHandler.target = live_registry.url
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _FaultyHandler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def test_retries_5xx_but_never_4xx(faulty: str) -> None:
    with RegistryClient(faulty, retries=3, backoff=0.01) as c:
        assert c.stats() == {"expert_count": 0}
        assert _FaultyHandler.counts["/api/v1/stats"] == 3
        with pytest.raises(NotFoundError) as info:
            c.get_expert(5)
        assert _FaultyHandler.counts["/api/v1/experts/5"] == 1
        assert info.value.field == "id"


def test_download_follows_a_redirect_and_verifies(faulty: str, big_expert: tuple[dict, bytes], tmp_path: Path) -> None:
    rec, raw = big_expert
    with RegistryClient(faulty, retries=1) as c:
        res = c.download(rec, tmp_path / "out", progress=False)
    assert res.path.read_bytes() == raw and res.downloaded_bytes == len(raw)
    assert _FaultyHandler.counts[f"/api/v1/experts/{rec['id']}/file"] == 1


def test_download_resumes_a_partial_from_an_earlier_run(
    client: RegistryClient, big_expert: tuple[dict, bytes], tmp_path: Path
) -> None:
    rec, raw = big_expert
    partial = tmp_path / "p" / f"{rec['sha256']}.partial"
    partial.parent.mkdir()
    partial.write_bytes(raw[:1_234_567])
    before = client.bytes_downloaded
    res = client.download(rec, tmp_path / "out", partial_path=partial, progress=False)
    assert res.resumed_from == 1_234_567
    assert res.downloaded_bytes == len(raw) - 1_234_567 == client.bytes_downloaded - before
    assert hashlib.sha256(res.path.read_bytes()).hexdigest() == rec["sha256"]
    assert not partial.exists()
    # already there and intact: nothing moves
    again = client.download(rec, tmp_path / "out", partial_path=partial, progress=False)
    assert again.downloaded_bytes == 0


def test_a_bad_partial_is_caught_and_deleted(
    client: RegistryClient, big_expert: tuple[dict, bytes], tmp_path: Path
) -> None:
    rec, raw = big_expert
    partial = tmp_path / f"{rec['sha256']}.partial"
    partial.write_bytes(b"\0" * 1000)  # not the file's first bytes
    with pytest.raises(IntegrityError, match="partial file was deleted"):
        client.download(rec, tmp_path / "out", partial_path=partial, progress=False)
    assert not partial.exists() and not (tmp_path / "out" / rec["sha256"]).exists()
    res = client.download(rec, tmp_path / "out", partial_path=partial, progress=False)  # a clean retry works
    assert res.path.read_bytes() == raw


class _CuttingProxy(http.server.BaseHTTPRequestHandler):
    """Forwards file requests to the registry; the first response is cut off half way."""

    target = ""
    served = 0
    ranges: list[str] = []

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        headers = {k: v for k, v in self.headers.items() if k.lower() in ("range", "if-range", "authorization")}
        type(self).ranges.append(headers.get("Range", ""))
        with httpx.stream("GET", self.target + self.path, headers=headers, timeout=30) as up:
            self.send_response(up.status_code)
            for k, v in up.headers.items():
                if k.lower() not in ("transfer-encoding", "connection"):
                    self.send_header(k, v)
            self.end_headers()
            sent = 0
            limit = int(up.headers.get("content-length", "0")) // 2 if type(self).served == 0 else None
            type(self).served += 1
            for chunk in up.iter_raw(65536):
                if limit is not None and sent + len(chunk) > limit:
                    self.wfile.write(chunk[: limit - sent])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(chunk)
                sent += len(chunk)


def test_download_resumes_within_the_run_after_a_cut(
    live_registry: LiveRegistry, big_expert: tuple[dict, bytes], tmp_path: Path
) -> None:
    rec, raw = big_expert
    _CuttingProxy.target, _CuttingProxy.served, _CuttingProxy.ranges = live_registry.url, 0, []
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _CuttingProxy)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        with RegistryClient(f"http://127.0.0.1:{srv.server_address[1]}", retries=2, backoff=0.01) as c:
            res = c.download(rec, tmp_path / "out", progress=False)
    finally:
        srv.shutdown()
        srv.server_close()
    assert res.path.read_bytes() == raw
    assert res.attempts == 2 and _CuttingProxy.ranges[0] == "" and _CuttingProxy.ranges[1].startswith("bytes=")
    assert res.downloaded_bytes == len(raw)  # half, then the other half: nothing twice


def test_disk_space_is_checked_before_any_byte(
    client: RegistryClient, big_expert: tuple[dict, bytes], tmp_path: Path
) -> None:
    rec, _ = big_expert
    huge = {**rec, "size_bytes": 10**18}
    sent = client.requests_sent
    with pytest.raises(InsufficientDiskSpaceError, match="free"):
        client.download(huge, tmp_path / "out", progress=False)
    assert client.requests_sent == sent
    assert not any((tmp_path / "out").iterdir())  # no partial, no lock, nothing


def test_if_none_match_moves_no_bytes(client: RegistryClient, big_expert: tuple[dict, bytes]) -> None:
    rec, _ = big_expert
    assert client.revalidate(rec) is True
    assert client.revalidate(rec["id"], "0" * 64) is False
    plain = client._http.get(f"/experts/{rec['id']}/file", headers={"If-None-Match": f'"{rec["sha256"]}"'})
    assert plain.status_code == 304 and plain.content == b""
    cond = client.list_experts_conditional(None, backbone_hash=rec["backbone_hash"])
    assert not cond.not_modified and any(e["id"] == rec["id"] for e in cond.data)
