"""Robots following a channel, against a real server on SQLite and on PostgreSQL.

With trusted keys, a robot refuses an expert without a valid signature by one of them before any
tensor is touched, online and offline from the cache; a tampered blob fails the sha256 the
signature covers; a registry whose database is edited (a pointer moved, a signature re-attached)
cannot make it run an unsigned expert. ``coral-pull sync --channel`` exits 5 for a refusal and a
watching ``coral-pull`` applies a rollback within seconds.
"""

from __future__ import annotations

import os
import queue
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
from sqlalchemy import text

from manager.cache import ExpertCache
from manager.channels import ChannelClient
from manager.client import RegistryClient
from manager.errors import IntegrityError, UntrustedExpertError
from manager.resolver import RegistryResolver
from manager.signing import TrustedKeys, create_key, load_signing_key
from registry.db import make_engine
from tests.registry.conftest import Reg
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, base_env

torch = pytest.importorskip("torch")
merge = pytest.importorskip("manager.merge")

TASKS = {
    "good": "put the red block in the left bin",
    "unsigned": "put the blue block in the left bin",
    "rogue": "put the green block in the left bin",
    "tampered": "put the yellow block in the left bin",
}


def _model() -> Any:
    torch.manual_seed(0)
    attn = torch.nn.Module()
    attn.q_proj, attn.v_proj = torch.nn.Linear(32, 32), torch.nn.Linear(32, 32)
    layer = torch.nn.Module()
    layer.attn = attn
    model = torch.nn.Module()
    model.encoder = torch.nn.Module()
    model.encoder.layers = torch.nn.ModuleList([layer])  # the paths of tests.support.factories' default targets
    return model


def _weights(model: Any) -> dict[str, Any]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _same(model: Any, weights: dict[str, Any]) -> bool:
    return all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())


def _db_url(reg: Reg) -> str:
    return reg.live.database_url or f"sqlite:///{reg.live.data_dir / 'coral.db'}"


@pytest.fixture
def fleet(reg: Reg, tmp_path: Path) -> Iterator[dict[str, Any]]:
    """A backbone whose channel ``stable`` holds one expert per case of ``TASKS``, moved as each case says."""
    bb = fake_backbone_hash(f"fleet-{uuid.uuid4().hex}")
    assert reg.post("/backbones", json={"hash": bb, "name": "fleet"}, headers=reg.admin).status_code == 201
    team = create_key("team", tmp_path / "keys")
    rogue = create_key("rogue", tmp_path / "keys")
    admin_token = reg.admin["Authorization"].split()[1]
    experts: dict[str, dict[str, Any]] = {}
    with ChannelClient(reg.live.url, admin_token) as client:
        for i, (case, task) in enumerate(TASKS.items()):
            path = make_expert_file(tmp_path / f"{case}.safetensors", instruction=task, backbone_hash=bb, seed=100 + i)
            experts[case] = client.push_expert(path, task_instruction=task, backbone_hash=bb, alpha=8.0)
            key = {"good": team, "tampered": team, "rogue": rogue}.get(case)
            client.promote(experts[case]["id"], "stable", key=load_signing_key(key.private_path) if key else None)
    # The bucket is compromised: the tampered expert's bytes change, its catalog row and signature do not.
    sha = experts["tampered"]["sha256"]
    blob = reg.blob_root / sha[:2] / sha[2:4] / sha
    mode = blob.stat().st_mode
    original = blob.read_bytes()
    blob.chmod(0o644)
    data = bytearray(original)
    data[-1] ^= 0x01
    blob.write_bytes(bytes(data))
    try:
        yield {"backbone": bb, "experts": experts, "team": team, "rogue": rogue, "files": tmp_path}
    finally:
        # The server is shared by the whole session: later tests (fsck, backup) must find its store intact.
        blob.write_bytes(original)
        blob.chmod(mode)


