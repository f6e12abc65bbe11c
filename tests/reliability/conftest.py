"""Reliability-area helpers: a fresh registry per test (these tests break things), uploads, hashing.

Every test here owns its server and data dir: they kill processes, corrupt
blobs and restore archives, so nothing is shared with the session-wide
``live_registry``.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass
class Seeded:
    """A running registry with an admin and a write token and one registered backbone."""

    live: LiveRegistry
    admin: dict[str, str]
    writer: dict[str, str]
    backbone: str

    def upload(
        self, path: Path, *, instruction: str, tags: list[str] | None = None, timeout: float = 60
    ) -> httpx.Response:
        meta: dict[str, Any] = {"task_instruction": instruction, "backbone_hash": self.backbone, "alpha": 8.0}
        if tags:
            meta["tags"] = tags
        with open(path, "rb") as fh:
            return httpx.post(
                f"{self.live.api}/experts",
                headers=self.writer,
                data={"metadata": json.dumps(meta)},
                files={"file": (path.name, fh, "application/octet-stream")},
                timeout=timeout,
            )


def register_backbone(live: LiveRegistry, admin: dict[str, str], label: str = "reliability") -> str:
    h = fake_backbone_hash(label)
    r = httpx.post(f"{live.api}/backbones", json={"hash": h, "name": label}, headers=admin, timeout=30)
    assert r.status_code in (200, 201), r.text
    return h


def expert_files(folder: Path, n: int, *, backbone: str, seed: int = 0, extra_bytes: int = 0) -> list[tuple[Path, str]]:
    """``n`` distinct valid expert files with their instructions."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        instruction = f"stack the block number {i} on tray {uuid.uuid4().hex[:8]}"
        path = folder / f"e{i}.safetensors"
        make_expert_file(path, instruction=instruction, backbone_hash=backbone, seed=seed + i, extra_bytes=extra_bytes)
        out.append((path, instruction))
    return out


@pytest.fixture
def seeded(tmp_path: Path) -> Iterator[Seeded]:
    live = LiveRegistry(tmp_path / "data")
    live.start()
    try:
        admin = live.headers(live.token("admin", name="admin"))
        writer = live.headers(live.token("write", name="writer"))
        yield Seeded(live, admin, writer, register_backbone(live, admin))
    finally:
        live.stop()


# --------------------------------------------------------------------------- the fault suite (test_faults_*.py)


def _fault_stack_or_skip(backend: str) -> Iterator[Any]:
    import shutil
    import tempfile

    from tests.reliability import fault_scenarios, faultkit

    if not faultkit.can_mount_tmpfs():
        pytest.skip("the fault suite mounts tmpfs filesystems: run it as root where `mount -t tmpfs` works")
    if not faultkit.fiu_available():
        pytest.skip("the fault suite needs libfiu: apt-get install fiu-utils libfiu-dev")
    if backend == fault_scenarios.POSTGRESQL_S3:
        pytest.importorskip("moto.server")
        if not faultkit.pg_cluster_available():
            pytest.skip(
                "the PostgreSQL faults need PostgreSQL's server binaries (/usr/lib/postgresql/*/bin) and runuser"
            )
    workdir = Path(tempfile.mkdtemp(prefix=f"coral-faults-{backend}-"))
    try:
        with fault_scenarios.backend_stack(workdir, backend) as st:
            yield st
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


@pytest.fixture(scope="session")
def sqlite_faults() -> Iterator[Any]:
    """One registry on SQLite + a local folder (tmpfs, under fiu-run) shared by the fault suite."""
    yield from _fault_stack_or_skip("sqlite-local")


@pytest.fixture(scope="session")
def pg_s3_faults() -> Iterator[Any]:
    """One registry on a throwaway PostgreSQL cluster + moto's S3 behind a fault proxy, shared by the fault suite."""
    yield from _fault_stack_or_skip("postgresql-s3")


@pytest.fixture(params=["sqlite-local", "postgresql-s3"])
def fault_stack(request: pytest.FixtureRequest) -> Any:
    """Each backend's shared fault stack in turn."""
    return request.getfixturevalue("sqlite_faults" if request.param == "sqlite-local" else "pg_s3_faults")
