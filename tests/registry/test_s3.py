"""The S3 backend end to end: a real ``coral serve`` on ``s3://bucket/prefix`` against moto's S3 server.

moto's server mode (``ThreadedMotoServer``) is a real HTTP S3 endpoint on a
loopback port; the registry talks to it through boto3 exactly as it would to
MinIO or AWS. The tests look into the bucket with their own boto3 client to
check what the registry left there.
"""

from __future__ import annotations

import hashlib
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from manager.client import RegistryClient
from tests.registry.conftest import S3_CREDS
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import CORAL, REPO, LiveRegistry, base_env

boto3 = pytest.importorskip("boto3")
pytest.importorskip("moto.server")

BUCKET = "coral-test"


@pytest.fixture(scope="module")
def s3(s3_endpoint: str) -> Any:
    return boto3.client(
        "s3",
        endpoint_url=s3_endpoint,
        region_name="us-east-1",
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
    )


def _registry(tmp: Path, endpoint: str, prefix: str, **extra: str) -> LiveRegistry:
    env = {"CORAL_STORAGE_URL": f"s3://{BUCKET}/{prefix}", "AWS_ENDPOINT_URL": endpoint, **S3_CREDS, **extra}
    return LiveRegistry(tmp, env=env)


@pytest.fixture(scope="module")
def proxied(tmp_path_factory: pytest.TempPathFactory, s3_endpoint: str) -> Iterator[dict[str, Any]]:
    """A registry proxying downloads from the bucket (prefix ``proxied``), with tokens and a backbone."""
    with _registry(tmp_path_factory.mktemp("s3-proxied"), s3_endpoint, "proxied") as live:
        yield _prepare(live)


@pytest.fixture(scope="module")
def presigned(tmp_path_factory: pytest.TempPathFactory, s3_endpoint: str) -> Iterator[dict[str, Any]]:
    """A registry redirecting downloads to presigned URLs (prefix ``presigned``)."""
    with _registry(
        tmp_path_factory.mktemp("s3-presigned"), s3_endpoint, "presigned", CORAL_PRESIGN_DOWNLOADS="1"
    ) as live:
        yield _prepare(live)


def _prepare(live: LiveRegistry) -> dict[str, Any]:
    admin = live.headers(live.token("admin"))
    backbone = fake_backbone_hash(f"s3-{live.port}")
    r = httpx.post(f"{live.api}/backbones", json={"hash": backbone, "name": "s3-bb"}, headers=admin, timeout=30)
    assert r.status_code == 201, r.text
    return {"live": live, "admin": admin, "backbone": backbone}


def _upload(ctx: dict[str, Any], path: Path, instruction: str) -> httpx.Response:
    meta = f'{{"task_instruction": "{instruction}", "backbone_hash": "{ctx["backbone"]}", "alpha": 8}}'
    with open(path, "rb") as fh:
        return httpx.post(
            f"{ctx['live'].api}/experts",
            files={"file": ("x.safetensors", fh, "application/octet-stream")},
            data={"metadata": meta},
            headers=ctx["admin"],
            timeout=60,
        )


def _keys(s3: Any, prefix: str) -> list[str]:
    out: list[str] = []
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix + "/"):
        out += [o["Key"] for o in page.get("Contents", [])]
    return sorted(out)


def _multiparts(s3: Any, prefix: str) -> list[dict[str, Any]]:
    return list(s3.list_multipart_uploads(Bucket=BUCKET, Prefix=prefix + "/").get("Uploads", []))


def _spool(live: LiveRegistry) -> list[str]:
    incoming = live.data_dir / "s3-spool" / ".incoming"
    return sorted(p.name for p in incoming.iterdir()) if incoming.exists() else []


def _key(prefix: str, sha: str) -> str:
    return f"{prefix}/{sha[:2]}/{sha[2:4]}/{sha}"


def test_upload_lands_under_content_address_and_dedupes(proxied: dict[str, Any], s3: Any, tmp_path: Path) -> None:
    # 7 MiB of extra tensor: more than one 5 MiB part would be, so the multipart path is really exercised.
    path = make_expert_file(
        tmp_path / "e.safetensors",
        instruction="s3 dedupe task",
        backbone_hash=proxied["backbone"],
        header_metadata=False,
        extra_bytes=7 << 20,
        modules_to_save=("encoder.head",),
        seed=1,
    )
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    first = _upload(proxied, path, "put the mug in the s3 basket")
    assert first.status_code == 201, first.text
    assert first.json()["sha256"] == sha
    assert _key("proxied", sha) in _keys(s3, "proxied")
    head = s3.head_object(Bucket=BUCKET, Key=_key("proxied", sha))
    assert head["ContentLength"] == path.stat().st_size
    again = _upload(proxied, path, "put the mug in the s3 basket")
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    other = _upload(proxied, path, "another task sharing the s3 bytes")
    assert other.status_code == 201 and other.json()["id"] != first.json()["id"]
    assert [k for k in _keys(s3, "proxied") if k.endswith(sha)] == [_key("proxied", sha)]
    assert _spool(proxied["live"]) == [] and _multiparts(s3, "proxied") == []
    assert not (proxied["live"].data_dir / "blobs").exists() or not any(
        p.is_file() and len(p.name) == 64 for p in (proxied["live"].data_dir / "blobs").rglob("*")
    )


