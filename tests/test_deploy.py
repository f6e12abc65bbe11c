"""The deployment files parse, name every service the README promises, and agree with the code."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


def _compose_config() -> dict:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package) is not installed; scripts/services.sh installs it")
    # `config` parses, interpolates and validates against the compose schema; no engine needed.
    out = subprocess.run([exe, "config"], capture_output=True, text=True, cwd=REPO, check=True).stdout
    return yaml.safe_load(out)


def test_default_deployment_is_the_embedded_registry() -> None:
    services = _compose_config()["services"]
    # docker-compose 1.x `config` lists every service; what runs by default is what has no profile.
    assert [name for name, svc in services.items() if not svc.get("profiles")] == ["registry"]


def test_scale_profile_has_replicas_db_store_lb_and_worker() -> None:
    services = _compose_config()["services"]
    assert {"postgres", "minio", "minio-init", "registry-a", "registry-b", "lb", "eval-worker"} <= set(services)
    for name in ("registry-a", "registry-b"):
        env = services[name]["environment"]
        assert env["CORAL_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["CORAL_STORAGE_URL"].startswith("s3://")
        assert "healthcheck" in services[name]
    nginx = (REPO / "deploy" / "nginx.conf").read_text()
    assert "registry-a:8000" in nginx and "registry-b:8000" in nginx


def test_settings_know_every_coral_variable_compose_sets() -> None:
    from registry.settings import Settings

    fields = {f"CORAL_{name.upper()}" for name in Settings.model_fields}
    services = _compose_config()["services"]
    robot_side = {"CORAL_REGISTRY_URL", "CORAL_TOKEN", "CORAL_CACHE_DIR", "CORAL_EVAL_INTERVAL", "CORAL_BASE_MODEL"}
    for name, svc in services.items():
        for key in svc.get("environment") or {}:
            if key.startswith("CORAL_"):
                assert key in fields | robot_side, f"{name} sets {key}, which no settings object reads"