def test_a_robot_refuses_unsigned_untrusted_and_tampered_experts_before_touching_the_model(
    reg: Reg, fleet: dict[str, Any], tmp_path: Path
) -> None:
    bb, experts = fleet["backbone"], fleet["experts"]
    trusted = TrustedKeys.from_paths([fleet["team"].public_path])
    cache = ExpertCache(tmp_path / "cache")
    model = _model()
    base = _weights(model)
    with RegistryClient(reg.live.url) as client:
        resolver = RegistryResolver(client, cache, backbone_hash=bb, channel="stable", trusted_keys=trusted)
        em = merge.ExpertManager(model, bb, resolver=resolver)
        report = em.activate(TASKS["good"])
        assert report.sha256 == experts["good"]["sha256"] and not _same(model, base)
        before = client.bytes_downloaded
        for case, error, says in (
            ("unsigned", UntrustedExpertError, "carries no signature"),
            ("rogue", UntrustedExpertError, f"key {fleet['rogue'].key_id}, which this robot does not trust"),
            ("tampered", IntegrityError, "hashes to"),
        ):
            with pytest.raises(error, match=says):
                em.activate(TASKS[case])
            # The base model runs (not the previous task's expert) and nothing of it is usable from the cache.
            assert _same(model, base), case
            assert not cache.has(experts[case]["sha256"]), case
            assert not (cache.root / "partial" / f"{experts[case]['sha256']}.partial").exists(), case
        # Refused on the signature: not a byte of either file was asked for (the tampered one was, and failed its hash).
        assert client.bytes_downloaded - before == experts["tampered"]["size_bytes"]
        assert em.activate(TASKS["good"]).sha256 == experts["good"]["sha256"]

    # Offline, from the cache and the channel state it saved: the same answers, the rogue file even when cached.
    cache.add_file(fleet["files"] / "rogue.safetensors", sha256=experts["rogue"]["sha256"])
    cache.record_expert(experts["rogue"], registry=reg.live.url)
    offline = RegistryResolver(None, cache, backbone_hash=bb, channel="stable", trusted_keys=trusted, offline=True)
    model2 = _model()
    em2 = merge.ExpertManager(model2, bb, resolver=offline)
    assert em2.activate(TASKS["good"]).sha256 == experts["good"]["sha256"]
    for case in ("unsigned", "rogue"):
        with pytest.raises(UntrustedExpertError):
            em2.activate(TASKS[case])
        assert _same(model2, base)
    with pytest.raises(UntrustedExpertError):
        em2.activate(experts["rogue"]["sha256"])  # by sha256, straight from the cache: still checked


def test_an_edited_registry_database_cannot_make_a_robot_run_an_unsigned_expert(
    reg: Reg, fleet: dict[str, Any], tmp_path: Path
) -> None:
    """Whoever controls the registry's database moves the good task's pointer to the unsigned expert and
    re-attaches the team's signature of the good expert to it: the signature covers the good file's sha256."""
    bb, experts = fleet["backbone"], fleet["experts"]
    engine = make_engine(_db_url(reg))
    try:
        with engine.begin() as conn:
            conn.execute(
                text("UPDATE expert_signatures SET expert_id = :bad WHERE expert_id = :good"),
                {"bad": experts["unsigned"]["id"], "good": experts["good"]["id"]},
            )
            conn.execute(
                text("UPDATE channels SET expert_id = :bad WHERE expert_id = :good AND backbone_hash = :bb"),
                {"bad": experts["unsigned"]["id"], "good": experts["good"]["id"], "bb": bb},
            )
    finally:
        engine.dispose()
    state = httpx.get(f"{reg.api}/backbones/{bb}/channels/stable", timeout=30).json()
    served = next(e for e in state["entries"] if e["normalized_instruction"] == TASKS["good"])
    assert served["expert"]["id"] == experts["unsigned"]["id"] and served["signatures"]  # the forgery is served
    model = _model()
    base = _weights(model)
    with RegistryClient(reg.live.url) as client:
        resolver = RegistryResolver(
            client,
            ExpertCache(tmp_path / "cache"),
            backbone_hash=bb,
            channel="stable",
            trusted_keys=TrustedKeys.from_paths([fleet["team"].public_path]),
        )
        em = merge.ExpertManager(model, bb, resolver=resolver)
        with pytest.raises(UntrustedExpertError, match="approves another expert: sha256"):
            em.activate(TASKS["good"])
        assert _same(model, base) and client.bytes_downloaded == 0


def _pull(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "manager.cli", *args], env=env, capture_output=True, text=True, cwd=REPO, timeout=180
    )


