"""``coral backup`` / ``coral restore``: round trip while the server runs, verified before anything is visible."""

from __future__ import annotations

import json
import subprocess
import tarfile
import threading
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.reliability.conftest import Seeded, expert_files, sha256_bytes
from tests.support.server import CORAL, REPO, LiveRegistry, TempPostgresDatabase, base_env, postgres_available


def _coral(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CORAL, *args], env=base_env(**(env or {})), cwd=REPO, capture_output=True, text=True, timeout=180
    )


def _state(api: str, headers: dict[str, str]) -> dict[str, Any]:
    experts = httpx.get(
        f"{api}/experts", params={"include_yanked": "true", "limit": 1000, "sort": "id"}, timeout=30
    ).json()["data"]
    evals = {e["id"]: httpx.get(f"{api}/experts/{e['id']}/evaluations", timeout=30).json()["data"] for e in experts}
    files = {e["id"]: sha256_bytes(httpx.get(f"{api}/experts/{e['id']}/file", timeout=60).content) for e in experts}
    tokens = sorted(
        (t["name"], t.get("revoked")) for t in httpx.get(f"{api}/tokens", headers=headers, timeout=30).json()["data"]
    )
    backbones = httpx.get(f"{api}/backbones", timeout=30).json()["data"]
    for e in experts:  # the only field that names the server it came from
        e.pop("file_url", None)
    return {"experts": experts, "evaluations": evals, "files": files, "tokens": tokens, "backbones": backbones}


def _seed(seeded: Seeded, tmp_path: Path) -> str:
    files = expert_files(tmp_path / "seed", 4, backbone=seeded.backbone, extra_bytes=200_000)
    ids = []
    for path, instruction in files:
        r = seeded.upload(path, instruction=instruction, tags=["libero", "backup-test"])
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    for n, expert_id in enumerate(ids[:3]):
        body = {
            "suite": "libero_spatial",
            "task": "t",
            "episodes": 10,
            "successes": 3 + n,
            "seeds": [0, 1],
            "job_id": f"job-{n}",
            "details": {"note": "seeded"},
        }
        r = httpx.post(
            f"{seeded.live.api}/experts/{expert_id}/evaluations", json=body, headers=seeded.writer, timeout=30
        )
        assert r.status_code == 201, r.text
    assert httpx.delete(f"{seeded.live.api}/experts/{ids[3]}", headers=seeded.admin, timeout=30).status_code == 200
    seeded.live.token("read", name="reader")
    gone = seeded.live.token("write", name="gone")
    seeded.live.cli("token", "revoke", "gone")
    return gone