def test_bad_upload_leaves_nothing(proxied: dict[str, Any], s3: Any, tmp_path: Path) -> None:
    before = _keys(s3, "proxied")
    good = make_expert_file(
        tmp_path / "g.safetensors",
        instruction="s3 bad",
        backbone_hash=proxied["backbone"],
        header_metadata=False,
        seed=5,
    )
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(good.read_bytes()[:-16])  # truncated: offsets past the end
    r = _upload(proxied, bad, "a refused s3 upload")
    assert r.status_code == 422, r.text
    assert r.json()["error"] in {"truncated_file", "invalid_tensor", "header_length_exceeds_file"}
    assert _keys(s3, "proxied") == before
    assert _multiparts(s3, "proxied") == []
    assert _spool(proxied["live"]) == []
    listed = httpx.get(f"{proxied['live'].api}/experts", params={"instruction": "a refused s3 upload"}, timeout=30)
    assert listed.json()["count"] == 0


def test_proxied_download_range_etag_304(proxied: dict[str, Any], tmp_path: Path) -> None:
    path = make_expert_file(
        tmp_path / "d.safetensors",
        instruction="s3 dl",
        backbone_hash=proxied["backbone"],
        header_metadata=False,
        seed=7,
        extra_bytes=300_000,
        modules_to_save=("encoder.head",),
    )
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    rec = _upload(proxied, path, "download me from s3").json()
    url = f"{proxied['live'].api}/experts/{rec['id']}/file"
    full = httpx.get(url, timeout=30)
    assert full.status_code == 200 and full.content == data
    assert full.headers["etag"] == f'"{sha}"' and full.headers["content-length"] == str(len(data))
    part = httpx.get(url, headers={"Range": "bytes=100-4099"}, timeout=30)
    assert part.status_code == 206 and part.content == data[100:4100]
    assert part.headers["content-range"] == f"bytes 100-4099/{len(data)}"
    tail = httpx.get(url, headers={"Range": "bytes=-10"}, timeout=30)
    assert tail.status_code == 206 and tail.content == data[-10:]
    assert httpx.get(url, headers={"If-None-Match": f'"{sha}"'}, timeout=30).status_code == 304
    assert httpx.get(url, headers={"Range": f"bytes={len(data)}-"}, timeout=30).status_code == 416
    stale = httpx.get(url, headers={"Range": "bytes=0-9", "If-Range": '"' + "0" * 64 + '"'}, timeout=30)
    assert stale.status_code == 200 and stale.content == data


def test_presigned_redirect_followed_and_verified(presigned: dict[str, Any], s3_endpoint: str, tmp_path: Path) -> None:
    path = make_expert_file(
        tmp_path / "p.safetensors",
        instruction="s3 presign",
        backbone_hash=presigned["backbone"],
        header_metadata=False,
        seed=11,
        extra_bytes=200_000,
        modules_to_save=("encoder.head",),
    )
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    rec = _upload(presigned, path, "fetch me through a presigned url")
    assert rec.status_code == 201, rec.text
    url = f"{presigned['live'].api}/experts/{rec.json()['id']}/file"
    r = httpx.get(url, timeout=30)
    assert r.status_code == 307
    assert r.headers["location"].startswith(s3_endpoint) and "X-Amz-Signature" in r.headers["location"]
    assert r.headers["etag"] == f'"{sha}"'
    assert httpx.get(url, headers={"If-None-Match": f'"{sha}"'}, timeout=30).status_code == 304
    followed = httpx.get(url, follow_redirects=True, headers={"Range": "bytes=0-99"}, timeout=30)
    assert followed.status_code == 206 and followed.content == data[:100]
    with RegistryClient(presigned["live"].url, retries=1) as client:
        got = client.download(rec.json(), tmp_path / "dl", progress=False)
    assert Path(got.path).read_bytes() == data
    cache = tmp_path / "cache"
    res = subprocess.run(
        [
            *CORAL[:1],
            "-m",
            "manager.cli",
            "expert",
            sha,
            "--registry",
            presigned["live"].url,
            "--cache-dir",
            str(cache),
            "-q",
        ],
        env=base_env(),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    cached = [p for p in cache.rglob("*") if p.is_file() and p.read_bytes() == data]
    assert cached, f"coral-pull did not cache the expert: {res.stdout}"


def test_gc_removes_orphans_and_stale_multipart(proxied: dict[str, Any], s3: Any, tmp_path: Path) -> None:
    live = proxied["live"]
    path = make_expert_file(
        tmp_path / "k.safetensors",
        instruction="s3 gc",
        backbone_hash=proxied["backbone"],
        header_metadata=False,
        seed=13,
    )
    kept_sha = _upload(proxied, path, "an s3 expert gc keeps").json()["sha256"]
    orphan = hashlib.sha256(b"orphan bytes").hexdigest()
    s3.put_object(Bucket=BUCKET, Key=_key("proxied", orphan), Body=b"orphan bytes")
    stale = s3.create_multipart_upload(Bucket=BUCKET, Key=_key("proxied", "f" * 64))["UploadId"]
    s3.put_object(Bucket=BUCKET, Key="proxied/not-a-blob.txt", Body=b"left alone")
    time.sleep(1.1)  # S3 times have one-second resolution

    young = live.cli("gc").stdout  # the default hour of grace keeps everything
    assert _key("proxied", orphan) in _keys(s3, "proxied"), young
    dry = live.cli("gc", "--dry-run", "--grace-seconds", "0").stdout
    assert "1 orphan blobs" in dry and _key("proxied", orphan) in _keys(s3, "proxied")
    out = live.cli("gc", "--grace-seconds", "0").stdout
    assert "1 orphan blobs" in out, out
    keys = _keys(s3, "proxied")
    assert _key("proxied", orphan) not in keys
    assert _key("proxied", kept_sha) in keys and "proxied/not-a-blob.txt" in keys
    assert all(u["UploadId"] != stale for u in _multiparts(s3, "proxied"))
    assert httpx.get(f"{live.api}/experts", params={"sha256": kept_sha}, timeout=30).json()["count"] == 1
