"""``CORAL_ACCEL_REDIRECT_PREFIX`` behind a real nginx with ``deploy/nginx-accel-location.conf``.

The registry answers auth, lookup and 304 and hands the bytes to nginx; what the
robot relies on must survive that hand-off: the sha256 ETag (nginx would put
its own), If-Range resumption against it, ranges, and reads refused without a token.
"""

from __future__ import annotations

import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, LiveRegistry, free_port

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
pytestmark = pytest.mark.skipif(
    NGINX is None, reason="nginx is not installed (scripts/services.sh installs nginx-light)"
)

CONF = """
user root;
worker_processes 1;
daemon off;
pid {tmp}/nginx.pid;
error_log {tmp}/error.log warn;
events {{ worker_connections 256; }}
http {{
    access_log off;
    sendfile on;
    client_body_temp_path {tmp}/body; proxy_temp_path {tmp}/proxy; fastcgi_temp_path {tmp}/fastcgi;
    uwsgi_temp_path {tmp}/uwsgi; scgi_temp_path {tmp}/scgi;
    upstream coral {{ server 127.0.0.1:{upstream}; keepalive 8; }}
    server {{
        listen 127.0.0.1:{port};
        location / {{ proxy_pass http://coral; proxy_http_version 1.1; proxy_set_header Connection ""; }}
        include {location};
    }}
}}
"""


@pytest.fixture(scope="module")
def front(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict, bytes, dict[str, str]]]:  # type: ignore[type-arg]
    tmp = tmp_path_factory.mktemp("accel")
    env = {"CORAL_ACCEL_REDIRECT_PREFIX": "/_coral_blobs/", "CORAL_REQUIRE_READ_TOKEN": "1"}
    with LiveRegistry(tmp / "data", env=env) as live:
        admin = live.headers(live.token("admin"))
        backbone = fake_backbone_hash(f"accel-{uuid.uuid4().hex}")
        assert (
            httpx.post(f"{live.api}/backbones", json={"hash": backbone, "name": "b"}, headers=admin).status_code == 201
        )
        data = make_expert_file(tmp / "e.safetensors", backbone_hash=backbone, extra_bytes=300_000).read_bytes()
        r = httpx.post(f"{live.api}/experts", files={"file": ("e.safetensors", data)}, headers=admin, timeout=60)
        assert r.status_code == 201, r.text
        # The shipped snippet, with only its alias pointed at this registry's blob folder.
        snippet = (REPO / "deploy" / "nginx-accel-location.conf").read_text()
        location = tmp / "accel-location.conf"
        location.write_text(snippet.replace("/var/lib/coral/blobs/", f"{live.data_dir}/blobs/"))
        port = free_port()
        conf = tmp / "nginx.conf"
        conf.write_text(CONF.format(tmp=tmp, upstream=live.port, port=port, location=location))
        proc = subprocess.Popen([str(NGINX), "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
                    break
                except httpx.HTTPError:
                    time.sleep(0.1)
            yield f"http://127.0.0.1:{port}/api/v1", r.json(), data, admin
        finally:
            proc.terminate()
            proc.wait(10)


def test_bytes_and_sha256_etag_survive_the_hand_off(front: tuple[str, dict, bytes, dict[str, str]]) -> None:  # type: ignore[type-arg]
    api, expert, data, auth = front
    r = httpx.get(f"{api}/experts/{expert['id']}/file", headers=auth)
    assert r.status_code == 200 and r.content == data
    assert r.headers["server"].startswith("nginx")
    assert r.headers["etag"] == f'"{expert["sha256"]}"'  # not nginx's "mtime-size"
    assert r.headers["x-coral-sha256"] == expert["sha256"]
    assert r.headers["accept-ranges"] == "bytes"  # once, not "bytes, bytes"


def test_ranges_if_range_and_304(front: tuple[str, dict, bytes, dict[str, str]]) -> None:  # type: ignore[type-arg]
    api, expert, data, auth = front
    url = f"{api}/experts/{expert['id']}/file"
    etag = f'"{expert["sha256"]}"'
    r = httpx.get(url, headers={**auth, "Range": "bytes=10-99"})
    assert r.status_code == 206 and r.content == data[10:100]
    # The robot's resume: Range guarded by If-Range with the sha256 ETag.
    r = httpx.get(url, headers={**auth, "Range": "bytes=1000-", "If-Range": etag})
    assert r.status_code == 206 and r.content == data[1000:]
    r = httpx.get(url, headers={**auth, "Range": "bytes=1000-", "If-Range": '"someone-elses"'})
    assert r.status_code == 200 and r.content == data
    assert httpx.get(url, headers={**auth, "If-None-Match": etag}).status_code == 304


def test_reads_still_need_a_token(front: tuple[str, dict, bytes, dict[str, str]]) -> None:  # type: ignore[type-arg]
    api, expert, _, _ = front
    assert httpx.get(f"{api}/experts/{expert['id']}/file").status_code == 401
    # The internal location itself is not reachable from outside.
    sha = expert["sha256"]
    assert httpx.get(api.replace("/api/v1", f"/_coral_blobs/{sha[:2]}/{sha[2:4]}/{sha}")).status_code == 404
