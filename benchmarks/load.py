"""Load: hundreds of concurrent clients against a real ``coral serve`` on SQLite and PostgreSQL.

Each client (an asyncio task; all share one ``httpx.AsyncClient`` whose pool
allows one connection per client) loops for ``--seconds``, picking an operation
by weight:

* ``pull``    GET /experts/{id}/file of a seeded expert, bytes checked against the sha256;
* ``list``    GET /experts with a filter (instruction, tag or sort), or GET /experts/{id};
* ``upload``  POST /experts of a new, unique expert file (multipart, write token);
* ``eval``    POST /experts/{id}/evaluations with a unique job id (write token).

Everything stays on loopback; the number of clients and the duration are
bounded by the options. Reported per backend and operation: count,
throughput, p50/p99 latency and errors (any non-2xx answer or transport
error). Afterwards every acknowledged write is checked: each acknowledged upload
is listed and its file hashes to its sha256, each acknowledged evaluation is in
its expert's list. The script exits 1 on any error or lost write.

    .venv/bin/python benchmarks/load.py [--clients 200] [--seconds 20] [--backends sqlite,postgresql]

Results: ``benchmarks/results/load.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import platform
import random
import statistics
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.format import ExpertMetadata, serialize  # noqa: E402
from tests.support.factories import fake_backbone_hash  # noqa: E402
from tests.support.server import LiveRegistry, TempPostgresDatabase, postgres_available  # noqa: E402

WEIGHTS = {"pull": 40, "list": 35, "upload": 10, "eval": 15}
SEED_EXPERTS = 20


def expert_bytes(instruction: str, backbone: str, seed: int, d: int = 64, rank: int = 8) -> bytes:
    rng = np.random.default_rng(seed)
    tensors = {}
    for m in ("model.layers.0.self_attn.q_proj", "model.layers.0.self_attn.v_proj"):
        tensors[f"{m}.lora_A"] = (rng.standard_normal((rank, d)) * 0.01).astype(np.float32)
        tensors[f"{m}.lora_B"] = (rng.standard_normal((d, rank)) * 0.01).astype(np.float32)
    meta = ExpertMetadata(task_instruction=instruction, backbone_hash=backbone, rank=rank, alpha=16.0)
    return serialize(tensors, meta.to_header())


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


class Run:
    def __init__(
        self, api: str, writer: dict[str, str], backbone: str, seeded: list[dict[str, Any]], rng: random.Random
    ) -> None:
        self.api = api
        self.writer = writer
        self.backbone = backbone
        self.seeded = seeded
        self.rng = rng
        self.lat: dict[str, list[float]] = defaultdict(list)
        self.errors: dict[str, list[str]] = defaultdict(list)
        self.uploads: list[tuple[int, str]] = []
        self.evals: list[tuple[int, int]] = []

    async def one(self, http: httpx.AsyncClient, op: str) -> None:
        expert = self.rng.choice(self.seeded)
        t0 = time.perf_counter()
        try:
            if op == "pull":
                r = await http.get(f"{self.api}/experts/{expert['id']}/file")
                ok = r.status_code == 200 and hashlib.sha256(r.content).hexdigest() == expert["sha256"]
            elif op == "list":
                choice = self.rng.randrange(4)
                if choice == 0:
                    r = await http.get(
                        f"{self.api}/experts",
                        params={"instruction": expert["task_instruction"], "backbone_hash": self.backbone},
                    )
                elif choice == 1:
                    r = await http.get(f"{self.api}/experts", params={"tag": "load", "limit": 50})
                elif choice == 2:
                    r = await http.get(
                        f"{self.api}/experts", params={"sort": "-success_rate", "limit": 20, "latest": "true"}
                    )
                else:
                    r = await http.get(f"{self.api}/experts/{expert['id']}")
                ok = r.status_code == 200
            elif op == "upload":
                instruction = f"load test task {uuid.uuid4().hex}"
                data = expert_bytes(instruction, self.backbone, self.rng.randrange(1 << 30))
                meta = {"tags": ["load"]}
                r = await http.post(
                    f"{self.api}/experts",
                    headers=self.writer,
                    data={"metadata": json.dumps(meta)},
                    files={"file": ("x.safetensors", data, "application/octet-stream")},
                )
                ok = r.status_code == 201 and r.json()["sha256"] == hashlib.sha256(data).hexdigest()
                if ok:
                    self.uploads.append((int(r.json()["id"]), r.json()["sha256"]))
            else:
                episodes = 20
                body = {
                    "suite": "load",
                    "task": expert["task_instruction"],
                    "episodes": episodes,
                    "successes": self.rng.randrange(episodes + 1),
                    "job_id": uuid.uuid4().hex,
                }
                r = await http.post(f"{self.api}/experts/{expert['id']}/evaluations", headers=self.writer, json=body)
                ok = r.status_code == 201
                if ok:
                    self.evals.append((int(expert["id"]), int(r.json()["id"])))
            if not ok:
                self.errors[op].append(f"{r.status_code} {r.text[:200]}")
        except httpx.HTTPError as exc:
            self.errors[op].append(f"{type(exc).__name__}: {exc}")
        self.lat[op].append(time.perf_counter() - t0)

    async def client(self, http: httpx.AsyncClient, deadline: float) -> None:
        ops, weights = list(WEIGHTS), list(WEIGHTS.values())
        while time.monotonic() < deadline:
            await self.one(http, self.rng.choices(ops, weights)[0])


async def drive(
    api: str,
    writer: dict[str, str],
    backbone: str,
    seeded: list[dict[str, Any]],
    clients: int,
    seconds: float,
    seed: int,
) -> Run:
    run = Run(api, writer, backbone, seeded, random.Random(seed))
    # Idle connections expire before uvicorn's 5 s keep-alive does: a request sent on a connection the
    # server is closing at that instant fails with "Server disconnected" (seen once at 200 clients).
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients, keepalive_expiry=2.0)
    async with httpx.AsyncClient(limits=limits, timeout=httpx.Timeout(120.0)) as http:
        deadline = time.monotonic() + seconds
        await asyncio.gather(*(run.client(http, deadline) for _ in range(clients)))
    return run


def verify_writes(api: str, run: Run) -> list[str]:
    """Every acknowledged upload listed and intact; every acknowledged evaluation present."""
    lost: list[str] = []
    with httpx.Client(timeout=60) as http:
        listed: dict[int, str] = {}
        cursor: str | None = None
        while True:
            params: dict[str, Any] = {"tag": "load", "limit": 1000, "include_yanked": "true"}
            if cursor:
                params["cursor"] = cursor
            page = http.get(f"{api}/experts", params=params).json()
            listed.update({e["id"]: e["sha256"] for e in page["data"]})
            cursor = page.get("next")
            if not cursor:
                break
        for expert_id, sha in run.uploads:
            if listed.get(expert_id) != sha:
                lost.append(f"upload {expert_id} not listed")
                continue
            body = http.get(f"{api}/experts/{expert_id}/file").content
            if hashlib.sha256(body).hexdigest() != sha:
                lost.append(f"upload {expert_id} bytes differ")
        by_expert: dict[int, set[int]] = defaultdict(set)
        for expert_id, eval_id in run.evals:
            by_expert[expert_id].add(eval_id)
        for expert_id, wanted in by_expert.items():
            have: set[int] = set()
            cursor = None
            while True:
                params = {"limit": 1000, **({"cursor": cursor} if cursor else {})}
                page = http.get(f"{api}/experts/{expert_id}/evaluations", params=params).json()
                have.update(e["id"] for e in page["data"])
                cursor = page.get("next")
                if not cursor:
                    break
            lost += [f"evaluation {e} of expert {expert_id} missing" for e in sorted(wanted - have)]
    return lost


def bench_backend(
    backend: str, database_url: str | None, work: Path, clients: int, seconds: float, seed: int
) -> dict[str, Any]:
    env = {"CORAL_LOG_LEVEL": "warning", "CORAL_DB_POOL_SIZE": "20", "CORAL_DB_MAX_OVERFLOW": "40"}
    with LiveRegistry(work / backend, database_url=database_url, env=env) as reg, httpx.Client(timeout=60) as http:
        admin = reg.headers(reg.token("admin", name="admin"))
        writer = reg.headers(reg.token("write", name="writer"))
        backbone = fake_backbone_hash(f"load-{backend}")
        assert (
            http.post(f"{reg.api}/backbones", json={"hash": backbone, "name": "load"}, headers=admin).status_code == 201
        )
        seeded = []
        for i in range(SEED_EXPERTS):
            instruction = f"seeded load task {i}"
            data = expert_bytes(instruction, backbone, i, d=512, rank=16)  # ~130 KB, a small LoRA
            r = http.post(
                f"{reg.api}/experts",
                headers=writer,
                data={"metadata": json.dumps({"tags": ["load"]})},
                files={"file": ("s.safetensors", data, "application/octet-stream")},
            )
            assert r.status_code == 201, r.text
            seeded.append(r.json())
        t0 = time.perf_counter()
        run = asyncio.run(drive(reg.api, writer, backbone, seeded, clients, seconds, seed))
        wall = time.perf_counter() - t0
        lost = verify_writes(reg.api, run)
        fsck = reg.cli("fsck", check=False)
    ops: dict[str, Any] = {}
    for op in WEIGHTS:
        lat = run.lat.get(op, [])
        ops[op] = {
            "count": len(lat),
            "per_s": round(len(lat) / wall, 1),
            "p50_ms": round(1000 * statistics.median(lat), 1) if lat else None,
            "p99_ms": round(1000 * pct(lat, 0.99), 1) if lat else None,
            "errors": len(run.errors.get(op, [])),
            "first_errors": run.errors.get(op, [])[:3],
        }
    total = sum(o["count"] for o in ops.values())
    return {
        "backend": backend,
        "clients": clients,
        "seconds": round(wall, 1),
        "requests": total,
        "requests_per_s": round(total / wall, 1),
        "errors": sum(o["errors"] for o in ops.values()),
        "acknowledged_uploads": len(run.uploads),
        "acknowledged_evaluations": len(run.evals),
        "lost_writes": len(lost),
        "lost_examples": lost[:5],
        "fsck_exit": fsck.returncode,
        "ops": ops,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=200, help="concurrent clients (bounded to 1000)")
    ap.add_argument("--seconds", type=float, default=20.0, help="duration per backend (bounded to 600)")
    ap.add_argument("--backends", default="sqlite,postgresql")
    ap.add_argument("--seed", type=int, default=8)
    ap.add_argument("--work-dir", type=Path, help="keep data dirs and server logs here (default: a temp dir, removed)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "load.json")
    args = ap.parse_args(argv)
    clients = max(1, min(args.clients, 1000))
    seconds = max(1.0, min(args.seconds, 600.0))
    results = []
    with contextlib.ExitStack() as stack:
        tmp = (
            str(args.work_dir)
            if args.work_dir
            else stack.enter_context(tempfile.TemporaryDirectory(prefix="coral-load-"))
        )
        for backend in [b.strip() for b in args.backends.split(",") if b.strip()]:
            if backend == "postgresql":
                if not postgres_available():
                    print("postgresql: skipped, the local server is not reachable")
                    continue
                with TempPostgresDatabase() as url:
                    res = bench_backend(backend, url, Path(tmp), clients, seconds, args.seed)
            else:
                res = bench_backend(backend, None, Path(tmp), clients, seconds, args.seed)
            results.append(res)
            print(
                f"\n{backend}: {res['clients']} clients, {res['seconds']}s, {res['requests']} requests "
                f"({res['requests_per_s']}/s), {res['errors']} errors, {res['acknowledged_uploads']} uploads and "
                f"{res['acknowledged_evaluations']} evaluations acknowledged, {res['lost_writes']} lost, "
                f"fsck exit {res['fsck_exit']}"
            )
            print(f"  {'op':<8}{'count':>8}{'per s':>9}{'p50 ms':>9}{'p99 ms':>9}{'errors':>8}")
            for op, o in res["ops"].items():
                print(f"  {op:<8}{o['count']:>8}{o['per_s']:>9}{o['p50_ms']!s:>9}{o['p99_ms']!s:>9}{o['errors']:>8}")
                for e in o["first_errors"]:
                    print(f"    e.g. {e}")
    with contextlib.suppress(OSError):
        load = os.getloadavg()
    doc = {
        "benchmark": "load",
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "loadavg_after": [round(x, 2) for x in load],
        "weights": WEIGHTS,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    bad = any(r["errors"] or r["lost_writes"] or r["fsck_exit"] for r in results)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
