"""A 1 GB expert upload: the registry's memory must grow by less than 100 MB, on local and S3 storage.

What it does, all on loopback with real processes:

1. writes a valid 1 GB expert file (one LoRA pair plus a big ``modules_to_save``
   tensor of random float32s) to a temp dir, in 16 MiB chunks;
2. measures, in this process, a baseline: reading that file, hashing it with
   sha256 and writing + fsyncing a copy (what the server must at least do);
3. starts ``coral serve`` (SQLite, local blobs), warms it up with a small upload,
   then uploads the 1 GB file with httpx streaming the multipart body from disk,
   while a thread samples the server process's RSS (psutil) every 20 ms;
4. with ``--storage-url s3://bucket/prefix``, does the same again against a
   registry on that S3 URL: moto's S3 server is started on loopback (its own
   process, ``moto_server``; it holds the objects, so its memory is reported
   apart and is not the registry's) and the registry gets ``AWS_ENDPOINT_URL``
   and test credentials. The S3 store spools the body to local disk while
   hashing it, validates it, then sends it as one multipart upload in
   ``--s3-part-mb`` parts (one part in memory at a time), re-hashing on the way;
   the object's multipart ETag (``...-N``) is checked to prove N parts were sent.
   Its baseline: reading, hashing and multipart-uploading the file straight to
   moto from this process, same part size (moto is the slow part on loopback);
5. prints one table (peak RSS growth over the warmed-up baseline, throughput, its
   ratio to the in-process baseline, the server's own phase times from its log)
   and writes ``benchmarks/results/upload_memory.json``: the local run's fields at
   the top level as before, the S3 run under ``"s3"``.

    .venv/bin/python benchmarks/upload_memory.py [--size-mb 1024] [--storage-url s3://coral-bench/uploads]
        [--s3-part-mb 16 [64 ...]] [--keep]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.format import ExpertMetadata, inspect_expert, parse_header  # noqa: E402
from registry.store.s3 import parse_s3_url  # noqa: E402
from tests.support.factories import fake_backbone_hash, make_expert_file  # noqa: E402
from tests.support.server import LiveRegistry  # noqa: E402

CHUNK = 16 << 20
TARGET_GROWTH_MB = 100


def write_big_expert(path: Path, size_bytes: int, backbone: str) -> int:
    """A valid expert whose bulk is one saved-module tensor, written without holding it in memory."""
    rank, width = 16, 1024
    rng = np.random.default_rng(0)
    a = (rng.standard_normal((rank, width)) * 0.01).astype(np.float32)
    b = (rng.standard_normal((width, rank)) * 0.01).astype(np.float32)
    numel = max(1, (size_bytes - a.nbytes - b.nbytes) // 4)
    meta = ExpertMetadata(
        task_instruction="put both the alphabet soup and the tomato sauce in the basket",
        backbone_hash=backbone,
        rank=rank,
        alpha=32.0,
        modules_to_save=("action_head",),
    ).to_header()
    # Laid out in name order, like manager.format.serialize.
    tensors = {
        "action_head.weight": (numel * 4, [numel]),
        "model.layers.0.q_proj.lora_A": (a.nbytes, list(a.shape)),
        "model.layers.0.q_proj.lora_B": (b.nbytes, list(b.shape)),
    }
    header: dict[str, Any] = {"__metadata__": meta}
    offset = 0
    for name in sorted(tensors):
        n, shape = tensors[name]
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [offset, offset + n]}
        offset += n
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<Q", len(raw)) + raw)
        remaining = numel
        while remaining:
            n = min(remaining, CHUNK // 4)
            fh.write((rng.standard_normal(n) * 0.02).astype(np.float32).tobytes())
            remaining -= n
        fh.write(a.tobytes())
        fh.write(b.tobytes())
    # The same structural checks the registry runs (header only; the server scans the data).
    inspect_expert(parse_header(path), require=())
    return path.stat().st_size


def baseline_copy(src: Path, dst: Path) -> float:
    """Seconds to read, sha256 and write+fsync the file here: the floor for any server."""
    t0 = time.perf_counter()
    h = hashlib.sha256()
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        while chunk := fi.read(1 << 20):
            h.update(chunk)
            fo.write(chunk)
        fo.flush()
        os.fsync(fo.fileno())
    elapsed = time.perf_counter() - t0
    dst.unlink()
    return elapsed


class RssSampler(threading.Thread):
    def __init__(self, pid: int, interval: float = 0.02) -> None:
        super().__init__(daemon=True)
        self.proc = psutil.Process(pid)
        self.interval = interval
        self.samples: list[int] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                self.samples.append(self.proc.memory_info().rss)
            except psutil.Error:
                return
            time.sleep(self.interval)

    def stop(self) -> None:
        self._halt.set()
        self.join(5)


_PHASES = re.compile(r"upload by \S+: (\d+) bytes streamed in ([\d.]+)s, validated and stored in ([\d.]+)s")


@contextmanager
def moto_s3() -> Iterator[tuple[str, psutil.Process]]:
    """moto's S3 server on a free loopback port, in its own process (the objects live in its memory)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    exe = Path(sys.executable).with_name("moto_server")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "moto.server"]
    proc = subprocess.Popen(
        [*cmd, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    endpoint = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(endpoint, timeout=1)
                break
            except httpx.HTTPError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("moto_server did not start") from None
                time.sleep(0.2)
        yield endpoint, psutil.Process(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def measure(work: Path, name: str, big: Path, actual: int, backbone: str, env: dict[str, str]) -> dict[str, Any]:
    """One registry, warmed up, then the big upload with the server's RSS sampled; returns the figures."""
    with (
        LiveRegistry(work / f"data-{name}", env=env) as reg,
        httpx.Client(timeout=httpx.Timeout(60, read=1800, write=1800)) as http,
    ):
        admin = reg.headers(reg.token("admin"))
        assert (
            http.post(f"{reg.api}/backbones", json={"hash": backbone, "name": "bench"}, headers=admin).status_code
            == 201
        )
        small = make_expert_file(work / "small.safetensors", backbone_hash=backbone, instruction="warm up the server")
        for _ in range(3):
            with open(small, "rb") as fh:
                r = http.post(f"{reg.api}/experts", files={"file": fh}, headers=admin)
            assert r.status_code in (200, 201), r.text
        assert reg.proc is not None
        server = psutil.Process(reg.proc.pid)
        time.sleep(0.5)
        rss_before = server.memory_info().rss
        sampler = RssSampler(reg.proc.pid)
        sampler.start()
        t0 = time.perf_counter()
        with open(big, "rb") as fh:
            # httpx reads the file part from disk in chunks while sending.
            r = http.post(
                f"{reg.api}/experts", files={"file": ("big.safetensors", fh, "application/octet-stream")}, headers=admin
            )
        elapsed = time.perf_counter() - t0
        sampler.stop()
        assert r.status_code == 201, r.text
        record = r.json()
        assert record["size_bytes"] == actual
        rss_peak = max([*sampler.samples, rss_before])
        rss_after = server.memory_info().rss
        phases = _PHASES.findall(reg.log())
    growth_mb = (rss_peak - rss_before) / 1e6
    out: dict[str, Any] = {
        "file_bytes": actual,
        "server_rss_before_mb": round(rss_before / 1e6, 1),
        "server_rss_peak_mb": round(rss_peak / 1e6, 1),
        "server_rss_after_mb": round(rss_after / 1e6, 1),
        "peak_growth_mb": round(growth_mb, 1),
        "target_growth_mb": TARGET_GROWTH_MB,
        "passes": growth_mb < TARGET_GROWTH_MB,
        "upload_seconds": round(elapsed, 2),
        "upload_mb_per_s": round(actual / 1e6 / elapsed, 1),
        "rss_samples": len(sampler.samples),
        "sha256": record["sha256"],
    }
    big_phase = [p for p in phases if int(p[0]) == actual]
    if big_phase:
        out["server_streamed_seconds"] = float(big_phase[-1][1])
        out["server_validated_and_stored_seconds"] = float(big_phase[-1][2])
    return out


def s3_baseline(endpoint: str, big: Path, part_bytes: int) -> float:
    """Seconds to read, sha256 and multipart-upload the file straight to moto from here (the S3 floor),
    then delete it."""
    import boto3
    from botocore.config import Config

    client = boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name="us-east-1",
        aws_access_key_id="bench",
        aws_secret_access_key="bench",
        config=Config(s3={"addressing_style": "path"}),
    )
    bucket = "coral-bench-baseline"
    client.create_bucket(Bucket=bucket)
    t0 = time.perf_counter()
    upload_id = client.create_multipart_upload(Bucket=bucket, Key="big")["UploadId"]
    parts: list[dict[str, Any]] = []
    h = hashlib.sha256()
    with open(big, "rb", buffering=0) as fh:
        while data := fh.read(part_bytes):
            h.update(data)
            etag = client.upload_part(
                Bucket=bucket, Key="big", UploadId=upload_id, PartNumber=len(parts) + 1, Body=data
            )["ETag"]
            parts.append({"PartNumber": len(parts) + 1, "ETag": etag})
    client.complete_multipart_upload(Bucket=bucket, Key="big", UploadId=upload_id, MultipartUpload={"Parts": parts})
    elapsed = time.perf_counter() - t0
    client.delete_object(Bucket=bucket, Key="big")
    return elapsed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-mb", type=int, default=1024, help="expert size in MiB (default 1024)")
    ap.add_argument(
        "--storage-url", help="also measure a registry on this s3://bucket/prefix (moto's S3 server on loopback)"
    )
    ap.add_argument(
        "--s3-part-mb",
        type=int,
        nargs="+",
        default=[16],
        help="CORAL_S3_PART_BYTES for the S3 run, in MiB (default 16, min 5); several values: one S3 run each",
    )
    ap.add_argument("--keep", action="store_true", help="keep the temp dir")
    ap.add_argument("--out", type=Path, help="where to write the JSON (default benchmarks/results/upload_memory.json)")
    args = ap.parse_args(argv)
    if args.storage_url:
        parse_s3_url(args.storage_url)  # a clear error for anything but s3://bucket[/prefix]
        if min(args.s3_part_mb) < 5:
            ap.error("--s3-part-mb: S3 parts are at least 5 MiB")
    size = args.size_mb << 20
    work = Path(tempfile.mkdtemp(prefix="coral-upload-bench-"))
    backbone = fake_backbone_hash("upload-bench")
    s3_runs: list[dict[str, Any]] = []
    try:
        print(f"writing a {args.size_mb} MiB expert to {work} ...", flush=True)
        big = work / "big.safetensors"
        actual = write_big_expert(big, size, backbone)
        base_s = baseline_copy(big, work / "copy.bin")
        env = {"CORAL_MAX_UPLOAD_BYTES": str(actual + (64 << 20))}
        print("local store ...", flush=True)
        local = measure(work, "local", big, actual, backbone, env)
        if args.storage_url:
            bucket, prefix = parse_s3_url(args.storage_url)
            with moto_s3() as (endpoint, moto_proc):
                for part_mb in args.s3_part_mb:
                    part_bytes = part_mb << 20
                    base_s3_s = s3_baseline(endpoint, big, part_bytes)
                    url = f"s3://{bucket}/{prefix + '/' if prefix else ''}parts-{part_mb}mib"
                    s3_env = {
                        **env,
                        "CORAL_STORAGE_URL": url,
                        "CORAL_S3_PART_BYTES": str(part_bytes),
                        "AWS_ENDPOINT_URL": endpoint,
                        "AWS_ACCESS_KEY_ID": "bench",
                        "AWS_SECRET_ACCESS_KEY": "bench",
                        "AWS_DEFAULT_REGION": "us-east-1",
                    }
                    print(f"S3 store ({url} on moto at {endpoint}, {part_mb} MiB parts) ...", flush=True)
                    run = measure(work, f"s3-{part_mb}", big, actual, backbone, s3_env)
                    run["moto_rss_mb"] = round(moto_proc.memory_info().rss / 1e6, 1)
                    run.update(_check_object(endpoint, url, run["sha256"], actual))
                    run["storage_url"] = url
                    run["part_bytes"] = part_bytes
                    run["baseline_read_hash_multipart_to_moto_mb_per_s"] = round(actual / 1e6 / base_s3_s, 1)
                    run["upload_vs_s3_baseline"] = round(run["upload_mb_per_s"] / (actual / 1e6 / base_s3_s), 3)
                    s3_runs.append(run)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)

    base_mb_s = actual / 1e6 / base_s
    runs = {"local": local, **{f"s3 ({r['part_bytes'] >> 20} MiB parts)": r for r in s3_runs}}
    for run in runs.values():
        run["upload_vs_baseline"] = round(run["upload_mb_per_s"] / base_mb_s, 3)
        run.pop("sha256", None)
    result: dict[str, Any] = {"benchmark": "upload_memory"}
    result.update(local)
    result["baseline_read_hash_write_fsync_mb_per_s"] = round(base_mb_s, 1)
    result["passes"] = all(r["passes"] for r in runs.values())
    if s3_runs:
        result["s3"] = s3_runs[0]
        if len(s3_runs) > 1:
            result["s3_other_part_sizes"] = s3_runs[1:]
    result["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}
    result["when"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    def row(label: str, fmt: Any, only_s3: bool = False) -> tuple[str, ...]:
        return (label, *("-" if only_s3 and r is local else fmt(r) for r in runs.values()))

    rows = [
        ("", *runs.keys()),
        row("file size", lambda r: f"{r['file_bytes'] / 1e6:,.0f} MB"),
        row(
            "server RSS before / peak / after",
            lambda r: (
                f"{r['server_rss_before_mb']:.0f} / {r['server_rss_peak_mb']:.0f} / {r['server_rss_after_mb']:.0f} MB"
            ),
        ),
        row(
            "peak RSS growth (target < 100 MB)",
            lambda r: f"{r['peak_growth_mb']:.1f} MB {'OK' if r['passes'] else 'OVER'}",
        ),
        row("upload time (client)", lambda r: f"{r['upload_seconds']:.2f} s"),
        row("  server: streamed to disk", lambda r: f"{r.get('server_streamed_seconds', float('nan')):.2f} s"),
        row(
            "  server: validated and stored",
            lambda r: f"{r.get('server_validated_and_stored_seconds', float('nan')):.2f} s",
        ),
        row("upload throughput", lambda r: f"{r['upload_mb_per_s']:.1f} MB/s"),
        row("upload / local baseline", lambda r: f"{r['upload_vs_baseline']:.2f}"),
    ]
    if s3_runs:
        rows += [
            row(
                "S3 baseline: read+sha256+multipart to moto",
                lambda r: f"{r['baseline_read_hash_multipart_to_moto_mb_per_s']:.1f} MB/s",
                True,
            ),
            row("upload / S3 baseline", lambda r: f"{r['upload_vs_s3_baseline']:.2f}", True),
            row("parts in the object's ETag", lambda r: str(r["multipart_parts"]), True),
            row("moto_server RSS (not the registry's)", lambda r: f"{r['moto_rss_mb']:.0f} MB", True),
        ]
    print(f"\nlocal baseline: read+sha256+write+fsync here: {base_mb_s:.1f} MB/s\n")
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(f"{c:<{w}}" for c, w in zip(r, widths, strict=True)).rstrip())
    out = args.out or REPO / "benchmarks" / "results" / "upload_memory.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {out}")
    return 0 if result["passes"] else 1


def _check_object(endpoint: str, storage_url: str, sha: str, size: int) -> dict[str, Any]:
    """The object is under its content address, whole, and was sent as a multipart upload (ETag ``md5-N``)."""
    import boto3

    bucket, prefix = parse_s3_url(storage_url)
    key = f"{prefix}/{sha[:2]}/{sha[2:4]}/{sha}" if prefix else f"{sha[:2]}/{sha[2:4]}/{sha}"
    client = boto3.client(
        "s3", endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id="bench", aws_secret_access_key="bench"
    )
    head = client.head_object(Bucket=bucket, Key=key)
    assert int(head["ContentLength"]) == size, head
    etag = str(head["ETag"]).strip('"')
    parts = int(etag.rsplit("-", 1)[1]) if "-" in etag else 1
    return {"object_key": key, "multipart_parts": parts}


if __name__ == "__main__":
    raise SystemExit(main())
