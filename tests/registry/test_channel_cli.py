"""``coral key`` and ``coral channel`` as an operator runs them, against a real server (SQLite and PostgreSQL),
and a robot (``coral-pull sync --channel``) trusting the key they made."""

from __future__ import annotations

import stat
import subprocess
import sys
import uuid
from pathlib import Path

from tests.registry.conftest import Reg
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, base_env

TASK = "stack the green cup on the blue cup"


def _coral(reg: Reg, *args: str, token: str | None = None) -> subprocess.CompletedProcess[str]:
    extra = ["--registry", reg.live.url] + (["--token", token] if token else [])
    cmd = [sys.executable, "-m", "registry.cli", *args, *extra]
    return subprocess.run(cmd, env=base_env(), capture_output=True, text=True, cwd=REPO, timeout=120)


def _evaluate(reg: Reg, expert_id: int, bb: str, successes: int, base: int) -> None:
    r = reg.post(
        f"/experts/{expert_id}/evaluations",
        headers=reg.writer,
        json={
            "suite": "coral-tabletop",
            "task": "cups",
            "episodes": 50,
            "successes": successes,
            "details": {
                "backbone_hash": bb,
                "base_episodes": 50,
                "base_successes": base,
                "base_success_rate": base / 50,
            },
        },
    )
    assert r.status_code == 201, r.text


def test_key_create_and_export(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "registry.cli", "key", "create", "team", "--out", str(tmp_path)],
        env=base_env(),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    pub = Path(res.stdout.strip().splitlines()[-1])
    assert pub == (tmp_path / "team.pub").resolve() and pub.read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    assert stat.S_IMODE((tmp_path / "team.key").stat().st_mode) == 0o600
    exported = subprocess.run(
        [sys.executable, "-m", "registry.cli", "key", "export", str(tmp_path / "team.key")],
        env=base_env(),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert exported.returncode == 0 and exported.stdout.encode() == pub.read_bytes()
    again = subprocess.run(
        [sys.executable, "-m", "registry.cli", "key", "create", "team", "--out", str(tmp_path)],
        env=base_env(),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert again.returncode == 1 and "never overwritten" in again.stderr


def test_an_operator_gates_promotes_rolls_back_and_reads_the_history(reg: Reg, tmp_path: Path) -> None:
    bb = fake_backbone_hash(f"cli-{uuid.uuid4().hex}")
    assert reg.post("/backbones", json={"hash": bb, "name": "cli"}, headers=reg.admin).status_code == 201
    admin = reg.admin["Authorization"].split()[1]
    ids = []
    for n in range(3):
        up = reg.upload_ok(make_expert_file(tmp_path / f"{n}.safetensors", instruction=TASK, backbone_hash=bb, seed=n))
        ids.append(up["id"])
    first, weak, strong = ids
    _evaluate(reg, weak, bb, 27, 25)
    _evaluate(reg, strong, bb, 45, 25)
    made = subprocess.run(
        [sys.executable, "-m", "registry.cli", "key", "create", "release", "--out", str(tmp_path / "keys")],
        env=base_env(),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    pub = Path(made.stdout.strip().splitlines()[-1])
    key = str(tmp_path / "keys" / "release.key")

    res = _coral(
        reg,
        "channel",
        "gate",
        "--backbone",
        bb,
        "--channel",
        "stable",
        "--suite",
        "coral-tabletop",
        "--min-episodes",
        "50",
        "--min-gain",
        "0.05",
        token=admin,
    )
    assert res.returncode == 0 and "min_gain           0.05" in res.stdout, res.stdout + res.stderr
    shown = _coral(reg, "channel", "gate", "--backbone", bb, "--channel", "stable", token=admin)
    assert "min_episodes       50" in shown.stdout
    res = _coral(
        reg, "channel", "set", str(first), "--channel", "stable", "--reason", "first release", "--key", key, token=admin
    )
    assert res.returncode == 0 and f"-> expert {first} " in res.stdout and "signed by key" in res.stdout, (
        res.stdout + res.stderr
    )

    res = _coral(reg, "channel", "promote", str(weak), "--channel", "stable", "--key", key, token=admin)
    assert res.returncode == 1 and "gate_failed" in res.stderr and "27/50" in res.stderr and "25/50" in res.stderr, (
        res.stderr
    )
    dry = _coral(reg, "channel", "promote", str(strong), "--channel", "stable", "--dry-run", token=admin)
    assert dry.returncode == 0 and "passes the gate" in dry.stdout
    res = _coral(
        reg,
        "channel",
        "promote",
        str(strong),
        "--channel",
        "stable",
        "--key",
        key,
        "--reason",
        "beats the base",
        token=admin,
    )
    assert res.returncode == 0 and f"expert {first} (" in res.stdout and f"-> expert {strong} (" in res.stdout, (
        res.stdout
    )
    assert "ok   min_gain" in res.stdout

    # A robot trusting the release key takes the channel's expert.
    robot = tmp_path / "robot"
    env = base_env(CORAL_CACHE_DIR=str(robot), CORAL_REGISTRY_URL=reg.live.url, CORAL_TRUSTED_KEYS=str(pub))
    pull = subprocess.run(
        [sys.executable, "-m", "manager.cli", "sync", "--backbone", bb, "--channel", "stable"],
        env=env,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert (
        pull.returncode == 0 and f"pulled   expert {strong} " in pull.stdout and "0 expert(s) refused" in pull.stdout
    ), pull.stdout + pull.stderr

    res = _coral(
        reg,
        "channel",
        "rollback",
        "--backbone",
        bb,
        "--task",
        TASK,
        "--channel",
        "stable",
        "--reason",
        "field reports",
        token=admin,
    )
    assert res.returncode == 0 and f"-> expert {first} (" in res.stdout and "signed by key" in res.stdout, (
        res.stdout + res.stderr
    )
    listed = _coral(reg, "channel", "ls", "--backbone", bb, token=admin)
    assert f"stable     {first:>7d}" in listed.stdout, listed.stdout
    history = _coral(reg, "channel", "history", "--backbone", bb, token=admin)
    lines = [line for line in history.stdout.splitlines() if line.startswith("#")]
    assert [line.split()[2] for line in lines] == ["rollback", "promote", "set"], history.stdout
    assert "field reports" in lines[0] and "beats the base" in lines[1] and "first release" in lines[2]
    # Reads need no admin; moves do.
    assert _coral(reg, "channel", "history", "--backbone", bb).returncode == 0
    denied = _coral(
        reg, "channel", "promote", str(strong), "--channel", "stable", token=reg.reader["Authorization"].split()[1]
    )
    assert denied.returncode == 1 and "forbidden" in denied.stderr
