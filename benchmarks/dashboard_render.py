"""Time to first render of the dashboard with a 10,000-expert catalog.

Seeding (fast, and said so in the output): the catalog is written through the
ORM straight into a fresh, migrated SQLite database in the server's data dir
(bulk inserts: backbones, experts with realistic sizes of 20-32 MB, one to three
evaluations each with the base model's success in ``details``), plus a tiny
placeholder blob per expert in the content-addressed layout. Then a real
``coral serve`` starts on that data dir, and the script measures:

* HTTP time of the complete HTML response (a keep-alive ``httpx`` client; the
  pages are server-rendered, so the whole document is the first render) for the
  overview, several experts-table views (default, the heaviest sort, a filter,
  a deep page), an expert page, and, for reference, ``GET /api/v1/stats`` and
  the change-token poll: median and p99 over ``--repeat`` requests after warm-up;
* Playwright's first-contentful-paint in Debian's headless Chromium (when
  ``/usr/bin/chromium`` exists): median over a few fresh page loads.

Prints a table and writes ``benchmarks/results/dashboard_render.json``::

    .venv/bin/python benchmarks/dashboard_render.py            # 10,000 experts
    .venv/bin/python benchmarks/dashboard_render.py --experts 1000 --repeat 30 --no-browser
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.text import normalize_instruction  # noqa: E402
from sim_eval.libero import task_list as libero_task_list  # noqa: E402
from tests.support.server import LiveRegistry  # noqa: E402

RESULTS = REPO / "benchmarks" / "results" / "dashboard_render.json"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
LIBERO = libero_task_list()
SCENES = ("", " in the kitchen", " in the living room", " on the left table", " on the right table")


def seed(data_dir: Path, n_experts: int, rng: random.Random) -> dict[str, Any]:
    """Write the catalog through the ORM (bulk inserts) into the server's database; returns what was made."""
    from sqlalchemy import insert

    from registry import migrate
    from registry.db import Database
    from registry.models import Backbone, Evaluation, Expert
    from registry.settings import Settings
    from registry.store.local import LocalBlobStore

    settings = Settings(data_dir=data_dir)
    migrate.upgrade(settings.database_url)
    db = Database(settings)
    store = LocalBlobStore(settings.storage_url)
    now = datetime.now(timezone.utc)
    backbones: list[dict[str, Any]] = [
        {
            "hash": hashlib.sha256(b"openvla-0.8b").hexdigest(),
            "name": "coral-vla-0.8b",
            "architecture": "PaliGemma+ActionHead",
            "param_count": 800_000_000,
            "size_bytes": 3_200_000_000,
            "budget_bytes": 200 * 10**9,
            "created_at": now - timedelta(days=200),
        },
        {
            "hash": hashlib.sha256(b"tiny-vla-0.1b").hexdigest(),
            "name": "tiny-vla-0.1b",
            "architecture": "SmolVLM+ActionHead",
            "param_count": 100_000_000,
            "size_bytes": 400_000_000,
            "budget_bytes": None,
            "created_at": now - timedelta(days=200),
        },
    ]
    # Tasks: LIBERO instructions in several scenes; each task gets several versions over time.
    tasks = [t["instruction"] + s for s in SCENES for t in LIBERO]
    experts: list[dict[str, Any]] = []
    evaluations: list[dict[str, Any]] = []
    versions: dict[tuple[str, str], int] = {}
    start = now - timedelta(days=180)
    t0 = time.perf_counter()
    for i in range(n_experts):
        bb = backbones[0] if i % 5 else backbones[1]
        task = tasks[rng.randrange(len(tasks))]
        key = (bb["hash"], normalize_instruction(task))
        versions[key] = versions.get(key, 0) + 1
        body = f"placeholder blob of expert {i}".encode()
        sha = hashlib.sha256(body).hexdigest()
        path = store.path_for(sha)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(body)
        created = start + timedelta(seconds=180 * 86400 * i / n_experts)
        rate = None if rng.random() < 0.1 else rng.randint(10, 50) / 50
        experts.append(
            {
                "id": i + 1,
                "name": f"expert-{i + 1}",
                "task_instruction": task,
                "normalized_instruction": key[1],
                "backbone_hash": bb["hash"],
                "rank": 16,
                "alpha": 32.0,
                "scaling": "standard",
                "target_modules": ["q_proj", "v_proj"],
                "modules_to_save": [],
                "dtype": "bfloat16",
                "size_bytes": rng.randint(20_000_000, 32_000_000),
                "sha256": sha,
                "format_version": 1,
                "version": versions[key],
                "tags": [],
                "uploader": "bench",
                "created_at": created,
                "yanked": rng.random() < 0.02,
                "yanked_at": None,
                "success_rate": rate,
            }
        )
        if rate is not None:
            base = rng.randint(0, 20) / 50
            for k in range(rng.randint(1, 3)):
                evaluations.append(
                    {
                        "expert_id": i + 1,
                        "suite": "libero",
                        "task": task,
                        "episodes": 50,
                        "successes": int(rate * 50) if k == 0 else rng.randint(0, 50),
                        "success_rate": rate if k == 0 else 0.5,
                        "seeds": [0, 1, 2],
                        "simulator_version": "mujoco-3.1",
                        "suite_version": "1.0",
                        "details": {"base_success_rate": base},
                        "job_id": f"bench-{i}-{k}",
                        "uploader": "bench",
                        "created_at": created + timedelta(hours=1 + k),
                    }
                )
    for ev in evaluations:
        ev["success_rate"] = ev["successes"] / ev["episodes"]
    # The latest evaluation (the last one written per expert) is the expert's success rate.
    latest: dict[int, float] = {}
    for ev in evaluations:
        latest[ev["expert_id"]] = ev["success_rate"]
    for e in experts:
        e["success_rate"] = latest.get(e["id"])
    with db.write() as session:
        session.execute(insert(Backbone), backbones)
        for i in range(0, len(experts), 2000):
            session.execute(insert(Expert), experts[i : i + 2000])
        for i in range(0, len(evaluations), 2000):
            session.execute(insert(Evaluation), evaluations[i : i + 2000])
    db.dispose()
    return {
        "experts": len(experts),
        "evaluations": len(evaluations),
        "tasks": len(versions),
        "backbones": len(backbones),
        "seed_seconds": round(time.perf_counter() - t0, 2),
        "method": "ORM bulk insert into the server's SQLite database + tiny placeholder blobs (catalog sizes 20-32 MB)",
    }


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = max(0, min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1))))
    return ordered[k]


