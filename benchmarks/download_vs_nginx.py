"""Download throughput of a 26 MB expert: the registry against nginx serving the same file.

All on loopback with real processes:

1. starts ``coral serve`` (SQLite, local blobs; ``--workers N``) and uploads a
   ~26 MB expert (rank-16 LoRA pairs, float32); two more registries serve the
   same data dir: one behind nginx with ``X-Accel-Redirect``
   (``deploy/nginx-accel-location.conf``) and one with
   ``CORAL_ZERO_COPY_DOWNLOADS=0`` (bytes streamed through Python in chunks,
   the path before ``registry.api.zerocopy``), as same-run baselines;
2. starts Debian's ``nginx`` on a free loopback port with its own temp config
   whose root is the registry's blob folder, so both serve the same file
   (``/ab/cd/<sha256>``), ``sendfile on``, as many worker processes as the
   registry has;
3. for 1 and for 32 concurrent clients, downloads the file repeatedly from
   each server in alternating rounds (so both see the same machine load):
   clients are threads of several processes using ``http.client`` with
   keep-alive, reading into a reused buffer (cheap on the client side) and
   checking the byte count;
4. prints MB/s per server and the ratio (target >= 0.70 of nginx) and writes
   ``benchmarks/results/download_vs_nginx.json``.

    .venv/bin/python benchmarks/download_vs_nginx.py [--workers 2] [--seconds 6] [--rounds 3]
"""

from __future__ import annotations

import argparse
import http.client
import json
import multiprocessing as mp
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.format import ExpertMetadata, write_expert_file  # noqa: E402
from tests.support.factories import fake_backbone_hash  # noqa: E402
from tests.support.server import LiveRegistry, free_port  # noqa: E402

TARGET = 0.70
NGINX_CONF = """
{user}
worker_processes {workers};
daemon off;
pid {tmp}/nginx.pid;
error_log {tmp}/nginx-error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    tcp_nopush on;
    keepalive_requests 100000;
    client_body_temp_path {tmp}/body;
    proxy_temp_path {tmp}/proxy;
    fastcgi_temp_path {tmp}/fastcgi;
    uwsgi_temp_path {tmp}/uwsgi;
    scgi_temp_path {tmp}/scgi;
    default_type application/octet-stream;
    server {{
        listen 127.0.0.1:{port};
        root {root};
        etag on;
    }}
    upstream coral {{ server 127.0.0.1:{accel_reg_port}; keepalive 64; }}
    server {{
        listen 127.0.0.1:{accel_port};
        location /api/ {{
            proxy_pass http://coral;
            proxy_http_version 1.1;
            proxy_set_header Connection "";
        }}
        include {accel_location};
    }}
}}
"""


def find_nginx() -> str:
    for cand in (shutil.which("nginx"), "/usr/sbin/nginx"):
        if cand and os.path.exists(cand):
            return cand
    raise SystemExit("nginx is not installed: apt-get install -y nginx-light (or nginx)")


def make_expert(path: Path, backbone: str) -> None:
    """~26 MB: rank-16 LoRA pairs on q/k/v/o of 50 layers at width 1024 (float32)."""
    rng = np.random.default_rng(0)
    r, d = 16, 1024
    tensors: dict[str, np.ndarray] = {}
    for layer in range(50):
        for proj in ("q_proj", "k_proj", "v_proj", "o_proj"):
            m = f"model.layers.{layer}.self_attn.{proj}"
            tensors[f"{m}.lora_A"] = (rng.standard_normal((r, d)) * 0.01).astype(np.float32)
            tensors[f"{m}.lora_B"] = (rng.standard_normal((d, r)) * 0.01).astype(np.float32)
    meta = ExpertMetadata(
        task_instruction="pick up the black bowl and place it on the plate", backbone_hash=backbone, rank=r, alpha=32.0
    )
    write_expert_file(path, tensors, meta)