def test_coral_pull_sync_channel_exits_5_and_caches_only_what_is_signed(
    reg: Reg, fleet: dict[str, Any], tmp_path: Path
) -> None:
    bb, experts = fleet["backbone"], fleet["experts"]
    env = base_env(
        CORAL_CACHE_DIR=str(tmp_path / "robot"),
        CORAL_REGISTRY_URL=reg.live.url,
        CORAL_TRUSTED_KEYS=str(fleet["team"].public_path),
    )
    res = _pull("sync", "--backbone", bb, "--channel", "stable", env=env)
    assert res.returncode == 5, res.stdout + res.stderr
    assert "[untrusted_expert]" in res.stderr and "[integrity_error]" in res.stderr
    cache = ExpertCache(tmp_path / "robot")
    assert cache.has(experts["good"]["sha256"])
    for case in ("unsigned", "rogue", "tampered"):
        assert not cache.has(experts[case]["sha256"]), case
    # Offline, the last synced state: the same verdicts, no network.
    off = _pull("sync", "--backbone", bb, "--channel", "stable", "--offline", env=env)
    assert off.returncode == 5 and "cached state of" in off.stdout, off.stdout + off.stderr
    # One expert by instruction, as a robot's launcher asks for it: the path alone on the last line, or exit 5.
    got = _pull("expert", TASKS["good"], "--backbone", bb, "--channel", "stable", env=env)
    assert got.returncode == 0 and Path(got.stdout.strip().splitlines()[-1]).name == experts["good"]["sha256"], (
        got.stderr
    )
    refused = _pull("expert", TASKS["unsigned"], "--backbone", bb, "--channel", "stable", env=env)
    assert refused.returncode == 5 and refused.stderr.startswith("coral-pull: [untrusted_expert]"), refused.stderr
    # Without trusted keys nothing is required: the unsigned and the rogue ones are used (the tampered bytes never).
    env.pop("CORAL_TRUSTED_KEYS")
    res = _pull("sync", "--backbone", bb, "--channel", "stable", env=env)
    assert res.returncode == 5 and "[untrusted_expert]" not in res.stderr and "[integrity_error]" in res.stderr
    assert cache.has(experts["unsigned"]["sha256"]) and cache.has(experts["rogue"]["sha256"])


def test_coral_pull_sync_budget_with_trusted_keys_fetches_only_what_is_signed(reg: Reg, tmp_path: Path) -> None:
    """Ranking by budget, not following a channel: an expert no trusted key signed is refused before a byte of
    it is fetched (exit 5, ``[untrusted_expert]``), online and offline; without trusted keys all are pulled."""
    bb = fake_backbone_hash(f"budget-{uuid.uuid4().hex}")
    assert reg.post("/backbones", json={"hash": bb, "name": "budget"}, headers=reg.admin).status_code == 201
    team, rogue = create_key("team", tmp_path / "keys"), create_key("rogue", tmp_path / "keys")
    experts: dict[str, dict[str, Any]] = {}
    with ChannelClient(reg.live.url, reg.admin["Authorization"].split()[1]) as client:
        for i, case in enumerate(("good", "unsigned", "rogue")):
            path = make_expert_file(
                tmp_path / f"{case}.safetensors", instruction=TASKS[case], backbone_hash=bb, seed=200 + i
            )
            experts[case] = client.push_expert(path, task_instruction=TASKS[case], backbone_hash=bb, alpha=8.0)
        client.promote(experts["good"]["id"], "stable", key=load_signing_key(team.private_path))
        client.promote(experts["rogue"]["id"], "stable", key=load_signing_key(rogue.private_path))
    env = base_env(
        CORAL_CACHE_DIR=str(tmp_path / "robot"),
        CORAL_REGISTRY_URL=reg.live.url,
        CORAL_TRUSTED_KEYS=str(team.public_path),
    )
    cache = ExpertCache(tmp_path / "robot")
    res = _pull("sync", "--backbone", bb, "--budget", "100MB", env=env)
    assert res.returncode == 5, res.stdout + res.stderr
    assert res.stderr.count("[untrusted_expert]") == 2 and "carries no signature" in res.stderr, res.stderr
    assert f"key {rogue.key_id}, which this robot does not trust" in res.stderr
    assert res.stdout.count("REFUSED") == 2 and "downloaded" in res.stdout
    assert cache.has(experts["good"]["sha256"])
    assert not cache.has(experts["unsigned"]["sha256"]) and not cache.has(experts["rogue"]["sha256"])
    # Offline: the catalog and the signatures kept by the pull above give the same verdicts.
    off = _pull("sync", "--backbone", bb, "--budget", "100MB", "--offline", env=env)
    assert off.returncode == 5 and off.stderr.count("[untrusted_expert]") == 2, off.stdout + off.stderr
    assert "cached snapshot" in off.stdout
    # Without trusted keys nothing is required: all three are pulled.
    env.pop("CORAL_TRUSTED_KEYS")
    res = _pull("sync", "--backbone", bb, "--budget", "100MB", env=env)
    assert res.returncode == 0 and "REFUSED" not in res.stdout, res.stdout + res.stderr
    assert all(cache.has(e["sha256"]) for e in experts.values())