def time_http(client: httpx.Client, url: str, repeat: int, before: Callable[[], None] | None = None) -> dict[str, Any]:
    """Median and p99 of ``repeat`` GETs after 3 warm-up ones; ``before`` runs (untimed) ahead of each."""
    for _ in range(3):
        client.get(url).raise_for_status()
    times = []
    size = 0
    for _ in range(repeat):
        if before is not None:
            before()
        t = time.perf_counter()
        r = client.get(url)
        times.append((time.perf_counter() - t) * 1000)
        r.raise_for_status()
        size = len(r.content)
    return {
        "median_ms": round(statistics.median(times), 2),
        "p99_ms": round(percentile(times, 99), 2),
        "bytes": size,
        "n": repeat,
    }


def time_fcp(base: str, paths: dict[str, str], loads: int) -> dict[str, Any]:
    if not os.path.exists(CHROMIUM):
        return {"skipped": f"{CHROMIUM} missing"}
    from playwright.sync_api import sync_playwright

    out: dict[str, Any] = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for name, path in paths.items():
                fcps, dcl = [], []
                for _ in range(loads):
                    ctx = browser.new_context(viewport={"width": 1360, "height": 900})
                    page = ctx.new_page()
                    page.goto(base + path, wait_until="load")
                    fcp = page.evaluate(
                        """() => new Promise((resolve) => {
                            const done = (e) => resolve(e ? e.startTime : null);
                            const seen = performance.getEntriesByName('first-contentful-paint')[0];
                            if (seen) { done(seen); return; }
                            new PerformanceObserver((list) => done(list.getEntriesByName('first-contentful-paint')[0]))
                                .observe({ type: 'paint', buffered: true });
                            setTimeout(() => done(null), 5000);
                        })"""
                    )
                    nav = page.evaluate("() => performance.getEntriesByType('navigation')[0].domContentLoadedEventEnd")
                    if fcp is not None:
                        fcps.append(float(fcp))
                    dcl.append(float(nav))
                    ctx.close()
                out[name] = {
                    "fcp_median_ms": round(statistics.median(fcps), 1) if fcps else None,
                    "dom_content_loaded_median_ms": round(statistics.median(dcl), 1),
                    "loads": loads,
                }
        finally:
            browser.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experts", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=60, help="HTTP requests per page (after 3 warm-up requests)")
    ap.add_argument("--loads", type=int, default=5, help="browser page loads per page for first-contentful-paint")
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--output", type=Path, default=RESULTS)
    args = ap.parse_args()

    load_before = os.getloadavg()[0]
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="coral-dash-bench-") as tmp:
        data = Path(tmp) / "data"
        seeded = seed(data, args.experts, rng)
        print(
            f"seeded {seeded['experts']:,} experts, {seeded['evaluations']:,} evaluations, {seeded['tasks']:,} tasks "
            f"in {seeded['seed_seconds']} s ({seeded['method']})"
        )
        with LiveRegistry(data, env={"CORAL_DASHBOARD_POLL_MS": "600000"}) as reg:
            with httpx.Client(base_url=reg.url, timeout=60) as client:
                some = client.get("/api/v1/experts", params={"limit": 1}).json()["data"][0]["id"]
                stats = client.get("/api/v1/stats").json()
                bb = stats["backbones"][0]["hash"]
                pages = {
                    "overview": ("overview  /", "/"),
                    "experts": ("experts   /experts", "/experts"),
                    "experts_sort_gain": ("experts   sort=gain desc", "/experts?sort=gain&order=desc"),
                    "experts_sort_success": ("experts   sort=success asc", "/experts?sort=success&order=asc"),
                    "experts_filter_q": ("experts   q=black bowl", "/experts?q=black+bowl"),
                    "experts_page_150": ("experts   page 150 (offset 7450)", "/experts?page=150"),
                    "expert": ("expert    /experts/{id}", f"/experts/{some}"),
                    "what_if": ("what-if   fragment, 2GB", f"/dashboard/what-if?backbone={bb}&budget=2GB"),
                    "api_stats": ("api       /api/v1/stats", "/api/v1/stats"),
                    "poll": ("poll      /dashboard/changes", "/dashboard/changes"),
                    "healthz": ("floor     /healthz", "/healthz"),
                }
                http = {key: {"path": path, **time_http(client, path, args.repeat)} for key, (_, path) in pages.items()}
                # The overview memoizes its reads per change token; this row pays them every time:
                # an evaluation is posted (untimed) before each request, so the token always moves.
                admin = reg.headers(reg.token("admin"))
                posted = iter(range(10**9))

                def change() -> None:
                    r = client.post(
                        f"/api/v1/experts/{some}/evaluations",
                        json={
                            "suite": "libero",
                            "task": "t",
                            "episodes": 50,
                            "successes": 25,
                            "job_id": f"bench-cold-{next(posted)}",
                        },
                        headers=admin,
                    )
                    r.raise_for_status()

                pages["overview_after_change"] = ("overview  / after each change", "/")
                http["overview_after_change"] = {"path": "/", **time_http(client, "/", args.repeat, before=change)}
            browser: dict[str, Any] = {"skipped": "--no-browser"}
            if not args.no_browser:
                browser = time_fcp(reg.url, {"overview": "/", "experts": "/experts"}, args.loads)

    print(f"\nload average (1 min) {load_before:.2f} before, {os.getloadavg()[0]:.2f} after, on {os.cpu_count()} CPUs")
    # Baselines measured in the same run: the request floor (/healthz) and, for the overview,
    # the JSON endpoint with the same numbers (/api/v1/stats): ratios survive a noisy machine.
    floor = http["healthz"]["median_ms"]
    for key in ("overview", "overview_after_change"):
        http[key]["ratio_to_api_stats"] = round(http[key]["median_ms"] / http["api_stats"]["median_ms"], 2)
    print(f"{'page':<32} {'median ms':>10} {'p99 ms':>10} {'x floor':>8} {'body kB':>9}")
    for key, r in http.items():
        r["ratio_to_floor"] = round(r["median_ms"] / floor, 1) if floor else None
        print(
            f"{pages[key][0]:<32} {r['median_ms']:>10.1f} {r['p99_ms']:>10.1f} "
            f"{r['ratio_to_floor']:>8} {r['bytes'] / 1000:>9.1f}"
        )
    print(
        f"overview / api stats (same numbers as JSON): {http['overview']['ratio_to_api_stats']}x, "
        f"after each change {http['overview_after_change']['ratio_to_api_stats']}x"
    )
    if "skipped" in browser:
        print(f"\nbrowser: skipped ({browser['skipped']})")
    else:
        print(f"\n{'page (headless Chromium)':<32} {'FCP ms':>10} {'DCL ms':>10}")
        for name, r in browser.items():
            print(f"{name:<32} {r['fcp_median_ms']!s:>10} {r['dom_content_loaded_median_ms']:>10}")

    result = {
        "benchmark": "dashboard_render",
        "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_average_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        },
        "catalog": seeded,
        "http": http,
        "browser": browser,
        "notes": "HTTP time of the full server-rendered HTML over a keep-alive loopback connection; "
        "one uvicorn worker; SQLite; the machine is shared and noisy.",
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = args.output.with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp_out, args.output)
    print(f"\nwrote {args.output.relative_to(REPO) if args.output.is_relative_to(REPO) else args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