def _client_proc(port: int, path: str, size: int, threads: int, seconds: float, start_at: float, q: Any) -> None:
    stop_at = start_at + seconds
    done = [0] * threads
    errors: list[str] = []

    def worker(i: int) -> None:
        buf = memoryview(bytearray(1 << 20))
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        while time.time() < start_at:
            time.sleep(0.001)
        while time.time() < stop_at:
            conn.request("GET", path)
            resp = conn.getresponse()
            got = 0
            while True:
                n = resp.readinto(buf)
                if not n:
                    break
                got += n
            if resp.status != 200 or got != size:
                errors.append(f"status {resp.status}, {got} of {size} bytes")
                return
            done[i] += 1
        conn.close()

    ts = [threading.Thread(target=worker, args=(i,)) for i in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    q.put((sum(done), errors))


def measure(port: int, path: str, size: int, clients: int, seconds: float) -> dict[str, Any]:
    """``clients`` concurrent downloaders for ``seconds``; MB/s over complete downloads only."""
    procs_n = min(clients, 8)
    per = [clients // procs_n + (1 if i < clients % procs_n else 0) for i in range(procs_n)]
    q: Any = mp.get_context("fork").Queue()
    start_at = time.time() + 0.5
    procs = [
        mp.get_context("fork").Process(target=_client_proc, args=(port, path, size, n, seconds, start_at, q))
        for n in per
    ]
    for p in procs:
        p.start()
    results = [q.get(timeout=seconds + 300) for _ in procs]
    t_end = time.time()
    for p in procs:
        p.join()
    count = sum(r[0] for r in results)
    errors = [e for r in results for e in r[1]]
    if errors:
        raise RuntimeError(f"download errors: {errors[:3]}")
    elapsed = t_end - start_at
    return {"downloads": count, "seconds": round(elapsed, 2), "mb_s": round(count * size / elapsed / 1e6, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2, help="registry uvicorn workers and nginx worker_processes")
    ap.add_argument("--seconds", type=float, default=6.0, help="length of each measured round")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds per server and concurrency")
    ap.add_argument("--clients", default="1,32")
    ap.add_argument("--tag", default="", help="label stored in the JSON (e.g. before/after a change)")
    ap.add_argument(
        "--out", type=Path, help="where to write the JSON (default benchmarks/results/download_vs_nginx[_TAG].json)"
    )
    args = ap.parse_args(argv)
    nginx = find_nginx()
    tmp = Path(tempfile.mkdtemp(prefix="coral-dl-bench-"))
    nginx_proc: subprocess.Popen[bytes] | None = None
    try:
        reg = LiveRegistry(tmp / "reg", workers=args.workers, env={"CORAL_LOG_LEVEL": "warning"})
        reg.start()
        try:
            admin = reg.headers(reg.token("admin"))
            backbone = fake_backbone_hash("download-bench")
            httpx.post(f"{reg.api}/backbones", json={"hash": backbone, "name": "bench"}, headers=admin, timeout=30)
            expert = tmp / "expert.safetensors"
            make_expert(expert, backbone)
            size = expert.stat().st_size
            with open(expert, "rb") as fh:
                r = httpx.post(f"{reg.api}/experts", files={"file": ("e.safetensors", fh)}, headers=admin, timeout=120)
            assert r.status_code == 201, r.text
            rec = r.json()
            sha = rec["sha256"]
            reg_path = f"/api/v1/experts/{rec['id']}/file"

            # The same data dir served by a second registry that hands the bytes to nginx (X-Accel-Redirect).
            accel = LiveRegistry(
                tmp / "reg",
                env={"CORAL_LOG_LEVEL": "warning", "CORAL_ACCEL_REDIRECT_PREFIX": "/_coral_blobs/"},
                workers=args.workers,
            )
            accel.start()
            accel_port = free_port()
            nport = free_port()
            conf = tmp / "nginx.conf"
            # As root, nginx's workers would switch to www-data and not read our 0700 temp dir.
            user = "user root;" if os.geteuid() == 0 else ""
            # The shipped X-Accel location (keeps the sha256 ETag), pointed at this blob folder.
            accel_location = tmp / "accel-location.conf"
            accel_location.write_text(
                (REPO / "deploy" / "nginx-accel-location.conf")
                .read_text()
                .replace("/var/lib/coral/blobs/", f"{reg.data_dir / 'blobs'}/")
            )
            conf.write_text(
                NGINX_CONF.format(
                    user=user,
                    workers=args.workers,
                    accel_reg_port=accel.port,
                    accel_port=accel_port,
                    tmp=tmp,
                    port=nport,
                    root=reg.data_dir / "blobs",
                    accel_location=accel_location,
                )
            )
            # The same blobs streamed through Python in chunks (CORAL_ZERO_COPY_DOWNLOADS=0): the path before sendfile.
            chunked = LiveRegistry(
                tmp / "reg", env={"CORAL_LOG_LEVEL": "warning", "CORAL_ZERO_COPY_DOWNLOADS": "0"}, workers=args.workers
            )
            chunked.start()
            nginx_proc = subprocess.Popen(
                [nginx, "-c", str(conf), "-p", str(tmp)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
            )
            ngx_path = f"/{sha[:2]}/{sha[2:4]}/{sha}"
            for _ in range(100):
                try:
                    if httpx.get(f"http://127.0.0.1:{nport}{ngx_path}", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            else:
                raise SystemExit(f"nginx did not start: {(tmp / 'nginx-error.log').read_text(errors='replace')}")

            print(
                f"file {size / 1e6:.1f} MB; registry workers={args.workers}, nginx worker_processes={args.workers}; "
                f"{args.rounds} alternating rounds of {args.seconds:.0f} s; cpus={os.cpu_count()}; "
                f"load {os.getloadavg()[0]:.1f}",
                flush=True,
            )
            rows = []
            for clients in [int(c) for c in args.clients.split(",")]:
                runs: dict[str, list[dict[str, Any]]] = {
                    "registry": [],
                    "nginx": [],
                    "registry_accel": [],
                    "registry_chunked": [],
                }
                for _ in range(args.rounds):
                    runs["nginx"].append(measure(nport, ngx_path, size, clients, args.seconds))
                    runs["registry"].append(measure(reg.port, reg_path, size, clients, args.seconds))
                    runs["registry_accel"].append(measure(accel_port, reg_path, size, clients, args.seconds))
                    runs["registry_chunked"].append(measure(chunked.port, reg_path, size, clients, args.seconds))
                best = {k: max(v, key=lambda x: x["mb_s"]) for k, v in runs.items()}
                med = {k: sorted(x["mb_s"] for x in v)[len(v) // 2] for k, v in runs.items()}
                ratio = med["registry"] / med["nginx"] if med["nginx"] else 0.0
                accel_ratio = med["registry_accel"] / med["nginx"] if med["nginx"] else 0.0
                chunked_ratio = med["registry_chunked"] / med["nginx"] if med["nginx"] else 0.0
                rows.append(
                    {
                        "clients": clients,
                        "registry_mb_s_median": med["registry"],
                        "nginx_mb_s_median": med["nginx"],
                        "ratio_median": round(ratio, 3),
                        "registry_accel_mb_s_median": med["registry_accel"],
                        "accel_ratio_median": round(accel_ratio, 3),
                        "registry_chunked_mb_s_median": med["registry_chunked"],
                        "chunked_ratio_median": round(chunked_ratio, 3),
                        "registry_best": best["registry"],
                        "nginx_best": best["nginx"],
                        "runs": runs,
                    }
                )
                print(
                    f"{clients:>3} clients: registry {med['registry']:8.1f} MB/s  nginx {med['nginx']:8.1f} MB/s  "
                    f"ratio {ratio:.2f} {'OK' if ratio >= TARGET else 'below target'} | "
                    "registry+nginx X-Accel-Redirect "
                    f"{med['registry_accel']:8.1f} MB/s ratio {accel_ratio:.2f} | chunked (no sendfile) "
                    f"{med['registry_chunked']:8.1f} MB/s ratio {chunked_ratio:.2f} (target {TARGET:.2f})",
                    flush=True,
                )
        finally:
            reg.stop()
            if "accel" in locals():
                accel.stop()
            if "chunked" in locals():
                chunked.stop()
    finally:
        if nginx_proc is not None and nginx_proc.poll() is None:
            nginx_proc.send_signal(signal.SIGQUIT)
            try:
                nginx_proc.wait(10)
            except subprocess.TimeoutExpired:
                nginx_proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    result = {
        "benchmark": "download_vs_nginx",
        "tag": args.tag,
        "file_bytes": size,
        "workers": args.workers,
        "seconds_per_round": args.seconds,
        "rounds": args.rounds,
        "target_ratio": TARGET,
        "rows": rows,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_1m": os.getloadavg()[0]},
    }
    out = args.out or REPO / "benchmarks" / "results" / (
        "download_vs_nginx" + (f"_{args.tag}" if args.tag else "") + ".json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
