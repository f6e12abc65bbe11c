"""``coral-pull`` end to end against its own real registry (this module stops and restarts it).

Subprocesses where a real process matters (killed downloads, two pulls at once, offline
runs watched by a socket that counts connections); ``manager.cli.main`` in-process where
the point is routing, so the MiniLM model loads once per test session.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from manager.cache import ExpertCache
from manager.cli import main
from manager.client import RegistryClient
from manager.selection import select_for_budget
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, LiveRegistry, base_env

TASKS = [
    "put the bowl on the plate",
    "put the bowl on the stove",
    "turn on the stove",
    "open the middle drawer of the cabinet",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
]
BIG_TASK = "pick up the book and place it in the back compartment of the caddy"
MID_TASK = "put the wine bottle on the rack"


class Env:
    def __init__(
        self, reg: LiveRegistry, token: str, backbone: str, experts: dict[str, dict[str, Any]], tmp: Path
    ) -> None:
        self.reg, self.token, self.backbone, self.experts, self.tmp = reg, token, backbone, experts, tmp

    def env(self, cache: Path, **extra: str) -> dict[str, str]:
        return base_env(
            **{"CORAL_REGISTRY_URL": self.reg.url, "CORAL_CACHE_DIR": str(cache), "CORAL_RETRIES": "1", **extra}
        )

    def run(self, cache: Path, *args: str, timeout: float = 120, **extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "manager.cli", *args],
            env=self.env(cache, **extra),
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    def popen(self, cache: Path, *args: str, **extra: str) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [sys.executable, "-m", "manager.cli", *args],
            env=self.env(cache, **extra),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def file_gets(self, expert_id: int) -> int:
        """How many times the server sent this expert's file (its access log)."""
        log = self.reg.log_path.read_text(errors="replace")
        return len(re.findall(rf'"GET /api/v1/experts/{expert_id}/file HTTP/1.1" 20[06]', log))


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("pull")
    reg = LiveRegistry(tmp / "registry")
    reg.start()
    try:
        token = reg.token("admin")
        backbone = fake_backbone_hash(f"pull-{uuid.uuid4().hex}")
        r = httpx.post(
            f"{reg.api}/backbones",
            json={"hash": backbone, "name": "pull-tests"},
            headers=reg.headers(token),
            timeout=30,
        )
        assert r.status_code == 201, r.text
        experts: dict[str, dict[str, Any]] = {}
        with RegistryClient(reg.url, token) as c:
            for i, task in enumerate(TASKS):
                f = make_expert_file(
                    tmp / f"e{i}.safetensors", instruction=task, backbone_hash=backbone, seed=i, extra_bytes=200_000
                )
                experts[task] = c.push_expert(f, task_instruction=task, backbone_hash=backbone, alpha=8.0)
            f = make_expert_file(
                tmp / "big.safetensors", instruction=BIG_TASK, backbone_hash=backbone, seed=99, extra_bytes=24_000_000
            )
            experts[BIG_TASK] = c.push_expert(f, task_instruction=BIG_TASK, backbone_hash=backbone, alpha=8.0)
            f = make_expert_file(
                tmp / "mid.safetensors", instruction=MID_TASK, backbone_hash=backbone, seed=98, extra_bytes=6_000_000
            )
            experts[MID_TASK] = c.push_expert(f, task_instruction=MID_TASK, backbone_hash=backbone, alpha=8.0)
        yield Env(reg, token, backbone, experts, tmp)
    finally:
        reg.stop()


