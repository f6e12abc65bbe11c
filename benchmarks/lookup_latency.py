"""Exact-instruction lookups on a catalog of 10,000 experts: median and p99 over HTTP (target: "a few ms").

How the catalog is made: rows are inserted **directly through the ORM**
(``registry.models``, one transaction) into the database the server then
serves, after ``coral db upgrade`` created the schema; each row points to a
tiny real expert file stored under its sha256 in the blob folder. 10,000
uploads over HTTP would take minutes and measure uploads, not lookups. The
catalog: LIBERO task instructions x scene variants = 2,500 tasks, 4 versions
each, on one backbone.

Then ``coral serve`` runs on it and one keep-alive client sends
``GET /api/v1/experts?instruction=<task>&backbone_hash=<h>`` for random tasks
(written with other case and punctuation, so normalization is exercised), and
the same with ``latest=true``. Baseline in the same run, interleaved request by
request so both see the same machine load: ``GET /healthz`` (HTTP + framework
+ one ``SELECT 1``), the floor under any API call.

    .venv/bin/python benchmarks/lookup_latency.py [--experts 10000] [--requests 2000] [--database-url URL]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.format import ExpertMetadata, serialize  # noqa: E402
from manager.text import normalize_instruction  # noqa: E402
from registry import migrate  # noqa: E402
from registry.db import Database  # noqa: E402
from registry.models import Backbone, Expert, ExpertTag  # noqa: E402
from registry.settings import Settings  # noqa: E402
from sim_eval.libero import task_list as libero_task_list  # noqa: E402
from tests.support.factories import fake_backbone_hash  # noqa: E402
from tests.support.server import LiveRegistry  # noqa: E402

VERSIONS = 4


def task_names(n_tasks: int) -> list[str]:
    base = [t["instruction"] for t in libero_task_list()]
    return [f"{base[i % len(base)]} in scene {i // len(base)}" for i in range(n_tasks)]


def seed_catalog(settings: Settings, n_experts: int, backbone: str) -> list[str]:
    """Insert n_experts rows via the ORM, each with a tiny real blob; returns the task instructions."""
    migrate.upgrade(settings.database_url)
    tasks = task_names(max(1, n_experts // VERSIONS))
    blob_root = Path(settings.storage_url)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((2, 8)).astype(np.float32)
    rows: list[Expert] = []
    tags: list[ExpertTag] = []
    for i in range(n_experts):
        task, version = tasks[i % len(tasks)], i // len(tasks) + 1
        b = np.full((8, 2), float(i), dtype=np.float32)  # distinct bytes per expert
        meta = ExpertMetadata(task_instruction=task, backbone_hash=backbone, rank=2, alpha=4.0)
        data = serialize({"model.q_proj.lora_A": a, "model.q_proj.lora_B": b}, meta.to_header())
        sha = hashlib.sha256(data).hexdigest()
        path = blob_root / sha[:2] / sha[2:4] / sha
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)  # seed data: no fsync needed
        rows.append(
            Expert(
                name=f"expert-{i}",
                task_instruction=task,
                normalized_instruction=normalize_instruction(task),
                backbone_hash=backbone,
                rank=2,
                alpha=4.0,
                scaling="standard",
                target_modules=["q_proj"],
                modules_to_save=[],
                dtype="float32",
                size_bytes=len(data),
                sha256=sha,
                format_version=1,
                version=version,
                tags=["libero"],
                uploader="bench",
                yanked=False,
            )
        )
    db = Database(settings)
    try:
        with db.write() as session:
            session.add(Backbone(hash=backbone, name="bench-vla", size_bytes=3_000_000_000))
            session.add_all(rows)
            session.flush()
            tags = [ExpertTag(expert_id=r.id, tag="libero", backbone_hash=backbone, yanked=False) for r in rows]
            session.add_all(tags)
    finally:
        db.dispose()
    return tasks


def messy(task: str, rng: random.Random) -> str:
    """The same task as a person might type it: other case, punctuation, spaces."""
    words = task.split()
    words[0] = words[0].capitalize()
    text = "  " + " ".join(w.upper() if rng.random() < 0.2 else w for w in words) + ". "
    return text


def measure(http: httpx.Client, url: str, params_list: list[dict[str, Any]], check: Any = None) -> list[float]:
    out: list[float] = []
    for params in params_list:
        t0 = time.perf_counter()
        r = http.get(url, params=params)
        dt = time.perf_counter() - t0
        if r.status_code != 200:
            raise RuntimeError(f"{url} answered {r.status_code}: {r.text[:300]}")
        if check is not None:
            check(params, r.json())
        out.append(dt * 1000)
    return out


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experts", type=int, default=10_000)
    ap.add_argument("--requests", type=int, default=2000)
    ap.add_argument("--database-url", help="default: SQLite in a temp data dir")
    ap.add_argument(
        "--out", type=Path, help="where to write the JSON (default benchmarks/results/lookup_latency[_BACKEND].json)"
    )
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="coral-lookup-bench-"))
    backbone = fake_backbone_hash("lookup-bench")
    rng = random.Random(1)
    try:
        settings = Settings(data_dir=work / "data", database_url=args.database_url or "")
        t0 = time.perf_counter()
        tasks = seed_catalog(settings, args.experts, backbone)
        seed_s = time.perf_counter() - t0
        print(
            f"seeded {args.experts} experts ({len(tasks)} tasks x {VERSIONS} versions) via the ORM in {seed_s:.1f}s",
            flush=True,
        )
        with (
            LiveRegistry(work / "data", database_url=args.database_url, env={"CORAL_LOG_LEVEL": "warning"}) as reg,
            httpx.Client(timeout=30) as http,
        ):
            total = http.get(f"{reg.api}/experts", params={"limit": 1}).json()["count"]
            assert total == args.experts, total

            def check_all(params: dict[str, Any], body: dict[str, Any]) -> None:
                want = normalize_instruction(params["instruction"])
                assert body["count"] == VERSIONS and all(e["normalized_instruction"] == want for e in body["data"]), (
                    body
                )

            def check_latest(params: dict[str, Any], body: dict[str, Any]) -> None:
                assert body["count"] == 1 and body["data"][0]["version"] == VERSIONS, body

            def queries(n: int, **extra: Any) -> list[dict[str, Any]]:
                return [
                    {"instruction": messy(rng.choice(tasks), rng), "backbone_hash": backbone, **extra} for _ in range(n)
                ]

            health = f"{reg.url}/healthz"
            experts = f"{reg.api}/experts"
            measure(http, health, [{}] * 100)
            measure(http, experts, queries(200), check_all)
            # Interleaved, so the baseline and the lookups see the same machine load.
            base, exact, latest = [], [], []
            for q_all, q_latest in zip(queries(args.requests), queries(args.requests, latest="true"), strict=True):
                base += measure(http, health, [{}])
                exact += measure(http, experts, [q_all], check_all)
                latest += measure(http, experts, [q_latest], check_latest)
            backend = http.get(health).json()["database"]
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def summary(values: list[float]) -> dict[str, float]:
        return {
            "median_ms": round(statistics.median(values), 3),
            "p90_ms": round(pct(values, 90), 3),
            "p99_ms": round(pct(values, 99), 3),
            "mean_ms": round(statistics.fmean(values), 3),
        }

    result = {
        "benchmark": "lookup_latency",
        "database": backend,
        "experts": args.experts,
        "tasks": len(tasks),
        "requests_per_series": args.requests,
        "seeding": "direct ORM insert (one transaction) + tiny blobs written to the blob folder",
        "baseline_healthz": summary(base),
        "exact_instruction": summary(exact),
        "exact_instruction_latest": summary(latest),
        "exact_vs_healthz_median": round(statistics.median(exact) / statistics.median(base), 2),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(
        f"\n{args.requests} requests per row (rows interleaved), one keep-alive client, "
        f"{backend}, {args.experts} experts\n"
    )
    print(f"{'request':<52} {'median':>8} {'p90':>8} {'p99':>8}   (ms)")
    for label, key in (
        ("GET /healthz (baseline)", "baseline_healthz"),
        ("GET /api/v1/experts?instruction=&backbone_hash=", "exact_instruction"),
        ("  ... &latest=true", "exact_instruction_latest"),
    ):
        s: dict[str, float] = result[key]  # type: ignore[assignment]
        print(f"{label:<52} {s['median_ms']:>8.2f} {s['p90_ms']:>8.2f} {s['p99_ms']:>8.2f}")
    print(f"\nexact lookup median / healthz median: {result['exact_vs_healthz_median']}")
    name = "lookup_latency.json" if backend == "sqlite" else f"lookup_latency_{backend}.json"
    out = args.out or REPO / "benchmarks" / "results" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
