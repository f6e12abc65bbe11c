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

    def upload(self, path: Path, *, instruction: str, tags: list[str] | None = None, timeout: float = 60) -> httpx.Response:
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
