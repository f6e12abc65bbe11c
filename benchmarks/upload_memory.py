"""A 1 GB expert upload: the registry's memory must grow by less than 100 MB (issue 2).

What it does, all on loopback with real processes:

1. writes a valid 1 GB expert file (one LoRA pair plus a big ``modules_to_save``
   tensor of random float32s) to a temp dir, in 16 MiB chunks;
2. measures, in this process, a baseline: reading that file, hashing it with
   sha256 and writing + fsyncing a copy (what the server must at least do);
3. starts ``coral serve`` (SQLite, local blobs), warms it up with a small upload,
   then uploads the 1 GB file with httpx streaming the multipart body from disk,
   while a thread samples the server process's RSS (psutil) every 20 ms;
4. prints peak RSS growth over the warmed-up baseline, upload throughput, and
   its ratio to the in-process baseline; writes ``benchmarks/results/upload_memory.json``.

    .venv/bin/python benchmarks/upload_memory.py [--size-mb 1024] [--keep]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.format import ExpertMetadata, inspect_expert, parse_header  # noqa: E402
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
    tensors = {"action_head.weight": (numel * 4, [numel]), "model.layers.0.q_proj.lora_A": (a.nbytes, list(a.shape)), "model.layers.0.q_proj.lora_B": (b.nbytes, list(b.shape))}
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-mb", type=int, default=1024, help="expert size in MiB (default 1024)")
    ap.add_argument("--keep", action="store_true", help="keep the temp dir")
    args = ap.parse_args(argv)
    size = args.size_mb << 20
    work = Path(tempfile.mkdtemp(prefix="coral-upload-bench-"))
    backbone = fake_backbone_hash("upload-bench")
    try:
        print(f"writing a {args.size_mb} MiB expert to {work} ...", flush=True)
        big = work / "big.safetensors"
        actual = write_big_expert(big, size, backbone)
        base_s = baseline_copy(big, work / "copy.bin")
        env = {"CORAL_MAX_UPLOAD_BYTES": str(actual + (64 << 20))}
        with LiveRegistry(work / "data", env=env) as reg, httpx.Client(timeout=httpx.Timeout(60, read=1800, write=1800)) as http:
            admin = reg.headers(reg.token("admin"))
            assert http.post(f"{reg.api}/backbones", json={"hash": backbone, "name": "bench"}, headers=admin).status_code == 201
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
                r = http.post(f"{reg.api}/experts", files={"file": ("big.safetensors", fh, "application/octet-stream")}, headers=admin)
            elapsed = time.perf_counter() - t0
            sampler.stop()
            assert r.status_code == 201, r.text
            record = r.json()
            assert record["size_bytes"] == actual
            rss_peak = max([*sampler.samples, rss_before])
            rss_after = server.memory_info().rss
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)

    growth_mb = (rss_peak - rss_before) / 1e6
    mb_s = actual / 1e6 / elapsed
    base_mb_s = actual / 1e6 / base_s
    result = {
        "benchmark": "upload_memory",
        "file_bytes": actual,
        "server_rss_before_mb": round(rss_before / 1e6, 1),
        "server_rss_peak_mb": round(rss_peak / 1e6, 1),
        "server_rss_after_mb": round(rss_after / 1e6, 1),
        "peak_growth_mb": round(growth_mb, 1),
        "target_growth_mb": TARGET_GROWTH_MB,
        "passes": growth_mb < TARGET_GROWTH_MB,
        "upload_seconds": round(elapsed, 2),
        "upload_mb_per_s": round(mb_s, 1),
        "baseline_read_hash_write_fsync_mb_per_s": round(base_mb_s, 1),
        "upload_vs_baseline": round(mb_s / base_mb_s, 3),
        "rss_samples": len(sampler.samples),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    rows = [
        ("file size", f"{actual / 1e6:,.0f} MB"),
        ("server RSS before / peak / after", f"{rss_before / 1e6:.1f} / {rss_peak / 1e6:.1f} / {rss_after / 1e6:.1f} MB"),
        ("peak RSS growth (target < 100 MB)", f"{growth_mb:.1f} MB  {'OK' if result['passes'] else 'OVER'}"),
        ("upload time", f"{elapsed:.2f} s"),
        ("upload throughput", f"{mb_s:.1f} MB/s"),
        ("baseline: read+sha256+write+fsync here", f"{base_mb_s:.1f} MB/s"),
        ("upload / baseline", f"{mb_s / base_mb_s:.2f}"),
    ]
    width = max(len(k) for k, _ in rows)
    print()
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    out = REPO / "benchmarks" / "results" / "upload_memory.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {out.relative_to(REPO)}")
    return 0 if result["passes"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