def test_backup_restore_round_trip(seeded: Seeded, tmp_path: Path) -> None:
    gone_token = _seed(seeded, tmp_path)
    live = seeded.live
    # Uploads keep arriving while the backup runs: the archive is a consistent snapshot of some moment.
    more = expert_files(tmp_path / "more", 6, backbone=seeded.backbone, seed=50, extra_bytes=500_000)
    results: list[int] = []
    uploader = threading.Thread(
        target=lambda: results.extend(seeded.upload(p, instruction=i).status_code for p, i in more)
    )
    uploader.start()
    archive = tmp_path / "coral-backup.tar"
    out = live.cli("backup", str(archive))
    uploader.join(120)
    assert results == [201] * len(more)
    assert "backup:" in out.stdout and archive.is_file() and not archive.with_name(archive.name + ".partial").exists()
    with tarfile.open(archive) as tar:
        manifest = json.loads(tar.extractfile("manifest.json").read())  # type: ignore[union-attr]
        catalog = json.loads(tar.extractfile("catalog.json").read())  # type: ignore[union-attr]
    archived_ids = {row["id"] for row in catalog["tables"]["experts"]}
    assert {row["sha256"] for row in catalog["tables"]["experts"]} == set(manifest["blobs"])
    assert manifest["rows"]["api_tokens"] == 4 and manifest["rows"]["evaluations"] == 3
    # Tokens only as hashes, in the archive too.
    assert all("coral_" not in json.dumps(row) for row in catalog["tables"]["api_tokens"])

    # A second backup to an existing name is refused (never overwrites).
    assert live.cli("backup", str(archive), check=False).returncode != 0

    source = _state(live.api, seeded.admin)
    source["experts"] = [e for e in source["experts"] if e["id"] in archived_ids]
    source["evaluations"] = {k: v for k, v in source["evaluations"].items() if k in archived_ids}
    source["files"] = {k: v for k, v in source["files"].items() if k in archived_ids}

    targets: list[tuple[str, dict[str, str]]] = [("sqlite", {})]
    with TempPostgresDatabase() if postgres_available() else _nullcontext() as pg_url:
        if pg_url:
            targets.append(("postgres", {"CORAL_DATABASE_URL": pg_url}))
        for label, env in targets:
            new_dir = tmp_path / f"restored-{label}"
            res = _coral("restore", str(archive), "--data-dir", str(new_dir), env=env)
            assert res.returncode == 0, res.stdout + res.stderr
            restored = LiveRegistry(new_dir, database_url=env.get("CORAL_DATABASE_URL"))
            with restored:
                got = _state(restored.api, seeded.admin)  # the old admin token works on the restored registry
                assert got == source, label
                assert ("gone", True) in got["tokens"]  # a revoked token stays revoked
                assert (
                    httpx.get(f"{restored.api}/experts", headers=restored.headers(gone_token), timeout=30).status_code
                    == 401
                )
                # The old write token still uploads; ids continue after the restored ones (sequences reset).
                path, instruction = expert_files(tmp_path / f"after-{label}", 1, backbone=seeded.backbone, seed=99)[0]
                with open(path, "rb") as fh:
                    r = httpx.post(
                        f"{restored.api}/experts",
                        headers=seeded.writer,
                        data={
                            "metadata": json.dumps(
                                {"task_instruction": instruction, "backbone_hash": seeded.backbone, "alpha": 8.0}
                            )
                        },
                        files={"file": ("x.safetensors", fh)},
                        timeout=60,
                    )
                assert r.status_code == 201 and r.json()["id"] > max(archived_ids), r.text
                body = {"suite": "s", "task": "t", "episodes": 2, "successes": 1, "job_id": f"after-{label}"}
                r = httpx.post(
                    f"{restored.api}/experts/{r.json()['id']}/evaluations", json=body, headers=seeded.writer, timeout=30
                )
                assert r.status_code == 201, r.text
                assert restored.cli("fsck").returncode == 0
            # Restoring over it again is refused without --force.
            again = _coral("restore", str(archive), "--data-dir", str(new_dir), env=env)
            assert again.returncode != 0 and "--force" in again.stderr, again.stderr

    # --force replaces a restored catalog (no duplicate rows, no error); a damaged or cut archive is refused
    # before anything is made visible.
    forced = tmp_path / "restored-sqlite"
    res = _coral("restore", str(archive), "--data-dir", str(forced), "--force")
    assert res.returncode == 0, res.stderr
    _refuses_damaged_archives(archive, tmp_path)


def _refuses_damaged_archives(archive: Path, tmp_path: Path) -> None:
    raw = bytearray(archive.read_bytes())
    with tarfile.open(archive) as tar:
        member = next(m for m in tar.getmembers() if m.name.startswith("blobs/"))
    raw[member.offset_data + member.size // 2] ^= 0x01
    damaged = tmp_path / "damaged.tar"
    damaged.write_bytes(bytes(raw))
    new_dir = tmp_path / "never"
    res = _coral("restore", str(damaged), "--data-dir", str(new_dir))
    assert res.returncode != 0 and "damaged" in res.stderr and member.name.split("/")[1][:16] in res.stderr, res.stderr
    assert not new_dir.exists()  # no database, no blobs: nothing was made visible
    truncated = tmp_path / "truncated.tar"
    truncated.write_bytes(bytes(raw[: len(raw) // 2]))
    res = _coral("restore", str(truncated), "--data-dir", str(new_dir))
    assert res.returncode != 0 and not new_dir.exists(), res.stderr


class _nullcontext:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


pytestmark = pytest.mark.slow
