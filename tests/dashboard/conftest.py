"""A real registry with a seeded catalog, and a headless Chromium that may only talk to it.

``seeded_registry`` (module scope: one server per test module, seeded once):
two backbones, experts uploaded as real files through the API for LIBERO task
instructions, evaluations posted through the API, one budget set through
``PUT /backbones/{hash}/budget`` and the other left at the settings default.

``browser`` launches Debian's ``/usr/bin/chromium`` through Playwright (never a
downloaded browser) and skips, saying why, where it is missing.
``open_page`` gives a page in a fresh context whose every request is checked:
anything not addressed to loopback is aborted and fails the test, as does any
console error or uncaught exception.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import pytest

from sim_eval.libero import task_list as libero_task_list
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry

REPO = Path(__file__).resolve().parents[2]
LIBERO = libero_task_list()
SCREENSHOTS = REPO / "test-artifacts" / "screenshots"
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
#: The pages poll for changes this often in tests (production default: 5 s).
POLL_MS = 400
DEFAULT_BUDGET = 400_000
LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}


@dataclass
class Seeded:
    """What was put in the registry, as the API answered it."""

    reg: LiveRegistry
    admin: dict[str, str]
    backbones: dict[str, dict[str, Any]] = field(default_factory=dict)
    experts: list[dict[str, Any]] = field(default_factory=list)
    workdir: Path = Path(".")

    @property
    def url(self) -> str:
        return self.reg.url

    def api_get(self, path: str, **params: Any) -> Any:
        r = httpx.get(self.reg.api + path, params=params, timeout=30)
        r.raise_for_status()
        return r.json()

    def upload(self, instruction: str, backbone: str, *, extra_bytes: int, seed: int, rank: int = 4) -> dict[str, Any]:
        path = self.workdir / f"expert-{uuid.uuid4().hex[:10]}.safetensors"
        make_expert_file(
            path,
            instruction=instruction,
            backbone_hash=backbone,
            rank=rank,
            alpha=2.0 * rank,
            seed=seed,
            extra_bytes=extra_bytes,
        )
        meta = {"task_instruction": instruction, "backbone_hash": backbone, "alpha": 2.0 * rank}
        with path.open("rb") as f:
            r = httpx.post(
                self.reg.api + "/experts",
                files={
                    "file": (path.name, f, "application/octet-stream"),
                    "metadata": (None, json.dumps(meta), "application/json"),
                },
                headers=self.admin,
                timeout=60,
            )
        assert r.status_code == 201, r.text
        expert: dict[str, Any] = r.json()
        self.experts.append(expert)
        return expert

    def evaluate(
        self, expert_id: int, successes: int, *, episodes: int = 50, base: float | None = None, suite: str = "libero"
    ) -> dict[str, Any]:
        body: dict[str, Any] = {
            "suite": suite,
            "task": "task",
            "episodes": episodes,
            "successes": successes,
            "seeds": [0, 1, 2],
            "simulator_version": "mujoco-3.1",
            "job_id": f"job-{uuid.uuid4().hex}",
            "details": {} if base is None else {"base_success_rate": base},
        }
        r = httpx.post(f"{self.reg.api}/experts/{expert_id}/evaluations", json=body, headers=self.admin, timeout=30)
        assert r.status_code == 201, r.text
        result: dict[str, Any] = r.json()
        return result


def _seed(s: Seeded) -> None:
    big = fake_backbone_hash("coral-vla-0.8b")
    small = fake_backbone_hash("tiny-vla-0.1b")
    for h, name, arch, params, size, budget in (
        (big, "coral-vla-0.8b", "PaliGemma+ActionHead", 800_000_000, 3_200_000_000, 1_200_000),
        (small, "tiny-vla-0.1b", "SmolVLM+ActionHead", 100_000_000, 400_000_000, None),
    ):
        r = httpx.post(
            s.reg.api + "/backbones",
            json={"hash": h, "name": name, "architecture": arch, "param_count": params, "size_bytes": size},
            headers=s.admin,
            timeout=30,
        )
        assert r.status_code == 201, r.text
        if budget is not None:
            r = httpx.put(
                f"{s.reg.api}/backbones/{h}/budget", json={"budget_bytes": budget}, headers=s.admin, timeout=30
            )
            assert r.status_code == 200, r.text
        s.backbones[h] = r.json()

    # 24 LIBERO tasks on the big backbone, then a second version of 4 of them (28 experts), sizes varied;
    # 6 on the small backbone at the default budget. Uploads and posts run 4 at a time (order kept).
    tasks = [t["instruction"] for t in LIBERO]
    firsts = [(instruction, big, 14_000 + 2_600 * (i % 9), i, 4) for i, instruction in enumerate(tasks[:24])]
    smalls = [(instruction, small, 9_000 + 3_000 * k, 200 + k, 8) for k, instruction in enumerate(tasks[30:36])]
    seconds = [(instruction, big, 11_000 + 1_000 * j, 100 + j, 4) for j, instruction in enumerate(tasks[:4])]

    def up(args: tuple[str, str, int, int, int]) -> dict[str, Any]:
        instruction, backbone, extra, seed, rank = args
        return s.upload(instruction, backbone, extra_bytes=extra, seed=seed, rank=rank)

    with ThreadPoolExecutor(4) as pool:
        first_experts = list(pool.map(up, firsts + smalls))
        second_experts = list(pool.map(up, seconds))  # after the firsts: these are version 2
        s.experts[:] = first_experts[:24] + second_experts + first_experts[24:]
        posts: list[tuple[int, int, float]] = []
        for i, e in enumerate(first_experts[:24]):
            if i % 8 != 7:  # a few never evaluated
                posts.append((e["id"], 20 + (i * 7) % 30, 0.1 + 0.02 * (i % 10)))
        posts += [(e["id"], 45 - j, 0.1 + 0.02 * j) for j, e in enumerate(second_experts)]
        posts += [(e["id"], 10 + 6 * k, 0.2) for k, e in enumerate(first_experts[24:])]
        list(pool.map(lambda p: s.evaluate(p[0], successes=p[1], base=p[2]), posts))
    # One expert with a history of three evaluations, posted in order.
    history = s.experts[0]
    for k in (30, 36):
        s.evaluate(history["id"], successes=k, base=0.1)
    yanked = s.experts[-1]
    r = httpx.delete(f"{s.reg.api}/experts/{yanked['id']}", headers=s.admin, timeout=30)
    assert r.status_code == 200, r.text
    yanked["yanked"] = True


@pytest.fixture(scope="module")
def seeded_registry(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Seeded]:
    data = tmp_path_factory.mktemp("dashboard-registry")
    env = {"CORAL_DASHBOARD_POLL_MS": str(POLL_MS), "CORAL_STORAGE_BUDGET_BYTES": str(DEFAULT_BUDGET)}
    with LiveRegistry(data, env=env) as reg:
        seeded = Seeded(reg=reg, admin=reg.headers(reg.token("admin")), workdir=data)
        _seed(seeded)
        yield seeded


# ---------------------------------------------------------------------------- browser
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not os.path.exists(CHROMIUM) or shutil.which(CHROMIUM) is None:
        pytest.skip(
            f"{CHROMIUM} is missing: install Debian's chromium package (apt-get install chromium) to run browser tests"
        )
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright for Python is not installed (pip install playwright; no `playwright install` needed)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@dataclass
class Guard:
    """Everything a context asked the network for, and what went wrong in its pages."""

    requests: list[str] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)

    def check(self) -> None:
        assert not self.blocked, f"requests left loopback: {self.blocked}"
        assert not self.console_errors, f"console errors: {self.console_errors}"
        outside = [
            u
            for u in self.requests
            if urlparse(u).scheme in ("http", "https", "ws", "wss") and urlparse(u).hostname not in LOOPBACK
        ]
        assert not outside, outside


def guard_context(context: Any) -> Guard:
    guard = Guard()

    def route(route: Any) -> None:
        url = route.request.url
        guard.requests.append(url)
        host = urlparse(url).hostname
        if urlparse(url).scheme in ("http", "https", "ws", "wss") and host not in LOOPBACK:
            guard.blocked.append(url)
            route.abort()
        else:
            route.continue_()

    context.route("**/*", route)

    def on_page(page: Any) -> None:
        page.on(
            "console", lambda m: guard.console_errors.append(f"{page.url}: {m.text}") if m.type == "error" else None
        )
        page.on("pageerror", lambda exc: guard.console_errors.append(f"{page.url}: uncaught {exc}"))

    context.on("page", on_page)
    return guard


@pytest.fixture
def open_context(browser: Any) -> Iterator[Callable[..., tuple[Any, Guard]]]:
    """``ctx, guard = open_context(java_script_enabled=True)``; every guard is checked after the test."""
    made: list[tuple[Any, Guard]] = []

    def make(**options: Any) -> tuple[Any, Guard]:
        ctx = browser.new_context(viewport={"width": 1360, "height": 900}, **options)
        g = guard_context(ctx)
        made.append((ctx, g))
        return ctx, g

    yield make
    for ctx, g in made:
        ctx.close()
        g.check()


def screenshot(page: Any, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path