def _sha(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _last_line(out: str) -> str:
    return out.strip().splitlines()[-1]


class ConnectionCounter:
    """A real listening socket where the registry should be: counts every connection attempt."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        self.count = 0
        self._stop = False
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        self.sock.settimeout(0.1)
        while not self._stop:
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.count += 1
            conn.close()

    def close(self) -> None:
        self._stop = True
        self.thread.join(2)
        self.sock.close()


# --------------------------------------------------------------------------- pull
def test_pull_then_pull_again_moves_no_bytes(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts["put the bowl on the plate"]
    first = env.run(cache, "expert", "Put the bowl on the plate.", "--backbone", env.backbone)
    assert first.returncode == 0, first.stderr
    path = _last_line(first.stdout)
    assert _sha(path) == rec["sha256"] and Path(path).is_relative_to(cache)
    assert "method exact, score 1.000" in first.stdout and "downloaded" in first.stdout
    gets = env.file_gets(rec["id"])
    second = env.run(cache, "expert", "put the bowl on the plate", "--backbone", env.backbone)
    assert second.returncode == 0 and _last_line(second.stdout) == path
    assert "cache hit, 0 bytes downloaded" in second.stdout
    assert env.file_gets(rec["id"]) == gets  # the server sent no file bytes the second time


def test_paraphrase_and_no_match_in_process(
    env: Env, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    torch.set_num_threads(1)
    monkeypatch.setenv("CORAL_REGISTRY_URL", env.reg.url)
    monkeypatch.setenv("CORAL_CACHE_DIR", str(tmp_path / "cache"))
    code = main(
        ["expert", "grab the black bowl beside the ramekin and put it on the plate", "--backbone", env.backbone, "-q"]
    )
    out, err = capsys.readouterr()
    assert code == 0, err
    rec = env.experts["pick up the black bowl next to the ramekin and place it on the plate"]
    assert "method embedding" in out and "runner-up" in out
    assert _sha(_last_line(out)) == rec["sha256"]
    # a near-miss: no expert, exit 1, the reason on stderr, no path on stdout
    code = main(
        ["expert", "pick up the black bowl next to the ramekin and place it on the stove", "--backbone", env.backbone]
    )
    out, err = capsys.readouterr()
    assert code == 1 and "no expert for" in err and "'stove'" in err
    assert not out.strip()
    # an instruction without a backbone is a usage error that says so
    assert main(["expert", "put the bowl on the plate"]) == 2
    assert "--backbone" in capsys.readouterr().err


def test_pull_by_id_and_by_sha256(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts["turn on the stove"]
    by_id = env.run(cache, "expert", str(rec["id"]), "--backbone", env.backbone)
    assert by_id.returncode == 0, by_id.stderr
    assert _sha(_last_line(by_id.stdout)) == rec["sha256"]
    by_sha = env.run(cache, "expert", rec["sha256"], "--offline")
    assert by_sha.returncode == 0 and _last_line(by_sha.stdout) == _last_line(by_id.stdout)
    wrong = env.run(cache, "expert", str(rec["id"]), "--backbone", "0" * 64)
    assert wrong.returncode != 0 and "trained on backbone" in wrong.stderr


# --------------------------------------------------------------------------- interrupted downloads
def test_download_killed_part_way_then_resumed(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts[BIG_TASK]
    size = int(rec["size_bytes"])
    partial = cache / "partial" / f"{rec['sha256']}.partial"
    proc = env.popen(cache, "expert", str(rec["id"]), "--limit-rate", "6MB", "-q")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not partial.exists() or partial.stat().st_size < 4_000_000):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # no cleanup, as in a power cut
    proc.wait(10)
    kept = partial.stat().st_size
    assert 4_000_000 <= kept < size
    assert not list((cache / "blobs").glob("*/*"))  # nothing half-written is visible
    res = env.run(cache, "expert", str(rec["id"]), "-q")
    assert res.returncode == 0, res.stderr
    assert _sha(_last_line(res.stdout)) == rec["sha256"]
    m = re.search(r"downloaded ([\d.]+) MB \(resumed at ([\d.]+) MB\)", res.stdout)
    assert m, res.stdout
    assert float(m.group(1)) * 1e6 < size - kept + 200_000 and float(m.group(2)) * 1e6 >= kept - 100_000
    assert not partial.exists()


def test_two_processes_pulling_the_same_expert(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts[MID_TASK]
    gets = env.file_gets(rec["id"])
    procs = [env.popen(cache, "expert", str(rec["id"]), "--limit-rate", "5MB", "-q") for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    paths = {_last_line(o[0]) for o in outs}
    assert len(paths) == 1 and _sha(paths.pop()) == rec["sha256"]
    assert sum("cache hit" in o[0] for o in outs) == 1  # the second waited on the lock, then reused the blob
    assert len(list((cache / "blobs").glob("*/*"))) == 1
    assert env.file_gets(rec["id"]) == gets + 1
    assert ExpertCache(cache).verify().corrupt == []


# --------------------------------------------------------------------------- integrity
def test_corrupt_cache_blob_is_fetched_again(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts["put the bowl on the stove"]
    path = Path(_last_line(env.run(cache, "expert", str(rec["id"])).stdout))
    path.chmod(0o644)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    res = env.run(cache, "expert", str(rec["id"]))
    assert res.returncode == 0, res.stderr
    assert "downloaded" in res.stdout and "cache hit" not in res.stdout
    assert _sha(_last_line(res.stdout)) == rec["sha256"]
    # truncated: the size check catches it without hashing
    with open(path, "r+b") as fh:
        os.chmod(path, 0o644)
        fh.truncate(1000)
    res = env.run(cache, "expert", str(rec["id"]))
    assert res.returncode == 0 and _sha(_last_line(res.stdout)) == rec["sha256"]


# --------------------------------------------------------------------------- budget
def test_budget_eviction_order_and_refusals(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    a, b, c, d = (env.experts[t] for t in TASKS[:4])
    size = int(a["size_bytes"])
    budget = str(int(size * 2.5))
    assert env.run(cache, "expert", str(a["id"]), "--pin", CORAL_CACHE_BUDGET=budget).returncode == 0
    assert env.run(cache, "expert", str(b["id"]), CORAL_CACHE_BUDGET=budget).returncode == 0
    res = env.run(cache, "expert", str(c["id"]), CORAL_CACHE_BUDGET=budget)  # room for 2: b (LRU, unpinned) goes
    assert res.returncode == 0, res.stderr
    listed = json.loads(env.run(cache, "ls", "--json", "--offline").stdout)
    assert {e["sha256"] for e in listed} == {a["sha256"], c["sha256"]}
    assert [e["pinned"] for e in listed if e["sha256"] == a["sha256"]] == [True]
    # c is now in use by a live process (this one): with a pinned and c active, d cannot fit
    ExpertCache(cache, budget=int(budget)).mark_active(c["sha256"])
    gets = env.file_gets(d["id"])
    res = env.run(cache, "expert", str(d["id"]), CORAL_CACHE_BUDGET=budget)
    assert res.returncode == 5 and "cannot fit" in res.stderr and "pinned or in use" in res.stderr
    assert env.file_gets(d["id"]) == gets  # refused before a byte was requested
    assert not list((cache / "partial").glob("*.partial"))
    # an expert larger than the whole budget: refused up front, nothing written
    big = env.experts[BIG_TASK]
    gets = env.file_gets(big["id"])
    res = env.run(cache, "expert", str(big["id"]), CORAL_CACHE_BUDGET=budget)
    assert res.returncode == 5 and "budget" in res.stderr
    assert env.file_gets(big["id"]) == gets and not (cache / "partial" / f"{big['sha256']}.partial").exists()


def test_sync_fills_the_budget_with_the_best_per_task(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    with RegistryClient(env.reg.url, env.token) as c:
        # a second, better version of one task: sync must take it, not v1
        f = make_expert_file(
            tmp_path / "v2.safetensors",
            instruction=TASKS[0],
            backbone_hash=env.backbone,
            seed=1234,
            extra_bytes=200_000,
        )
        v2 = c.push_expert(f, task_instruction=TASKS[0], backbone_hash=env.backbone, alpha=8.0)
        for rec, rate in ((env.experts[TASKS[0]], 2), (v2, 9), (env.experts[TASKS[1]], 5), (env.experts[TASKS[2]], 7)):
            c.post_evaluation(
                rec["id"], {"suite": "libero_goal", "task": rec["task_instruction"], "episodes": 10, "successes": rate}
            )
        catalog = list(c.list_experts(backbone_hash=env.backbone))
    budget = 3 * int(v2["size_bytes"]) + 1000
    expected = {e["sha256"] for e in select_for_budget(catalog, budget)}
    assert v2["sha256"] in expected and env.experts[TASKS[0]]["sha256"] not in expected and len(expected) == 3
    dry = env.run(cache, "sync", "--backbone", env.backbone, "--budget", str(budget), "--dry-run")
    assert dry.returncode == 0 and dry.stdout.count("would pull") == 3
    res = env.run(cache, "sync", "--backbone", env.backbone, "--budget", str(budget), "-q")
    assert res.returncode == 0, res.stderr
    assert {e.sha256 for e in ExpertCache(cache).entries()} == expected
    # offline: the cached snapshot says the same, and everything it selects is here
    off = env.run(cache, "sync", "--backbone", env.backbone, "--budget", str(budget), "--offline")
    assert off.returncode == 0 and off.stdout.count("\n  cached ") == 3 and "cached snapshot" in off.stdout


# --------------------------------------------------------------------------- offline
def test_offline_pull_makes_no_network_call(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts["open the middle drawer of the cabinet"]
    online = env.run(cache, "expert", rec["task_instruction"], "--backbone", env.backbone)
    assert online.returncode == 0, online.stderr
    counter = ConnectionCounter()
    try:
        extra = {"CORAL_OFFLINE": "1", "CORAL_REGISTRY_URL": counter.url}
        for query in (rec["task_instruction"].upper(), str(rec["id"]), rec["sha256"]):
            res = subprocess.run(
                [sys.executable, "-m", "manager.cli", "expert", query, "--backbone", env.backbone],
                env={**env.env(cache), **extra},
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert res.returncode == 0, res.stderr
            assert _last_line(res.stdout) == _last_line(online.stdout)
        miss = subprocess.run(
            [
                sys.executable,
                "-m",
                "manager.cli",
                "expert",
                str(env.experts[TASKS[1]]["id"]),
                "--backbone",
                env.backbone,
            ],
            env={**env.env(cache), **extra},
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert miss.returncode == 3 and "not in the cache" in miss.stderr
        for cmd in (["ls"], ["verify"], ["prune"]):
            assert (
                subprocess.run(
                    [sys.executable, "-m", "manager.cli", *cmd],
                    env={**env.env(cache), **extra},
                    cwd=REPO,
                    capture_output=True,
                    text=True,
                    timeout=60,
                ).returncode
                == 0
            )
        time.sleep(0.3)
        assert counter.count == 0
    finally:
        counter.close()


def test_counter_sees_connections() -> None:
    """The listener that proves "no network call" above does count real connections."""
    counter = ConnectionCounter()
    try:
        with RegistryClient(counter.url, retries=0, timeout=2) as c, pytest.raises(Exception):  # noqa: B017
            c.stats()
        time.sleep(0.3)
        assert counter.count >= 1
    finally:
        counter.close()


def test_registry_stopped_then_pull_from_cache(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts["turn on the stove"]
    first = env.run(cache, "expert", rec["task_instruction"], "--backbone", env.backbone)
    assert first.returncode == 0, first.stderr
    env.reg.stop()
    try:
        res = env.run(cache, "expert", "Turn on the stove!", "--backbone", env.backbone, CORAL_RETRIES="0")
        assert res.returncode == 0, res.stderr
        assert _last_line(res.stdout) == _last_line(first.stdout)
        res = env.run(cache, "expert", str(env.experts[TASKS[0]]["id"]), CORAL_RETRIES="0")
        assert res.returncode == 3 and "not in the cache" in res.stderr
    finally:
        env.reg.start()


def test_ls_rm_verify_repair(env: Env, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    rec = env.experts["put the bowl on the plate"]
    path = Path(_last_line(env.run(cache, "expert", str(rec["id"])).stdout))
    ls = env.run(cache, "ls")
    assert rec["sha256"][:12] in ls.stdout and rec["task_instruction"] in ls.stdout
    st = path.stat()
    path.chmod(0o644)
    raw = bytearray(path.read_bytes())
    raw[100] ^= 1
    path.write_bytes(bytes(raw))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # silent rot: only a full verify sees it
    bad = env.run(cache, "verify")
    assert bad.returncode == 5 and "CORRUPT" in bad.stdout
    fixed = env.run(cache, "verify", "--repair")
    assert fixed.returncode == 0 and "REFETCHED" in fixed.stdout
    assert _sha(path) == rec["sha256"]
    assert env.run(cache, "rm", str(rec["id"])).returncode == 0
    assert not path.exists()
    assert env.run(cache, "rm", str(rec["id"])).returncode != 0
