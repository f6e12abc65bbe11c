"""``schemathesis run --checks all`` against a running ``coral serve``: the OpenAPI document says what the server does.

The CLI itself runs, as a user would run it, with every check (no 5xx; documented statuses,
content types, headers and bodies; schema-valid requests accepted and schema-violating ones
refused; 405 with a complete ``Allow`` for methods a path lacks; the documented security
enforced, and not claimed where it is not) over every phase (coverage, fuzzing, stateful), with an
admin token. Once with open reads and once with ``CORAL_REQUIRE_READ_TOKEN=1``: the schema
differs between the two (reads list ``{}``, no credentials, as an alternative only in the first).

The registry is seeded first (a backbone, an expert with an evaluation, an expert and a token to
delete) and the path parameters of the operations on them are pinned to those, so answers about
real records are checked too, not only 404s. The failures accepted are in
``schemathesis_hooks.EXCLUSIONS``, each with its reason: what no JSON schema can express.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import httpx
import pytest

from tests.reliability.conftest import register_backbone
from tests.reliability.schemathesis_hooks import LOG_ENV
from tests.support.factories import make_expert_file
from tests.support.server import LiveRegistry, base_env

#: Imported by name by the CLI (the repository is on its PYTHONPATH).
HOOKS = "tests.reliability.schemathesis_hooks"
#: Per operation: schemathesis' limit on generated cases. 40 covers each operation's coverage-phase
#: scenarios and keeps one run near 15 s on 2 cores; a fixed seed makes a red run reproducible.
MAX_EXAMPLES = 40
SEED = 20250101


def _pinned(parameters: dict[str, object], path: str, *methods: str) -> str:
    lines = ["[[operations]]", f"include-path = {json.dumps(path)}", f"include-method = {json.dumps(list(methods))}"]
    lines.append(
        "parameters = { " + ", ".join(f"{json.dumps(k)} = {json.dumps(v)}" for k, v in parameters.items()) + " }"
    )
    return "\n".join(lines) + "\n"


def _seed(live: LiveRegistry, admin: dict[str, str], folder: Path) -> str:
    """A schemathesis.toml whose path parameters name records that exist."""
    backbone = register_backbone(live, admin, "schemathesis")
    ids = []
    for i, task in enumerate(("stack the red block", "open the drawer")):
        path = make_expert_file(folder / f"e{i}.safetensors", instruction=task, backbone_hash=backbone, seed=i)
        with open(path, "rb") as fh:
            r = httpx.post(
                f"{live.api}/experts",
                headers=admin,
                timeout=60,
                data={"metadata": json.dumps({"task_instruction": task, "backbone_hash": backbone, "alpha": 8.0})},
                files={"file": (path.name, fh, "application/octet-stream")},
            )
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    kept, doomed = ids
    r = httpx.post(
        f"{live.api}/experts/{kept}/evaluations",
        headers=admin,
        timeout=30,
        json={"suite": "coral-tabletop", "task": "stack", "episodes": 10, "successes": 7},
    )
    assert r.status_code == 201, r.text
    r = httpx.post(f"{live.api}/tokens", headers=admin, timeout=30, json={"name": "doomed", "scope": "read"})
    assert r.status_code == 201, r.text
    api = "/api/v1"
    return "".join(
        (
            _pinned({"hash": backbone}, f"{api}/backbones/{{hash}}", "GET"),
            _pinned({"hash": backbone}, f"{api}/backbones/{{hash}}/budget", "PUT"),
            _pinned({"expert_id": kept}, f"{api}/experts/{{expert_id}}", "GET"),
            _pinned({"expert_id": kept}, f"{api}/experts/{{expert_id}}/file", "GET", "HEAD"),
            _pinned({"expert_id": kept}, f"{api}/experts/{{expert_id}}/evaluations", "GET", "POST"),
            # Deletes get records of their own: the admin token and the expert above must outlive them.
            _pinned({"expert_id": doomed}, f"{api}/experts/{{expert_id}}", "DELETE"),
            _pinned({"name": "doomed"}, f"{api}/tokens/{{name}}", "DELETE"),
        )
    )


def _schemathesis(location: str, token: str, workdir: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [
        sys.executable,
        "-m",
        "schemathesis.cli",
        "--no-color",
        "--config-file",
        str(workdir / "schemathesis.toml"),
        "run",
        location,
        "--checks",
        "all",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--generation-database",
        "none",
        "--request-timeout",
        "30",
        "-H",
        f"Authorization: Bearer {token}",
        *extra,
    ]
    env = base_env(SCHEMATHESIS_HOOKS=HOOKS, **{LOG_ENV: str(workdir / "excluded.jsonl")})
    # cwd: whatever the CLI leaves behind (caches) stays in the test's folder.
    return subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True, timeout=300, check=False)


@pytest.mark.slow
@pytest.mark.parametrize("require_read_token", [False, True], ids=["open-reads", "read-token"])
def test_schemathesis_all_checks(tmp_path: Path, require_read_token: bool) -> None:
    env = {"CORAL_REQUIRE_READ_TOKEN": "1"} if require_read_token else {}
    with LiveRegistry(tmp_path / "data", env=env) as live:
        token = live.token("admin", name="admin")
        admin = live.headers(token)
        (tmp_path / "schemathesis.toml").write_text(_seed(live, admin, tmp_path / "files"))
        spec = httpx.get(f"{live.url}/openapi.json", timeout=30).json()
        res = _schemathesis(f"{live.url}/openapi.json", token, tmp_path)
        out = res.stdout + res.stderr
        print(out[-2500:])  # the summary: cases, phases, how many failures the exclusions dropped
        log = tmp_path / "excluded.jsonl"
        dropped = (
            Counter(tuple(json.loads(line).values()) for line in log.read_text().splitlines()) if log.exists() else {}
        )
        print("dropped by schemathesis_hooks.EXCLUSIONS (code, operation, status):", dict(dropped))
        assert res.returncode == 0, f"schemathesis found failures (exit {res.returncode}):\n{out[-20000:]}"
        # It did run, every operation and every phase: a run that tested nothing exits 0 too.
        operations = sum(len(methods) for methods in spec["paths"].values())
        assert f"Tested: {operations}" in out, out[-5000:]
        for phase in ("Coverage", "Fuzzing", "Stateful"):
            assert f"✅ {phase}" in out, out[-5000:]

        if not require_read_token:
            return
        # The same CLI, hooks and server fail a copy of the schema that promises a field never sent:
        # failures do reach the exit code, and the exclusions let other failures through.
        spec["paths"]["/healthz"]["get"]["responses"]["200"]["content"]["application/json"]["schema"] = {
            "type": "object",
            "required": ["never_sent"],
            "properties": {"never_sent": {"type": "integer"}},
        }
        tampered = tmp_path / "tampered.json"
        tampered.write_text(json.dumps(spec))
        res = _schemathesis(str(tampered), token, tmp_path, "--url", live.url, "--include-path", "/healthz")
        assert res.returncode != 0 and "never_sent" in res.stdout, res.stdout[-5000:]
