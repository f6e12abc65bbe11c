"""Production mode: three ``coral serve`` replicas started at the same moment on one fresh PostgreSQL database.

They share the database and one blob folder (as replicas share an object
store). The migration lock must let exactly one migrate (one Alembic version
row, the schema at head, no replica failing), and uploads through every
replica must land in one consistent catalog: each visible from every replica,
versions of one task numbered 1..n without gaps or duplicates.
"""

from __future__ import annotations

import threading
from pathlib import Path

import httpx
import psycopg
import pytest

from registry.migrate import head_revision
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry, TempPostgresDatabase, postgres_available

pytestmark = pytest.mark.postgres


@pytest.mark.skipif(not postgres_available(), reason="PostgreSQL is not running on CORAL_TEST_DATABASE_URL")
def test_replicas_migrate_once_and_agree(tmp_path: Path) -> None:
    with TempPostgresDatabase() as url:
        blobs = tmp_path / "shared-blobs"
        replicas = [
            LiveRegistry(tmp_path / f"r{i}", database_url=url, env={"CORAL_STORAGE_URL": str(blobs)}) for i in range(3)
        ]
        errors: list[BaseException] = []

        def start(r: LiveRegistry) -> None:
            try:
                r.start(timeout=90)
            except BaseException as exc:  # reported below, with the server log
                errors.append(exc)

        threads = [threading.Thread(target=start, args=(r,)) for r in replicas]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        try:
            assert not errors, errors
            with psycopg.connect(url.replace("postgresql+psycopg://", "postgresql://")) as conn:
                versions = conn.execute("SELECT version_num FROM alembic_version").fetchall()
            assert versions == [(head_revision(),)]

            admin = replicas[0].headers(replicas[0].token("admin"))
            backbone = fake_backbone_hash("replicas")
            r = httpx.post(
                f"{replicas[1].api}/backbones", json={"hash": backbone, "name": "rep"}, headers=admin, timeout=30
            )
            assert r.status_code == 201, r.text
            task = "stack the replicas on the plate"
            results: list[httpx.Response] = []

            def upload(i: int) -> None:
                path = make_expert_file(
                    tmp_path / f"e{i}.safetensors", backbone_hash=backbone, header_metadata=False, seed=i
                )
                meta = f'{{"task_instruction": "{task}", "backbone_hash": "{backbone}", "alpha": 8}}'
                with open(path, "rb") as fh:
                    results.append(
                        httpx.post(
                            f"{replicas[i % 3].api}/experts",
                            files={"file": ("e", fh)},
                            data={"metadata": meta},
                            headers=admin,
                            timeout=60,
                        )
                    )

            ups = [threading.Thread(target=upload, args=(i,)) for i in range(9)]
            for t in ups:
                t.start()
            for t in ups:
                t.join()
            assert sorted(r.status_code for r in results) == [201] * 9, [
                r.text for r in results if r.status_code != 201
            ]
            seen = []
            for rep in replicas:
                listed = httpx.get(f"{rep.api}/experts", params={"instruction": task, "limit": 100}, timeout=30).json()
                seen.append(sorted((e["id"], e["version"], e["sha256"]) for e in listed["data"]))
                for e in listed["data"]:
                    assert (
                        httpx.get(f"{rep.api}/experts/{e['id']}/file", timeout=30).headers["etag"] == f'"{e["sha256"]}"'
                    )
            assert seen[0] == seen[1] == seen[2]
            assert sorted(v for _, v, _ in seen[0]) == list(range(1, 10))
            assert len({s for _, _, s in seen[0]}) == 9
        finally:
            for rep in replicas:
                rep.stop()