@pytest.fixture
def watcher(reg: Reg, tmp_path: Path) -> Iterator[Any]:
    procs: list[subprocess.Popen[str]] = []

    def start(bb: str, channel: str) -> tuple[subprocess.Popen[str], queue.Queue[tuple[float, str]]]:
        env = base_env(
            CORAL_CACHE_DIR=str(tmp_path / "watch-cache"), CORAL_REGISTRY_URL=reg.live.url, PYTHONUNBUFFERED="1"
        )
        proc = subprocess.Popen(
            [sys.executable, "-m", "manager.cli", "sync", "--backbone", bb, "--channel", channel, "--watch"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=REPO,
        )
        procs.append(proc)
        lines: queue.Queue[tuple[float, str]] = queue.Queue()

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.put((time.monotonic(), line.rstrip("\n")))

        threading.Thread(target=pump, daemon=True).start()
        return proc, lines

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


def _line_with(lines: queue.Queue[tuple[float, str]], needle: str, timeout: float) -> tuple[float, str]:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        try:
            at, line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            break
        seen.append(line)
        if needle in line:
            return at, line
    raise AssertionError(f"no line with {needle!r} within {timeout}s; got:\n" + "\n".join(seen))


def test_a_rollback_reaches_a_watching_coral_pull_within_5_seconds(reg: Reg, watcher: Any, tmp_path: Path) -> None:
    bb = fake_backbone_hash(f"watch-{uuid.uuid4().hex}")
    assert reg.post("/backbones", json={"hash": bb, "name": "watch"}, headers=reg.admin).status_code == 201
    task = "wipe the table with the sponge"
    admin_token = reg.admin["Authorization"].split()[1]
    with ChannelClient(reg.live.url, admin_token) as client:
        a, b = (
            client.push_expert(
                make_expert_file(tmp_path / f"{n}.safetensors", instruction=task, backbone_hash=bb, seed=n),
                task_instruction=task,
                backbone_hash=bb,
                alpha=8.0,
            )
            for n in (1, 2)
        )
        client.promote(a["id"], "stable")
        _proc, lines = watcher(bb, "stable")
        _line_with(lines, f"expert {a['id']} ", timeout=60)  # the first sync (the process starts: seconds)
        client.promote(b["id"], "stable", reason="try b")
        _line_with(lines, f"expert {b['id']} ", timeout=10)
        t0 = time.monotonic()
        client.rollback(bb, task, "stable", reason="b regressed")
        at, line = _line_with(lines, f"expert {a['id']} ", timeout=10)
    assert at - t0 < 5.0, f"the rollback reached the watcher after {at - t0:.2f}s"
    assert "cached" in line  # a's file was kept from the first sync: nothing to download
    assert os.path.isdir(tmp_path / "watch-cache")


def test_a_following_resolver_switches_the_model_after_a_move(reg: Reg, tmp_path: Path) -> None:
    """ExpertManager on a resolver that follows the channel: a promotion and a rollback each reach it in seconds."""
    bb = fake_backbone_hash(f"follow-{uuid.uuid4().hex}")
    assert reg.post("/backbones", json={"hash": bb, "name": "follow"}, headers=reg.admin).status_code == 201
    task = "close the left cabinet door"
    team = create_key("team", tmp_path / "keys")
    key = load_signing_key(team.private_path)
    admin_token = reg.admin["Authorization"].split()[1]
    with ChannelClient(reg.live.url, admin_token) as admin:
        a, b = (
            admin.push_expert(
                make_expert_file(tmp_path / f"{n}.safetensors", instruction=task, backbone_hash=bb, seed=30 + n),
                task_instruction=task,
                backbone_hash=bb,
                alpha=8.0,
            )
            for n in (1, 2)
        )
        admin.promote(a["id"], "stable", key=key)
        moves: queue.Queue[Any] = queue.Queue()
        with RegistryClient(reg.live.url) as client:
            resolver = RegistryResolver(
                client,
                ExpertCache(tmp_path / "cache"),
                backbone_hash=bb,
                channel="stable",
                trusted_keys=TrustedKeys.from_paths([team.public_path]),
            )
            em = merge.ExpertManager(_model(), bb, resolver=resolver)
            assert em.activate(task).sha256 == a["sha256"]
            resolver.follow(on_change=moves.put, wait=2)  # short polls: stop_following returns within 2 s
            try:
                moves.get(timeout=30)  # the first sync
                for target, move in (
                    (b, lambda: admin.promote(b["id"], "stable", key=key)),
                    (a, lambda: admin.rollback(bb, task, "stable")),
                ):
                    t0 = time.monotonic()
                    move()
                    report = moves.get(timeout=10)
                    assert time.monotonic() - t0 < 5.0
                    assert [o.status for o in report.outcomes] in (["pulled"], ["cached"])
                    assert em.activate(task).sha256 == target["sha256"]
            finally:
                resolver.stop_following()
