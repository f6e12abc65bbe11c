"""``coral``: server-side commands on the data dir, thin API clients, and ``serve`` configured from
CORAL_* variables."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx

from tests.support.factories import make_expert_file
from tests.support.server import CORAL, REPO, LiveRegistry, base_env, free_port

TOKEN_RE = re.compile(r"^coral_[A-Za-z0-9_-]{40,}$")


def test_token_create_prints_the_token_alone_on_the_last_line(live_registry: LiveRegistry) -> None:
    name = f"robot-{uuid.uuid4().hex[:6]}"
    out = live_registry.cli("token", "create", "--name", name, "--scope", "read").stdout
    lines = out.strip().splitlines()
    assert TOKEN_RE.match(lines[-1]), out
    assert len(lines) >= 2 and name in lines[0]
    assert (
        httpx.get(f"{live_registry.api}/experts", headers=live_registry.headers(lines[-1]), timeout=10).status_code
        == 200
    )


def test_token_list_and_revoke(live_registry: LiveRegistry) -> None:
    name = f"temp-{uuid.uuid4().hex[:6]}"
    token = live_registry.token("write", name=name)
    listed = live_registry.cli("token", "list").stdout
    assert re.search(rf"{name}\s+read write\s.*active", listed) and token not in listed
    live_registry.cli("token", "revoke", name)
    r = httpx.get(f"{live_registry.api}/experts", headers=live_registry.headers(token), timeout=10)
    assert r.status_code == 401 and "revoked" in r.json()["detail"]
    again = live_registry.cli("token", "create", "--name", name, "--scope", "read", check=False)
    assert again.returncode == 1 and "already exists" in again.stderr


def test_push_and_ls_are_api_clients(live_registry: LiveRegistry, write_token: str, tmp_path: Path) -> None:
    backbone = uuid.uuid4().hex * 2
    client = ["--registry", live_registry.url, "--token", write_token]
    out = live_registry.cli("backbone", "register", "--hash", backbone, "--name", "cli-vla", *client).stdout
    assert out.startswith("registered:")
    task = f"stack the red cube on the blue cube {uuid.uuid4().hex[:6]}"
    path = make_expert_file(tmp_path / "e.safetensors", instruction=task, backbone_hash=backbone, header_metadata=False)
    pushed = live_registry.cli(
        "push",
        str(path),
        "--instruction",
        task,
        "--backbone",
        backbone,
        "--alpha",
        "8",
        "--name",
        "cube-stack",
        "--tag",
        "cli",
        "--json",
        *client,
    ).stdout
    record = json.loads(pushed)
    assert (record["name"], record["version"], record["tags"], record["alpha"]) == ("cube-stack", 1, ["cli"], 8.0)
    again = live_registry.cli(
        "push", str(path), "--instruction", task, "--backbone", backbone, "--alpha", "8", *client
    ).stdout
    assert again.startswith("already there: expert " + str(record["id"]))
    listing = live_registry.cli("ls", "--instruction", task.upper(), "--registry", live_registry.url).stdout
    assert task in listing and "1 of 1 experts" in listing
    as_json = json.loads(
        live_registry.cli("ls", "--backbone", backbone, "--json", "--registry", live_registry.url).stdout
    )
    assert [e["id"] for e in as_json["data"]] == [record["id"]]


def test_client_errors_are_clear_and_exit_1(live_registry: LiveRegistry, tmp_path: Path) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a model")
    res = live_registry.cli(
        "push", str(bad), "--instruction", "x", "--backbone", "0" * 64, "--registry", live_registry.url, check=False
    )
    assert res.returncode == 1
    assert "401" in res.stderr and "unauthorized" in res.stderr and "Traceback" not in res.stderr


def test_no_command_prints_help() -> None:
    res = subprocess.run([*CORAL], env=base_env(), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "serve" in res.stdout and "token" in res.stdout


def test_serve_reads_its_options_from_the_environment_with_two_workers(tmp_path: Path) -> None:
    """`coral serve` with only CORAL_* variables; two workers start (and race to migrate) on a fresh data dir."""
    port = free_port()
    env = base_env(
        CORAL_DATA_DIR=str(tmp_path / "data"), CORAL_PORT=str(port), CORAL_HOST="127.0.0.1", CORAL_WORKERS="2"
    )
    with open(tmp_path / "serve.log", "wb") as log:
        proc = subprocess.Popen([*CORAL, "serve"], env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            raise AssertionError("coral serve did not come up:\n" + (tmp_path / "serve.log").read_text())
        assert (tmp_path / "data" / "coral.db").is_file() and (tmp_path / "data" / "blobs").is_dir()
        # Many requests over fresh connections reach both workers; all see one catalog.
        statuses = {httpx.get(f"http://127.0.0.1:{port}/api/v1/stats", timeout=10).status_code for _ in range(10)}
        assert statuses == {200}
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, (tmp_path / "serve.log").read_text()
    assert "Traceback" not in (tmp_path / "serve.log").read_text()


def test_bad_setting_is_a_clear_error(tmp_path: Path) -> None:
    env = base_env(CORAL_DATA_DIR=str(tmp_path), CORAL_MAX_UPLOAD_BYTES="lots")
    res = subprocess.run([*CORAL, "db", "upgrade"], env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "CORAL_MAX_UPLOAD_BYTES" in res.stderr and "Traceback" not in res.stderr


def test_module_entry_point() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "registry.cli", "db", "--help"],
        env=base_env(),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0 and "upgrade" in res.stdout
