"""The schema comes only from the Alembic migrations, which agree with the models and run once under concurrency."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text

from registry import migrate
from registry.db import make_engine
from registry.models import Base
from tests.support.server import REPO, TempPostgresDatabase, base_env, postgres_available


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of an empty database on each backend."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'fresh.db'}"
        return
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
    with TempPostgresDatabase() as url:
        yield url


def _diff(url: str) -> list[object]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": False})
            return list(compare_metadata(ctx, Base.metadata))
    finally:
        engine.dispose()


def test_models_and_migrations_agree(fresh_url: str) -> None:
    before, after = migrate.upgrade(fresh_url)
    assert (before, after) == (None, migrate.head_revision())
    assert _diff(fresh_url) == []
    engine = make_engine(fresh_url)
    try:
        tables = set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
    assert {"backbones", "experts", "expert_tags", "evaluations", "api_tokens", "alembic_version"} <= tables


def test_a_difference_would_be_caught(fresh_url: str) -> None:
    """The agreement check is not vacuous: drop an index the models declare and it reports it."""
    migrate.upgrade(fresh_url)
    engine = make_engine(fresh_url)
    try:
        with engine.begin() as conn:
            conn.execute(text("DROP INDEX ix_experts_sha256"))
    finally:
        engine.dispose()
    diff = _diff(fresh_url)
    assert any("ix_experts_sha256" in repr(d) for d in diff), diff


def test_downgrade_and_upgrade_again(fresh_url: str) -> None:
    migrate.upgrade(fresh_url)
    command.downgrade(migrate.alembic_config(fresh_url), "base")
    assert migrate.current_revision(fresh_url) is None
    migrate.upgrade(fresh_url)
    assert migrate.current_revision(fresh_url) == migrate.head_revision()
    assert _diff(fresh_url) == []


def test_concurrent_db_upgrade_runs_the_migration_once(fresh_url: str, tmp_path: Path) -> None:
    """Two `coral db upgrade` processes start at once on an empty database: one migrates, the other waits and
    finds head.

    (``test_cli.py`` also starts `coral serve --workers 2`, whose workers race the same way at start-up.)
    """
    env = base_env(CORAL_DATABASE_URL=fresh_url, CORAL_DATA_DIR=str(tmp_path / "data"))
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "registry.cli", "db", "upgrade"],
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    stdout = [o for o, _ in outs]
    assert sum("upgraded from empty" in o for o in stdout) == 1, stdout
    assert sum("already at revision" in o for o in stdout) == 1, stdout
    assert migrate.current_revision(fresh_url) == migrate.head_revision()
    assert _diff(fresh_url) == []
    current = subprocess.run(
        [sys.executable, "-m", "registry.cli", "db", "current"],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    assert current.stdout.split()[0] == migrate.head_revision() and "(head)" in current.stdout


def test_sqlite_is_tuned_for_durability_and_concurrency(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'tuned.db'}"
    migrate.upgrade(url)
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            pragmas = {
                p: conn.exec_driver_sql(f"PRAGMA {p}").scalar()
                for p in ("journal_mode", "synchronous", "foreign_keys", "busy_timeout")
            }
    finally:
        engine.dispose()
    # synchronous=2 is FULL: a commit is fsynced before it is acknowledged.
    assert pragmas == {"journal_mode": "wal", "synchronous": 2, "foreign_keys": 1, "busy_timeout": 60000}
